//! Run reports: `report.json`, `report.csv`, a learning-curve PNG and a terminal table.
//!
//! The JSON shape is the contract tools read:
//! `{"task", "seed", "checkpoints": [{"episodes", "successes", "trials", "success_rate",
//! "held_out_successes", "held_out_trials", "rms_acc", "rms_jerk", "right_chunk_acc",
//! "right_chunk_jerk", "right_boundary_jerk"}], "smoothness": {"rms_acc", "rms_jerk"},
//! "training": [{"first", "last", "successes", "intervened"}]}`.

use anyhow::{Context, Result, bail};
use plotters::coord::Shift;
use plotters::coord::types::{RangedCoordf64, RangedCoordu32};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// One evaluation point: the task's evaluation set after `episodes` cumulative episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CheckpointResult {
    /// Cumulative training episodes (seed episodes included) before this evaluation; 0 is
    /// the base policy alone.
    pub episodes: u32,
    /// Successful evaluation episodes.
    pub successes: u32,
    /// Evaluation episodes (one per configuration of the evaluation set).
    pub trials: u32,
    /// `successes / trials`.
    pub success_rate: f64,
    /// Successful episodes of the held-out set (varied resets, never trained on).
    #[serde(default)]
    pub held_out_successes: u32,
    /// Episodes of the held-out set (0: the environment has none).
    #[serde(default)]
    pub held_out_trials: u32,
    /// RMS end-effector acceleration over the evaluation set, m/s².
    #[serde(default)]
    pub rms_acc: f64,
    /// RMS end-effector jerk over the evaluation set, m/s³.
    #[serde(default)]
    pub rms_jerk: f64,
    /// The right end effector per chunk and across handovers over the evaluation set.
    #[serde(flatten)]
    pub chunks: ChunkSmoothness,
}

/// The right end effector's smoothness per chunk window and across chunk handovers (its
/// keys sit beside the others in `report.json`; reports written before they were measured
/// read them as 0).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ChunkSmoothness {
    /// RMS acceleration within each chunk window, RMS over windows (and episodes), m/s².
    pub right_chunk_acc: f64,
    /// The same for jerk, m/s³.
    pub right_chunk_jerk: f64,
    /// RMS jerk of the frames whose third difference straddles a chunk handover, m/s³:
    /// the chunk-boundary discontinuity.
    pub right_boundary_jerk: f64,
}

impl ChunkSmoothness {
    /// Whether these were measured (older reports hold zeros).
    pub fn measured(&self) -> bool {
        self.right_chunk_acc > 0.0
    }
}

impl CheckpointResult {
    /// A result with its rate computed.
    pub fn new(episodes: u32, successes: u32, trials: u32) -> Self {
        Self {
            episodes,
            successes,
            trials,
            success_rate: rate(successes, trials),
            held_out_successes: 0,
            held_out_trials: 0,
            rms_acc: 0.0,
            rms_jerk: 0.0,
            chunks: ChunkSmoothness::default(),
        }
    }

    /// The held-out set's success rate (`None`: there was none).
    pub fn held_out_rate(&self) -> Option<f64> {
        (self.held_out_trials > 0).then(|| rate(self.held_out_successes, self.held_out_trials))
    }
}

fn rate(successes: u32, trials: u32) -> f64 {
    if trials == 0 {
        0.0
    } else {
        f64::from(successes) / f64::from(trials)
    }
}

/// Training episodes `first..=last` (1-based, seed episodes included): how many
/// succeeded and in how many the operator intervened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainingBlock {
    /// First episode of the block.
    pub first: u32,
    /// Last episode of the block.
    pub last: u32,
    /// Successful episodes.
    pub successes: u32,
    /// Episodes with at least one intervened chunk.
    pub intervened: u32,
}

impl TrainingBlock {
    /// Episodes in the block.
    pub fn episodes(&self) -> u32 {
        self.last + 1 - self.first
    }

    /// Blocks of `size` episodes from `(success, intervened)` per episode, in order.
    pub fn blocks(episodes: &[(bool, bool)], size: usize) -> Vec<Self> {
        episodes
            .chunks(size.max(1))
            .enumerate()
            .map(|(k, block)| {
                let first = (k * size.max(1)) as u32 + 1;
                Self {
                    first,
                    last: first + block.len() as u32 - 1,
                    successes: block.iter().filter(|e| e.0).count() as u32,
                    intervened: block.iter().filter(|e| e.1).count() as u32,
                }
            })
            .collect()
    }
}

