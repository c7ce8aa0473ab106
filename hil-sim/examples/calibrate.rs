//! The simulated base policy's calibration, on the loop training uses (the real stack:
//! executor, CAN, motor nodes), with the output `hil-sim/README.md` quotes:
//!
//! 1. the base policy's success per task on the evaluation sets `smoothrl train` uses
//!    (run seeds `0..S`, nominal and held-out), against the paper's;
//! 2. the distribution of per-configuration success over repeated episodes;
//! 3. the correction ceiling (the oracle residual within ±0.05) and the smoothing ceiling
//!    (the smoothing oracle: success on the same episodes, and the right end effector's
//!    per-chunk RMS acceleration and jerk against the base's);
//! 4. the faults' stated sizes and what they cost alone;
//! 5. asynchronous against synchronous execution and the two operators, in both loops,
//!    and the simulation throughput.
//!
//! `cargo run -p hil-sim --release --example calibrate -- [seeds] [--figure PATH]`
//! (`seeds`: evaluation seeds per figure, default 10; `--figure`: also draw one toss
//! episode's right hand under the base policy and both oracles as a PNG).

use hil_sim::base_policy::VlaFaults;
use hil_sim::environment::SimEnvironment;
use hil_sim::episode::{EpisodeRecord, ExecutionMode};
use hil_sim::host_core::{Actor, Environment, NoOperator, Operator, ZeroActor};
use hil_sim::layout::{BUDGET, Effector, VELOCITY_BASE, state_position};
use hil_sim::operator::{InterventionMode, OperatorConfig, SimOperator};
use hil_sim::oracle::{OracleActor, SmoothingOracle};
use hil_sim::reference_loop::ReferenceLoop;
use hil_sim::sim_loop::SimLoop;
use hil_sim::tasks::{TaskConfig, TaskKind, episode_seed};
use std::time::Instant;

/// Who corrects the base policy's chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Residual {
    None,
    Correction,
    Smoothing,
}

fn run(
    kind: TaskKind,
    config: TaskConfig,
    seed: u64,
    residual: Residual,
    faults: VlaFaults,
) -> EpisodeRecord {
    let lp = SimLoop::new(config, seed, ExecutionMode::Asynchronous).with_vla_faults(faults);
    match residual {
        Residual::None => lp.run(),
        Residual::Correction => lp.with_actor(OracleActor::new(kind)).run(),
        Residual::Smoothing => lp.with_actor(SmoothingOracle::default()).run(),
    }
}

/// Every configuration once per evaluation seed `0..seeds` (`episode_seed`).
fn repeated(
    kind: TaskKind,
    seeds: u64,
    residual: Residual,
    faults: VlaFaults,
) -> Vec<Vec<EpisodeRecord>> {
    (0..seeds)
        .map(|seed| {
            TaskConfig::eval_set(kind)
                .into_iter()
                .map(|c| run(kind, c, episode_seed(seed, c), residual, faults))
                .collect()
        })
        .collect()
}

fn successes(records: &[EpisodeRecord]) -> usize {
    records.iter().filter(|r| r.succeeded()).count()
}

fn percent(k: usize, n: usize) -> f64 {
    100.0 * k as f64 / n.max(1) as f64
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!("{cores} cores, {cpu}")
}

/// 1. Success on the evaluation sets of run seeds `0..seeds`, nominal and held-out.
fn base_rates(seeds: u64) {
    println!("== 1. base policy on the evaluation sets of `smoothrl train --seed S` (real stack)");
    println!(
        "task      paper  nominal per seed (successes)                  mean     held-out mean"
    );
    for kind in TaskKind::ALL {
        let mut env = SimEnvironment::new(kind);
        let mut per_seed = Vec::new();
        let (mut held, mut held_n) = (0usize, 0usize);
        for seed in 0..seeds {
            let mut ok = 0;
            for (set, held_out) in [
                (env.evaluation_set(seed), false),
                (env.held_out_set(seed), true),
            ] {
                for info in set {
                    let log = env
                        .run_episode(&info, &mut ZeroActor, &mut NoOperator)
                        .unwrap_or_else(|e| panic!("{e}"));
                    let success = log.outcome == hil_sim::protocol::Outcome::Success;
                    if held_out {
                        held += usize::from(success);
                        held_n += 1;
                    } else {
                        ok += usize::from(success);
                    }
                }
            }
            per_seed.push(ok);
        }
        let n = kind.eval_size();
        let total: usize = per_seed.iter().sum();
        println!(
            "{:9} {:4.0} %  {:44} {:5.1} %  {:5.1} %",
            kind.name(),
            100.0 * kind.paper_base_success(),
            format!("{per_seed:?} / {n}"),
            percent(total, n * seeds as usize),
            percent(held, held_n)
        );
    }
}