/// Smoothness of the executed motion over the last evaluation (paper's teaser figure).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Smoothness {
    /// RMS end-effector acceleration, m/s².
    pub rms_acc: f64,
    /// RMS end-effector jerk, m/s³.
    pub rms_jerk: f64,
}

/// Everything a training or evaluation run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Task name as on the command line (`toss`, `pen-cap`, `box-open`).
    pub task: String,
    /// Seed of the run.
    pub seed: u64,
    /// Evaluation points in increasing episode order.
    pub checkpoints: Vec<CheckpointResult>,
    /// Smoothness of the last evaluation.
    pub smoothness: Smoothness,
    /// Training success and intervention per 10 training episodes.
    #[serde(default)]
    pub training: Vec<TrainingBlock>,
    /// What the critic knew at each trained evaluation point (`run::diagnostics`). Entries
    /// in another layout of the measurements (an earlier version's) are left out on
    /// reading: a report stays readable whatever its diagnostics.
    #[serde(
        default,
        skip_serializing_if = "Vec::is_empty",
        deserialize_with = "readable_diagnostics"
    )]
    pub critic: Vec<CheckpointDiagnostics>,
}

/// The entries of a list that read as `T`; the others are left out. For measurements whose
/// layout may change between versions: the file around them stays readable.
fn readable_diagnostics<'de, D, T>(deserializer: D) -> Result<Vec<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::de::DeserializeOwned,
{
    let values = Vec::<serde_json::Value>::deserialize(deserializer)?;
    Ok(values
        .into_iter()
        .filter_map(|v| serde_json::from_value(v).ok())
        .collect())
}

/// A value that reads as `T`, or none ([`readable_diagnostics`] for one value).
pub(crate) fn readable_or_none<'de, D, T>(deserializer: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::de::DeserializeOwned,
{
    let value = Option::<serde_json::Value>::deserialize(deserializer)?;
    Ok(value.and_then(|v| serde_json::from_value(v).ok()))
}

/// The critic's diagnostics at one evaluation point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointDiagnostics {
    /// Cumulative training episodes of the point.
    pub episodes: u32,
    /// What was measured.
    #[serde(flatten)]
    pub critic: host_learner::learner::diagnostics::CriticDiagnostics,
}

/// The files [`Report::write`] produced.
#[derive(Debug, Clone)]
pub struct ReportFiles {
    /// `report.json`.
    pub json: PathBuf,
    /// `report.csv`.
    pub csv: PathBuf,
    /// `learning_curve.png`.
    pub plot: PathBuf,
}

impl Report {
    /// Writes `report.json`, `report.csv` and `learning_curve.png` into `dir`, each
    /// through a temporary file and a rename, so a reader never sees half a file.
    pub fn write(&self, dir: &Path) -> Result<ReportFiles> {
        fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let json = dir.join("report.json");
        write_atomically(&json, serde_json::to_string_pretty(self)?.as_bytes())?;
        self.write_views(dir)
    }

    /// Writes only what is drawn from `report.json`: `report.csv` and
    /// `learning_curve.png` in `dir` (the JSON, which may hold fields this version does
    /// not read, is left as it is).
    pub fn write_views(&self, dir: &Path) -> Result<ReportFiles> {
        // A learning curve without a point would be an empty picture.
        if self.checkpoints.is_empty() {
            bail!(
                "the {} report of seed {} has no evaluation point: nothing to tabulate or \
                 plot (a run writes its report after the base policy's evaluation)",
                self.task,
                self.seed
            );
        }
        let csv = dir.join("report.csv");
        write_atomically(&csv, self.to_csv().as_bytes())?;
        let plot = dir.join("learning_curve.png");
        self.plot(&plot)?;
        Ok(ReportFiles {
            json: dir.join("report.json"),
            csv,
            plot,
        })
    }

    /// Reads a `report.json`.
    pub fn read(path: &Path) -> Result<Self> {
        let text =
            fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }

    /// One row per checkpoint; the smoothness repeats on every row so each row stands alone.
    pub fn to_csv(&self) -> String {
        let mut csv = String::from(
            "task,seed,episodes,successes,trials,success_rate,success_low,success_high,\
             held_out_successes,held_out_trials,held_out_low,held_out_high,rms_acc,rms_jerk,\
             right_chunk_acc,right_chunk_jerk,right_boundary_jerk\n",
        );
        for point in &self.checkpoints {
            let nominal = crate::study::wilson(point.successes, point.trials);
            // No held-out set: the interval's cells stay empty.
            let held_out = if point.held_out_trials > 0 {
                let i = crate::study::wilson(point.held_out_successes, point.held_out_trials);
                (format!("{:.4}", i.lo), format!("{:.4}", i.hi))
            } else {
                (String::new(), String::new())
            };
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{:.4},{:.4},{:.4},{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6}",
                self.task,
                self.seed,
                point.episodes,
                point.successes,
                point.trials,
                point.success_rate,
                nominal.lo,
                nominal.hi,
                point.held_out_successes,
                point.held_out_trials,
                held_out.0,
                held_out.1,
                point.rms_acc,
                point.rms_jerk,
                point.chunks.right_chunk_acc,
                point.chunks.right_chunk_jerk,
                point.chunks.right_boundary_jerk
            );
        }
        csv
    }

    /// The final table for the terminal.
    pub fn table(&self) -> String {
        let mut table = format!("{} (seed {})\n", self.task, self.seed);
        table.push_str(
            "  episodes  successes  success rate [95 % Wilson]    held-out (varied resets)\n",
        );
        let cell = |successes: u32, trials: u32| {
            let i = crate::study::wilson(successes, trials);
            format!(
                "{successes:>4} / {trials:<4} {:>6.1} % [{:>5.1}, {:>5.1}]",
                100.0 * rate(successes, trials),
                100.0 * i.lo,
                100.0 * i.hi
            )
        };
        for point in &self.checkpoints {
            let label = if point.episodes == 0 {
                "base".to_owned()
            } else {
                point.episodes.to_string()
            };
            let held_out = if point.held_out_trials > 0 {
                format!(
                    "  {}",
                    cell(point.held_out_successes, point.held_out_trials)
                )
            } else {
                String::new()
            };
            let _ = writeln!(
                table,
                "  {label:>8}  {}{held_out}",
                cell(point.successes, point.trials)
            );
        }
        table.push_str(
            "  (an 18-episode set moves by about ±20 points within its interval: compare \
             points whose intervals do not overlap)\n",
        );
        if !self.training.is_empty() {
            table.push_str("  training episodes: success / operator intervened, per block\n  ");
            for (k, b) in self.training.iter().enumerate() {
                let sep = if k > 0 && k % 5 == 0 { "\n  " } else { " " };
                let _ = write!(
                    table,
                    "{sep}{}-{}: {}/{}",
                    b.first, b.last, b.successes, b.intervened
                );
            }
            table.push('\n');
        }
        let _ = write!(
            table,
            "  smoothness: RMS acceleration {:.3} m/s², RMS jerk {:.3} m/s³",
            self.smoothness.rms_acc, self.smoothness.rms_jerk
        );
        table
    }

    /// Success rate against cumulative episodes, as a PNG.
    fn plot(&self, path: &Path) -> Result<()> {
        let max_episodes = self
            .checkpoints
            .iter()
            .map(|p| p.episodes)
            .max()
            .unwrap_or(0)
            .max(1);
        let caption = format!("{}: success rate (seed {})", self.task, self.seed);
        write_png(path, (800, 500), |root| {
            let mut chart = percent_chart(
                root,
                &caption,
                max_episodes + max_episodes / 20 + 1,
                "cumulative episodes (seed episodes included)",
                "success rate, %",
            )?;
            let nominal: Vec<RatePoint> = self
                .checkpoints
                .iter()
                .map(|p| RatePoint::new(p.episodes, p.successes, p.trials))
                .collect();
            let held_out: Vec<RatePoint> = self
                .checkpoints
                .iter()
                .filter(|p| p.held_out_trials > 0)
                .map(|p| RatePoint::new(p.episodes, p.held_out_successes, p.held_out_trials))
                .collect();
            let trials = |points: &[RatePoint]| points.first().map_or(0, |p| p.trials);
            // Two sets at equal rates would hide each other: each is drawn a few pixels to
            // its side of the episode it was measured at.
            let dodge = if held_out.is_empty() { 0 } else { -4 };
            draw_rates(
                root,
                &mut chart,
                &nominal,
                dodge,
                (BLUE, 4),
                &format!("nominal set ({} episodes a point)", trials(&nominal)),
            )?;
            if !held_out.is_empty() {
                draw_rates(
                    root,
                    &mut chart,
                    &held_out,
                    -dodge,
                    (RGBColor(230, 120, 20), 2),
                    &format!(
                        "held-out set, varied resets ({} a point)",
                        trials(&held_out)
                    ),
                )?;
            }
            // The bars' key, as a series without points.
            chart
                .draw_series(std::iter::empty::<Circle<(u32, f64), i32>>())
                .map_err(plot_error)?
                .label("bars: 95 % Wilson interval")
                .legend(|(x, y)| {
                    PathElement::new([(x + 10, y - 6), (x + 10, y + 6)], BLACK.stroke_width(1))
                });
            draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
            Ok(())
        })
    }
}