/// 2. Per-configuration success over `seeds` repeats, as a histogram of rates.
fn per_configuration(seeds: u64) {
    println!();
    println!(
        "== 2. per-configuration success over {seeds} repeated episodes (episode seeds 0..{seeds})"
    );
    for kind in TaskKind::ALL {
        let runs = repeated(kind, seeds, Residual::None, VlaFaults::calibrated(kind));
        let n = kind.eval_size();
        let rates: Vec<usize> = (0..n)
            .map(|c| runs.iter().filter(|set| set[c].succeeded()).count())
            .collect();
        let bands = [
            ("never", 0.0, 0.0),
            ("1-25 %", 0.01, 0.25),
            ("26-50 %", 0.26, 0.50),
            ("51-75 %", 0.51, 0.75),
            ("76-99 %", 0.76, 0.99),
            ("always", 1.0, 1.0),
        ];
        let hist: Vec<String> = bands
            .iter()
            .map(|(label, lo, hi)| {
                let count = rates
                    .iter()
                    .filter(|&&k| {
                        let r = k as f64 / seeds as f64;
                        r >= lo - 1e-9 && r <= hi + 1e-9
                    })
                    .count();
                format!("{label} {count}")
            })
            .collect();
        println!(
            "{:9} successes per configuration {:?} of {seeds}; configurations: {}",
            kind.name(),
            rates,
            hist.join(", ")
        );
    }
}

/// Mean per-chunk RMS acceleration and jerk of the right end effector over `windows`.
fn chunk_means(records: &[EpisodeRecord], windows: core::ops::RangeFrom<usize>) -> (f64, f64) {
    let n = records.len().max(1) as f64;
    records.iter().fold((0.0, 0.0), |(a, j), r| {
        let w = r.chunk_smoothness(Effector::Right, windows.clone());
        (a + w.rms_accel / n, j + w.rms_jerk / n)
    })
}

/// The study's measure: per episode the RMS over chunk windows of each window's RMS.
fn chunk_rms(records: &[EpisodeRecord]) -> (f64, f64) {
    let n = records.len().max(1) as f64;
    records.iter().fold((0.0, 0.0), |(a, j), r| {
        let s = r.arm_smoothness();
        (a + s.right_chunk_acc / n, j + s.right_chunk_jerk / n)
    })
}

fn cut(base: f64, other: f64) -> f64 {
    100.0 * (1.0 - other / base)
}