/// A success rate measured at an evaluation point: `successes` of `trials` after
/// `episodes`.
#[derive(Debug, Clone, Copy)]
struct RatePoint {
    episodes: u32,
    successes: u32,
    trials: u32,
}

impl RatePoint {
    fn new(episodes: u32, successes: u32, trials: u32) -> Self {
        Self {
            episodes,
            successes,
            trials,
        }
    }

    /// The rate and its 95 % Wilson interval, in percent.
    fn percent(&self) -> (f64, f64, f64) {
        let interval = crate::study::wilson(self.successes, self.trials);
        (
            100.0 * rate(self.successes, self.trials),
            100.0 * interval.lo,
            100.0 * interval.hi,
        )
    }
}

/// One set of rates on `chart`, `dodge` pixels beside the episodes they were measured at:
/// the line (`width` pixels: a wider line drawn first shows around a narrower one over it),
/// a marker per point and the point's 95 % Wilson interval as a capped bar, with
/// `label` in the legend. Drawn in pixels on `root`, the chart's own page.
fn draw_rates(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    chart: &mut PercentChart<'_, '_>,
    points: &[RatePoint],
    dodge: i32,
    (color, width): (RGBColor, u32),
    label: &str,
) -> Result<()> {
    let pixel = |episodes: u32, percent: f64| {
        let (x, y) = chart.plotting_area().map_coordinate(&(episodes, percent));
        (x + dodge, y)
    };
    let centres: Vec<(i32, i32)> = points
        .iter()
        .map(|p| pixel(p.episodes, p.percent().0))
        .collect();
    root.draw(&PathElement::new(
        centres.clone(),
        color.stroke_width(width),
    ))
    .map_err(plot_error)?;
    let bar = color.mix(0.6).stroke_width(2);
    for p in points {
        let (_, lo, hi) = p.percent();
        let (x, top) = pixel(p.episodes, hi);
        let (_, bottom) = pixel(p.episodes, lo);
        for path in [
            vec![(x, top), (x, bottom)],
            vec![(x - 4, top), (x + 4, top)],
            vec![(x - 4, bottom), (x + 4, bottom)],
        ] {
            root.draw(&PathElement::new(path, bar))
                .map_err(plot_error)?;
        }
    }
    for &centre in &centres {
        root.draw(&Circle::new(centre, 4, color.filled()))
            .map_err(plot_error)?;
    }
    chart
        .draw_series(std::iter::empty::<Circle<(u32, f64), i32>>())
        .map_err(plot_error)?
        .label(label)
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(width)));
    Ok(())
}

/// A chart with its mesh drawn: `0..x_max` across, a percentage up.
pub(crate) type PercentChart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordu32, RangedCoordf64>>;

/// The chart every plot of the learner draws on: a caption, `0..x_max` episodes across and
/// 0–100 % up, with the mesh and its labels.
pub(crate) fn percent_chart<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    caption: &str,
    x_max: u32,
    x_desc: &str,
    y_desc: &str,
) -> Result<PercentChart<'a, 'b>> {
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0u32..x_max, 0f64..100f64)
        .map_err(plot_error)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(plot_error)?;
    Ok(chart)
}

/// The legend of a chart's labelled series, in a framed box at `position`.
pub(crate) fn draw_legend<'a, 'b: 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, BitMapBackend<'b>, CT>,
    position: SeriesLabelPosition,
) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(position)
        .draw()
        .map_err(plot_error)
}

/// Draws a `size` PNG at `path` with `draw` on a white page, through a temporary file and a
/// rename, so a reader never sees half an image.
pub(crate) fn write_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<()> {
    register_font()?;
    // The image encoder picks the format from the extension: keep `.png` last.
    let partial = path.with_extension("partial.png");
    {
        let root = BitMapBackend::new(&partial, size).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        draw(&root)?;
        root.present().map_err(plot_error)?;
    }
    fs::rename(&partial, path).with_context(|| format!("writing {}", path.display()))
}