/// 3. The correction and smoothing ceilings.
fn ceilings(seeds: u64) {
    println!();
    println!(
        "== 3. ceilings within the ±0.05 bound, episode seeds 0..{seeds} (the same episodes for all three)"
    );
    for kind in TaskKind::ALL {
        let faults = VlaFaults::calibrated(kind);
        let base = repeated(kind, seeds, Residual::None, faults);
        let correction = repeated(kind, seeds, Residual::Correction, faults);
        let smooth = repeated(kind, seeds, Residual::Smoothing, faults);
        let per_seed = |sets: &[Vec<EpisodeRecord>]| -> Vec<usize> {
            sets.iter().map(|s| successes(s)).collect()
        };
        let flat = |sets: &[Vec<EpisodeRecord>]| -> Vec<EpisodeRecord> {
            sets.iter().flatten().cloned().collect()
        };
        let (b, c, s) = (flat(&base), flat(&correction), flat(&smooth));
        let n = b.len();
        println!(
            "{:9} base {:5.1} % {:?}",
            kind.name(),
            percent(successes(&b), n),
            per_seed(&base)
        );
        println!(
            "          correction oracle {:5.1} % {:?}",
            percent(successes(&c), n),
            per_seed(&correction)
        );
        let gained = b
            .iter()
            .zip(&s)
            .filter(|(x, y)| !x.succeeded() && y.succeeded())
            .count();
        let lost = b
            .iter()
            .zip(&s)
            .filter(|(x, y)| x.succeeded() && !y.succeeded())
            .count();
        println!(
            "          smoothing oracle  {:5.1} % {:?} (of the same episodes: {gained} won, {lost} lost)",
            percent(successes(&s), n),
            per_seed(&smooth)
        );
        let windows = kind.smoothness_windows();
        let phase = match kind {
            TaskKind::Toss => format!("the throw (chunk windows {}..)", windows.start),
            _ => "the whole episode".to_owned(),
        };
        let (ba, bj) = chunk_means(&b, windows.clone());
        let (sa, sj) = chunk_means(&s, windows.clone());
        let (ca, cj) = chunk_means(&c, windows);
        println!(
            "          right hand over {phase}, mean per-chunk RMS: base {ba:.2} m/s², {bj:.0} m/s³; smoothing {sa:.2}, {sj:.0} (-{:.0} %, -{:.0} %); correction {ca:.2}, {cj:.0} (-{:.0} %, -{:.0} %)",
            cut(ba, sa),
            cut(bj, sj),
            cut(ba, ca),
            cut(bj, cj)
        );
        let (ba, bj) = chunk_rms(&b);
        let (sa, sj) = chunk_rms(&s);
        let (wa, wj) = chunk_means(&b, 0..);
        let (xa, xj) = chunk_means(&s, 0..);
        println!(
            "          whole episode: RMS over chunks {ba:.2} -> {sa:.2} m/s² (-{:.0} %), {bj:.0} -> {sj:.0} m/s³ (-{:.0} %); mean per chunk -{:.0} %, -{:.0} %",
            cut(ba, sa),
            cut(bj, sj),
            cut(wa, xa),
            cut(wj, xj)
        );
        if kind == TaskKind::Toss {
            let (ta, tj) = {
                let n = b.len() as f64;
                b.iter().fold((0.0, 0.0), |(a, j), r| {
                    let w = &r.smoothness.effectors[Effector::Right as usize];
                    let throw = &w.windows[kind.smoothness_windows().start.min(w.windows.len())..];
                    let rms = |f: fn(&hil_sim::metrics::WindowStats) -> f64| {
                        (throw.iter().map(|x| f(x).powi(2)).sum::<f64>()
                            / throw.len().max(1) as f64)
                            .sqrt()
                    };
                    (a + rms(|x| x.rms_accel) / n, j + rms(|x| x.rms_jerk) / n)
                })
            };
            let (ua, uj) = {
                let n = s.len() as f64;
                s.iter().fold((0.0, 0.0), |(a, j), r| {
                    let w = &r.smoothness.effectors[Effector::Right as usize];
                    let throw = &w.windows[kind.smoothness_windows().start.min(w.windows.len())..];
                    let rms = |f: fn(&hil_sim::metrics::WindowStats) -> f64| {
                        (throw.iter().map(|x| f(x).powi(2)).sum::<f64>()
                            / throw.len().max(1) as f64)
                            .sqrt()
                    };
                    (a + rms(|x| x.rms_accel) / n, j + rms(|x| x.rms_jerk) / n)
                })
            };
            println!(
                "          the throw, RMS over its chunks: {ta:.2} -> {ua:.2} m/s² (-{:.0} %), {tj:.0} -> {uj:.0} m/s³ (-{:.0} %)",
                cut(ta, ua),
                cut(tj, uj)
            );
        }
    }
}

/// 4. The faults' stated sizes, and the success of the base with each alone.
fn fault_parts(seeds: u64) {
    println!();
    println!(
        "== 4. the fault model per task, and success with one part alone (episode seeds 0..{seeds})"
    );
    for kind in TaskKind::ALL {
        let f = VlaFaults::calibrated(kind);
        println!(
            "{:9} systematic x{:.2}; spread {:.2} mm + drift {:.2} mm (two calls differ by {:.2} mm RMS over the execution region); roughness {:.2} mm RMS at {}-{} Hz; seam miss {:.2} mm, decaying over {} frames",
            kind.name(),
            f.systematic,
            1000.0 * f.spread_m,
            1000.0 * f.spread_drift_m,
            1000.0 * f.spread_rms_between_calls(),
            1000.0 * f.roughness_m,
            f.roughness_band_hz[0],
            f.roughness_band_hz[1],
            1000.0 * f.seam_m,
            f.seam_decay_frames
        );
        let none = VlaFaults {
            systematic: 0.0,
            ..VlaFaults::NONE
        };
        let parts = [
            ("no error at all", none),
            (
                "systematic alone",
                VlaFaults {
                    systematic: f.systematic,
                    ..VlaFaults::NONE
                },
            ),
            (
                "spread alone",
                VlaFaults {
                    spread_m: f.spread_m,
                    spread_drift_m: f.spread_drift_m,
                    ..none
                },
            ),
            (
                "roughness alone",
                VlaFaults {
                    roughness_m: f.roughness_m,
                    roughness_band_hz: f.roughness_band_hz,
                    ..none
                },
            ),
            (
                "seam alone",
                VlaFaults {
                    seam_m: f.seam_m,
                    seam_decay_frames: f.seam_decay_frames,
                    ..none
                },
            ),
            (
                "sampling faults alone",
                VlaFaults {
                    systematic: 0.0,
                    ..f
                },
            ),
            ("all (calibrated)", f),
        ];
        let line: Vec<String> = parts
            .iter()
            .map(|(label, model)| {
                let runs: Vec<EpisodeRecord> = repeated(kind, seeds, Residual::None, *model)
                    .into_iter()
                    .flatten()
                    .collect();
                format!("{label} {:.0} %", percent(successes(&runs), runs.len()))
            })
            .collect();
        println!("          {}", line.join("; "));
    }
}

/// What the older calibration compared: execution modes and operators, in both loops.
trait Episode: Sized {
    fn make(config: TaskConfig, seed: u64, mode: ExecutionMode) -> Self;
    fn actor(self, actor: impl Actor + 'static) -> Self;
    fn operator(self, op: impl Operator + 'static) -> Self;
    fn finish(self) -> EpisodeRecord;
}

impl Episode for ReferenceLoop<'static> {
    fn make(config: TaskConfig, seed: u64, mode: ExecutionMode) -> Self {
        ReferenceLoop::new(config, seed, mode)
    }
    fn actor(self, actor: impl Actor + 'static) -> Self {
        self.with_actor(actor)
    }
    fn operator(self, op: impl Operator + 'static) -> Self {
        self.with_operator(op)
    }
    fn finish(self) -> EpisodeRecord {
        self.run()
    }
}

impl Episode for SimLoop<'static> {
    fn make(config: TaskConfig, seed: u64, mode: ExecutionMode) -> Self {
        SimLoop::new(config, seed, mode)
    }
    fn actor(self, actor: impl Actor + 'static) -> Self {
        self.with_actor(actor)
    }
    fn operator(self, op: impl Operator + 'static) -> Self {
        self.with_operator(op)
    }
    fn finish(self) -> EpisodeRecord {
        self.run()
    }
}

const MODES: [(&str, ExecutionMode, bool, Option<InterventionMode>); 5] = [
    ("async", ExecutionMode::Asynchronous, false, None),
    ("sync", ExecutionMode::Synchronous, false, None),
    ("oracle", ExecutionMode::Asynchronous, true, None),
    (
        "op-abs",
        ExecutionMode::Asynchronous,
        false,
        Some(InterventionMode::Absolute),
    ),
    (
        "op-res",
        ExecutionMode::Asynchronous,
        false,
        Some(InterventionMode::Residual),
    ),
];

/// 5. Modes and operators, one loop.
fn modes<L: Episode>(name: &str, seeds: u64) {
    println!("-- {name}");
    for kind in TaskKind::ALL {
        let line: Vec<String> = MODES
            .iter()
            .map(|(label, mode, oracle, operator)| {
                let (mut ok, mut n) = (0, 0);
                for seed in 0..seeds {
                    for config in TaskConfig::eval_set(kind) {
                        let mut lp = L::make(config, episode_seed(seed, config), *mode);
                        if *oracle {
                            lp = lp.actor(OracleActor::new(kind));
                        }
                        if let Some(m) = operator {
                            lp = lp.operator(SimOperator::new(kind, OperatorConfig::new(*m)));
                        }
                        ok += usize::from(lp.finish().succeeded());
                        n += 1;
                    }
                }
                format!("{label} {:.1} %", percent(ok, n))
            })
            .collect();
        println!("{:9} {}", kind.name(), line.join(", "));
    }
}