/// Fonts plotters can use for text; the first that exists is registered.
const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Plotters draws text with `ab_glyph`, which needs a font given to it once.
pub(crate) fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let Some(bytes) = FONT_CANDIDATES.iter().find_map(|path| fs::read(path).ok()) else {
                return Err(format!(
                    "no DejaVu Sans font for the learning-curve plot (looked in {}); \
                     install it with `apt-get install fonts-dejavu-core`",
                    FONT_CANDIDATES.join(", ")
                ));
            };
            // Registered for the life of the process: plotters wants 'static bytes.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| "the DejaVu Sans font file is not a usable font".to_owned())
        })
        .clone()
        .map_err(anyhow::Error::msg)
}

pub(crate) fn plot_error<E: std::fmt::Debug>(error: E) -> anyhow::Error {
    anyhow::anyhow!("drawing the learning curve: {error:?}")
}

pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let partial = path.with_extension("partial");
    fs::write(&partial, bytes).with_context(|| format!("writing {}", partial.display()))?;
    fs::rename(&partial, path).with_context(|| format!("writing {}", path.display()))?;
    if !path.exists() {
        bail!("{} vanished after writing", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Report {
        Report {
            task: "toss".into(),
            seed: 7,
            checkpoints: vec![
                CheckpointResult::new(0, 7, 18),
                CheckpointResult::new(150, 14, 18),
                CheckpointResult {
                    held_out_successes: 15,
                    held_out_trials: 18,
                    ..CheckpointResult::new(250, 17, 18)
                },
            ],
            smoothness: Smoothness {
                rms_acc: 1.25,
                rms_jerk: 30.5,
            },
            training: TrainingBlock::blocks(&[(true, true), (false, false), (true, false)], 2),
            critic: Vec::new(),
        }
    }

    #[test]
    fn training_blocks_count_successes_and_interventions_per_block() {
        let blocks = sample().training;
        assert_eq!(blocks.len(), 2);
        assert_eq!((blocks[0].first, blocks[0].last), (1, 2));
        assert_eq!((blocks[0].successes, blocks[0].intervened), (1, 1));
        assert_eq!(
            (blocks[1].first, blocks[1].last, blocks[1].episodes()),
            (3, 3, 1)
        );
        assert_eq!((blocks[1].successes, blocks[1].intervened), (1, 0));
        let table = sample().table();
        assert!(
            table.contains("1-2: 1/1") && table.contains("3-3: 1/0"),
            "{table}"
        );
        assert!(table.contains("15 / 18"), "held-out column: {table}");
        // Every rate carries its Wilson interval: 7 of 18 is 38.9 % [20.3, 61.4].
        assert!(
            table.contains("7 / 18     38.9 % [ 20.3,  61.4]"),
            "base row: {table}"
        );
        assert!(
            table.contains("[ 60.8,  94.2]"),
            "held-out interval: {table}"
        );
    }

    #[test]
    fn a_report_without_the_newer_fields_still_reads() {
        let old = r#"{"task":"toss","seed":1,"checkpoints":[{"episodes":0,"successes":7,
            "trials":18,"success_rate":0.3889}],"smoothness":{"rms_acc":1.0,"rms_jerk":2.0}}"#;
        let report: Report = serde_json::from_str(old).expect("old report");
        assert!(report.training.is_empty());
        assert_eq!(report.checkpoints[0].held_out_rate(), None);
    }

    #[test]
    fn json_has_the_documented_shape_and_round_trips() {
        let report = sample();
        let value = serde_json::to_value(&report).expect("serialise");
        assert_eq!(value["task"], "toss");
        assert_eq!(value["seed"], 7);
        assert_eq!(value["checkpoints"][1]["episodes"], 150);
        assert_eq!(value["checkpoints"][1]["successes"], 14);
        assert_eq!(value["checkpoints"][1]["trials"], 18);
        let rate = value["checkpoints"][1]["success_rate"]
            .as_f64()
            .expect("rate");
        assert!((rate - 14.0 / 18.0).abs() < 1e-12);
        assert_eq!(value["smoothness"]["rms_jerk"], 30.5);
        let back: Report = serde_json::from_value(value).expect("deserialise");
        assert_eq!(back, report);
    }

    #[test]
    fn a_report_reads_without_the_diagnostics_it_cannot_read() {
        let mut report = sample();
        report.critic = vec![CheckpointDiagnostics {
            episodes: 150,
            critic: Default::default(),
        }];
        let mut json = serde_json::to_value(&report).expect("json");
        let good = json["critic"][0].clone();
        json["critic"] = serde_json::json!([{"episodes": 100, "alignment": {"cos_mean": 1}}, good]);
        let back: Report = serde_json::from_value(json).expect("read");
        assert_eq!(back.critic, report.critic);
        assert_eq!(back.checkpoints, report.checkpoints);
    }

    #[test]
    fn writes_json_csv_and_a_png() {
        let dir = tempfile::tempdir().expect("temp dir");
        let files = sample().write(dir.path()).expect("write report");
        assert_eq!(Report::read(&files.json).expect("read"), sample());
        let csv = fs::read_to_string(&files.csv).expect("csv");
        assert_eq!(csv.lines().count(), 4, "header + 3 checkpoints:\n{csv}");
        // 17 of 18: Wilson 95 % [74.2, 99.0] %; 15 of 18 held out: [60.8, 94.2] %.
        assert!(
            csv.lines()
                .nth(3)
                .expect("row")
                .starts_with("toss,7,250,17,18,0.9444,0.7424,0.9901,15,18,0.6078,0.9416,"),
            "{csv}"
        );
        // No held-out set at 150: its interval's cells are empty, not zero.
        assert!(
            csv.lines()
                .nth(2)
                .expect("row")
                .starts_with("toss,7,150,14,18,0.7778,0.5479,0.9100,0,0,,,"),
            "{csv}"
        );
        let png = fs::read(&files.plot).expect("png");
        assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
        assert!(
            png.len() > 2000,
            "an 800x500 chart is more than a blank header"
        );
    }

    #[test]
    fn the_learning_curve_draws_each_rate_with_its_interval() {
        let dir = tempfile::tempdir().expect("temp dir");
        let files = sample().write(dir.path()).expect("write report");
        let decoder = png::Decoder::new(std::io::BufReader::new(
            fs::File::open(&files.plot).expect("png"),
        ));
        let mut reader = decoder.read_info().expect("png header");
        let mut pixels = vec![0; reader.output_buffer_size()];
        let frame = reader.next_frame(&mut pixels).expect("png frame");
        assert_eq!(frame.color_type, png::ColorType::Rgb);
        let (width, height) = (frame.width as usize, frame.height as usize);
        let at = |x: usize, y: usize| {
            let i = 3 * (y * width + x);
            (pixels[i], pixels[i + 1], pixels[i + 2])
        };
        // The bars are the sets' colours at 60 % on white; a column through a bar holds
        // its length less the marker's. The nominal set's widest interval is 7 of 18 at
        // the base (Wilson 20–61 %), the held-out set's only one 15 of 18 (61–94 %): 41 %
        // and 33 % of the 0–100 % axis, whose plotting area is most of the 500-pixel
        // height.
        // (Blended over a grid line, a bar's pixel is a few levels darker.)
        let near = |(r, g, b): (u8, u8, u8), (wr, wg, wb): (u8, u8, u8)| {
            r.abs_diff(wr) <= 14 && g.abs_diff(wg) <= 14 && b.abs_diff(wb) <= 14
        };
        let tallest_bar = |colour: (u8, u8, u8)| {
            (0..width)
                .map(|x| (0..height).filter(|&y| near(at(x, y), colour)).count())
                .max()
                .unwrap_or(0)
        };
        let nominal_bar = tallest_bar((103, 103, 255));
        let held_out_bar = tallest_bar((241, 175, 115));
        assert!(nominal_bar > 120, "nominal set's bars: {nominal_bar} px");
        assert!(held_out_bar > 90, "held-out set's bars: {held_out_bar} px");
    }

    #[test]
    fn a_report_without_an_evaluation_point_draws_no_empty_curve() {
        let dir = tempfile::tempdir().expect("temp dir");
        let empty = Report {
            checkpoints: Vec::new(),
            ..sample()
        };
        let error = empty.write(dir.path()).expect_err("nothing to draw");
        assert!(
            format!("{error:#}").contains("no evaluation point"),
            "{error:#}"
        );
        assert!(!dir.path().join("learning_curve.png").exists());
    }

    #[test]
    fn table_labels_the_base_policy() {
        let table = sample().table();
        assert!(table.contains("base"), "{table}");
        assert!(table.contains("94.4 %"), "{table}");
    }
}