fn throughput<L: Episode>(name: &str) {
    let start = Instant::now();
    let mut episodes = 0;
    for seed in 0..5 {
        for config in TaskConfig::eval_set(TaskKind::Toss) {
            let _ = L::make(
                config,
                episode_seed(seed, config),
                ExecutionMode::Asynchronous,
            )
            .finish();
            episodes += 1;
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{name} toss throughput: {:.0} episodes/s ({episodes} episodes in {secs:.2} s)",
        episodes as f64 / secs
    );
}

mod figure {
    //! One toss episode's right hand under the base policy and both oracles.

    use super::*;
    use plotters::prelude::*;

    /// Per frame: world position, speed, and |jerk| (third difference at 30 Hz) of the
    /// right end effector, from the plant's measured states.
    pub struct Track {
        pub label: String,
        pub colour: RGBColor,
        pub position: Vec<[f64; 3]>,
        pub speed: Vec<f64>,
        pub jerk: Vec<f64>,
    }

    pub fn track(record: &EpisodeRecord, label: &str, colour: RGBColor) -> Track {
        let home = hil_sim::tasks::HOME[Effector::Right as usize];
        let states: Vec<_> = core::iter::once(record.initial_state)
            .chain(record.frames.iter().map(|f| f.state))
            .collect();
        let position: Vec<[f64; 3]> = states
            .iter()
            .map(|s| {
                let p = home + state_position(s, Effector::Right);
                [p[0], p[1], p[2]]
            })
            .collect();
        let v = Effector::Right.velocity_base();
        debug_assert!(v >= VELOCITY_BASE);
        let speed = states
            .iter()
            .map(|s| {
                (0..3)
                    .map(|k| f64::from(s.0[v + k]).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let f3 = 30.0f64.powi(3);
        let jerk = (0..position.len())
            .map(|t| {
                if t < 3 {
                    return 0.0;
                }
                (0..3)
                    .map(|k| {
                        let p = |i: usize| position[i][k];
                        ((p(t) - 3.0 * p(t - 1) + 3.0 * p(t - 2) - p(t - 3)) * f3).powi(2)
                    })
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        Track {
            label: format!("{label} ({:?})", record.outcome),
            colour,
            position,
            speed,
            jerk,
        }
    }

    /// What a panel plots of a track, one value per frame.
    type Panel = Box<dyn Fn(&Track) -> Vec<f64>>;

    pub fn draw(path: &str, title: &str, tracks: &[Track], seams: &[u32]) -> Result<(), String> {
        let font = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ]
        .iter()
        .find_map(|p| std::fs::read(p).ok())
        .ok_or("no DejaVu Sans font (apt-get install fonts-dejavu-core)")?;
        let font: &'static [u8] = Box::leak(font.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, font)
            .map_err(|_| "unusable font")?;
        let err = |e: DrawingAreaErrorKind<_>| format!("{e:?}");
        let root = BitMapBackend::new(path, (1400, 1700)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(title, ("sans-serif", 26)).map_err(err)?;
        let frames = tracks.iter().map(|t| t.position.len()).max().unwrap_or(1) as f64;
        let panels: [(&str, Panel); 5] = [
            (
                "x, m (forward)",
                Box::new(|t: &Track| t.position.iter().map(|p| p[0]).collect()),
            ),
            (
                "y, m (left)",
                Box::new(|t: &Track| t.position.iter().map(|p| p[1]).collect()),
            ),
            (
                "z, m (up)",
                Box::new(|t: &Track| t.position.iter().map(|p| p[2]).collect()),
            ),
            ("speed, m/s", Box::new(|t: &Track| t.speed.clone())),
            ("|jerk|, m/s³", Box::new(|t: &Track| t.jerk.clone())),
        ];
        let areas = root.split_evenly((panels.len(), 1));
        for (i, (area, (label, values))) in areas.iter().zip(panels.iter()).enumerate() {
            let series: Vec<Vec<f64>> = tracks.iter().map(values).collect();
            let (lo, hi) = series
                .iter()
                .flatten()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                    (a.min(v), b.max(v))
                });
            let pad = ((hi - lo) * 0.08).max(1e-3);
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(80)
                .build_cartesian_2d(0f64..frames, (lo - pad)..(hi + pad))
                .map_err(err)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .light_line_style(RGBColor(238, 238, 238))
                .x_label_formatter(&|x| format!("{x:.0}"))
                .x_desc("frame (30 Hz); dotted lines: chunk handovers")
                .y_desc(*label)
                .label_style(("sans-serif", 15))
                .axis_desc_style(("sans-serif", 17))
                .draw()
                .map_err(err)?;
            for &s in seams {
                chart
                    .draw_series(DashedLineSeries::new(
                        [(f64::from(s), lo - pad), (f64::from(s), hi + pad)],
                        3,
                        5,
                        RGBColor(150, 150, 150).stroke_width(1),
                    ))
                    .map_err(err)?;
            }
            for (t, values) in tracks.iter().zip(&series) {
                let colour = t.colour;
                let line = chart
                    .draw_series(LineSeries::new(
                        values.iter().enumerate().map(|(f, v)| (f as f64, *v)),
                        colour.stroke_width(2),
                    ))
                    .map_err(err)?;
                if i == 0 {
                    line.label(t.label.clone()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
                    });
                }
            }
            if i == 0 {
                chart
                    .configure_series_labels()
                    .label_font(("sans-serif", 17))
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .position(SeriesLabelPosition::UpperLeft)
                    .draw()
                    .map_err(err)?;
            }
        }
        root.present().map_err(err)
    }
}

fn draw_figure(path: &str) {
    use plotters::style::RGBColor;
    // A mid bin (configuration 7: middle object, mid-distance bin on the left), the first
    // episode seed whose base episode fails while both oracles' succeed.
    let kind = TaskKind::Toss;
    let config = TaskConfig::new(kind, 7);
    let faults = VlaFaults::calibrated(kind);
    let chosen = (0..200u64)
        .map(|s| episode_seed(s, config))
        .find_map(|seed| {
            let base = run(kind, config, seed, Residual::None, faults);
            let smooth = run(kind, config, seed, Residual::Smoothing, faults);
            let correct = run(kind, config, seed, Residual::Correction, faults);
            (!base.succeeded() && smooth.succeeded() && correct.succeeded())
                .then_some((seed, base, smooth, correct))
        });
    let Some((seed, base, smooth, correct)) = chosen else {
        println!("figure: no episode found");
        return;
    };
    let tracks = [
        figure::track(&base, "base policy", RGBColor(200, 40, 40)),
        figure::track(&smooth, "smoothing oracle", RGBColor(30, 110, 200)),
        figure::track(&correct, "correction oracle", RGBColor(20, 150, 60)),
    ];
    let last = base.frames.len().max(smooth.frames.len()) as u32;
    let seams: Vec<u32> = (1..)
        .map(|k| k * BUDGET as u32)
        .take_while(|f| *f < last)
        .collect();
    let title = format!(
        "toss configuration {} (episode seed {seed:#x}): right end effector, real stack",
        config.index
    );
    match figure::draw(path, &title, &tracks, &seams) {
        Ok(()) => println!("figure: {path} (toss configuration 7, episode seed {seed:#x})"),
        Err(e) => println!("figure: {e}"),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seeds: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(10);
    let figure = args
        .iter()
        .position(|a| a == "--figure")
        .and_then(|i| args.get(i + 1))
        .cloned();
    println!("machine: {}", machine());
    let start = Instant::now();
    base_rates(seeds);
    per_configuration(2 * seeds);
    ceilings(seeds);
    fault_parts(seeds);
    println!();
    println!("== 5. execution modes and operators, episode seeds 0..{seeds}");
    modes::<ReferenceLoop>("reference loop (idealised)", seeds);
    modes::<SimLoop>("real stack, frame executor on classic CAN", seeds);
    throughput::<ReferenceLoop>("reference loop");
    throughput::<SimLoop>("real stack");
    if let Some(path) = figure {
        draw_figure(&path);
    }
    println!("total {:.0} s", start.elapsed().as_secs_f64());
}
