//! The study's pictures, each with a legend, axis units and intervals, and the default
//! method drawn over the ablations:
//!
//! - `curves-<task>.png`: success on the nominal set against episodes, the default with its
//!   bootstrap band, every other condition with bootstrap whiskers, the base policy's rate
//!   as a line and the paper's Table 1 as points;
//! - `training-<task>.png`: training success and the operator's intervention rate per
//!   block of episodes, one panel each, with Wilson bands on the default's pooled episodes;
//! - `smoothness-<task>.png`: the right end effector per chunk, base against tuned, per
//!   condition, with bootstrap whiskers across seeds.
//!
//! A picture with nothing to draw is not drawn: [`Drawn::NoData`] says which runs lack
//! what it needs.

use super::{
    CHUNK_MEASURES, CheckpointSummary, ConditionSummary, DEFAULT_CONDITION, Interval, StudySummary,
    base_and_tuned,
};
use crate::report::{percent_chart, plot_error, write_png};
use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// Whether a plot was drawn, or why not.
pub(super) enum Drawn {
    /// Written.
    Yes,
    /// Nothing to draw; the reason names the runs that lack the data.
    NoData(String),
}

/// A study plot: the summary, the task, the file to write.
pub(super) type Plot = fn(&StudySummary, &str, &Path) -> Result<Drawn>;

/// The paper's Table 1: success at each checkpoint of its one run per task (18 toss, 12
/// pen-cap and 10 box-open evaluation episodes a point).
pub const PAPER_TABLE_1: [(&str, [(u32, f64); 4]); 3] = [
    ("toss", [(0, 0.39), (150, 0.72), (200, 0.83), (250, 0.94)]),
    (
        "pen-cap",
        [(0, 0.08), (150, 0.67), (200, 0.75), (250, 0.83)],
    ),
    (
        "box-open",
        [(0, 0.30), (150, 0.20), (200, 0.40), (250, 0.90)],
    ),
];

/// The default method's colour; the other conditions take [`OTHERS`] in turn.
const DEFAULT_COLOUR: RGBColor = RGBColor(20, 80, 200);
/// The paper's points.
const PAPER_COLOUR: RGBColor = RGBColor(200, 30, 30);
/// The base policy's line.
const BASE_COLOUR: RGBColor = RGBColor(110, 110, 110);
const OTHERS: [RGBColor; 7] = [
    RGBColor(230, 120, 20),
    RGBColor(40, 150, 60),
    RGBColor(150, 60, 170),
    RGBColor(0, 150, 150),
    RGBColor(170, 110, 40),
    RGBColor(220, 90, 160),
    RGBColor(90, 90, 90),
];

/// Width of the legend panel right of a chart, pixels.
const LEGEND_WIDTH: u32 = 330;

/// The conditions of `task`, the default first, each with its colour.
fn conditions_of<'a>(study: &'a StudySummary, task: &str) -> Vec<(&'a ConditionSummary, RGBColor)> {
    let mut conditions: Vec<&ConditionSummary> =
        study.conditions.iter().filter(|c| c.task == task).collect();
    conditions.sort_by_key(|c| c.condition != DEFAULT_CONDITION);
    let mut others = OTHERS.iter().cycle();
    conditions
        .into_iter()
        .map(|c| {
            let colour = if c.condition == DEFAULT_CONDITION {
                DEFAULT_COLOUR
            } else {
                *others.next().unwrap_or(&BASE_COLOUR)
            };
            (c, colour)
        })
        .collect()
}

/// `condition seeds a, b, c` for each condition: the runs a message is about.
fn runs_named(conditions: &[(&ConditionSummary, RGBColor)]) -> String {
    conditions
        .iter()
        .map(|(c, _)| format!("{} seeds {}", c.condition, seeds_list(&c.seeds)))
        .collect::<Vec<_>>()
        .join("; ")
}

fn seeds_list(seeds: &[u64]) -> String {
    seeds
        .iter()
        .map(u64::to_string)
        .collect::<Vec<_>>()
        .join(", ")
}

/// One line of a legend panel.
enum Key {
    /// A line, `width` pixels, dashed or not.
    Line(RGBColor, u32, bool),
    /// A translucent band.
    Band(RGBColor),
    /// A triangle marker joined by a dotted line.
    Triangle(RGBColor),
    /// A light and a dark bar.
    Bars(RGBColor),
    /// A whisker.
    Whisker,
    /// Text only.
    Note,
}

/// Draws `keys` top down in `area`, each a swatch and its text.
fn legend(area: &DrawingArea<BitMapBackend<'_>, Shift>, keys: &[(Key, String)]) -> Result<()> {
    let text = ("sans-serif", 14).into_font().color(&BLACK);
    let mut y = 60;
    for (key, label) in keys {
        let (x0, x1) = (10, 40);
        match key {
            Key::Line(colour, width, false) => area
                .draw(&PathElement::new(
                    [(x0, y), (x1, y)],
                    colour.stroke_width(*width),
                ))
                .map_err(plot_error)?,
            Key::Line(colour, width, true) => {
                for x in (x0..x1).step_by(8) {
                    area.draw(&PathElement::new(
                        [(x, y), ((x + 4).min(x1), y)],
                        colour.stroke_width(*width),
                    ))
                    .map_err(plot_error)?;
                }
            }
            Key::Band(colour) => area
                .draw(&Rectangle::new(
                    [(x0, y - 6), (x1, y + 6)],
                    colour.mix(0.2).filled(),
                ))
                .map_err(plot_error)?,
            Key::Triangle(colour) => {
                area.draw(&TriangleMarker::new(((x0 + x1) / 2, y), 6, colour.filled()))
                    .map_err(plot_error)?;
            }
            Key::Bars(colour) => {
                area.draw(&Rectangle::new(
                    [(x0, y - 7), (x0 + 13, y + 7)],
                    colour.mix(0.35).filled(),
                ))
                .map_err(plot_error)?;
                area.draw(&Rectangle::new(
                    [(x0 + 16, y - 7), (x1, y + 7)],
                    colour.filled(),
                ))
                .map_err(plot_error)?;
            }
            Key::Whisker => {
                let mid = (x0 + x1) / 2;
                for path in [
                    vec![(mid, y - 7), (mid, y + 7)],
                    vec![(mid - 4, y - 7), (mid + 4, y - 7)],
                    vec![(mid - 4, y + 7), (mid + 4, y + 7)],
                ] {
                    area.draw(&PathElement::new(path, BLACK.stroke_width(1)))
                        .map_err(plot_error)?;
                }
            }
            Key::Note => {}
        }
        // Long labels wrap at about 34 characters.
        let mut line = String::new();
        let mut lines = Vec::new();
        for word in label.split_whitespace() {
            if !line.is_empty() && line.len() + word.len() > 34 {
                lines.push(std::mem::take(&mut line));
            }
            if !line.is_empty() {
                line.push(' ');
            }
            line.push_str(word);
        }
        lines.push(line);
        for (k, l) in lines.iter().enumerate() {
            area.draw(&Text::new(
                l.clone(),
                (x1 + 10, y - 8 + 17 * k as i32),
                text.clone(),
            ))
            .map_err(plot_error)?;
        }
        y += 17 * lines.len() as i32 + 10;
    }
    Ok(())
}

/// `curves-<task>.png`.
pub(super) fn curves(study: &StudySummary, task: &str, path: &Path) -> Result<Drawn> {
    let conditions: Vec<_> = conditions_of(study, task)
        .into_iter()
        .filter(|(c, _)| !c.checkpoints.is_empty())
        .collect();
    if conditions.is_empty() {
        return Ok(Drawn::NoData(format!(
            "no {task} run has an evaluation point"
        )));
    }
    let paper = PAPER_TABLE_1.iter().find(|(t, _)| *t == task).map(|p| p.1);
    let max = conditions
        .iter()
        .flat_map(|(c, _)| c.checkpoints.iter().map(|p| p.episodes))
        .chain(paper.iter().flat_map(|p| p.iter().map(|q| q.0)))
        .max()
        .unwrap_or(1)
        .max(1);
    let x_max = max + max / 20 + 1;
    let base = conditions
        .iter()
        .find_map(|(c, _)| c.checkpoints.first().filter(|p| p.episodes == 0))
        .map(|p| (p.nominal.mean, p.seeds));
    // Conditions at the same checkpoint would hide each other's whiskers: each is drawn a
    // little to its side.
    let spread = (max / 100).max(1);
    let dodge = |k: usize| (k as u32 + 1) * spread;
    write_png(path, (1200, 600), |root| {
        let (left, right) = root.split_horizontally(1200 - LEGEND_WIDTH);
        let mut chart = percent_chart(
            &left,
            &format!("{task}: success on the nominal evaluation set"),
            x_max,
            "cumulative episodes (seed episodes included)",
            "success rate, %",
        )?;
        let mut keys = Vec::new();
        if let Some((rate, seeds)) = base {
            chart
                .draw_series(DashedLineSeries::new(
                    [(0, 100.0 * rate), (x_max, 100.0 * rate)],
                    8,
                    6,
                    BASE_COLOUR.stroke_width(2),
                ))
                .map_err(plot_error)?;
            keys.push((
                Key::Line(BASE_COLOUR, 2, true),
                format!(
                    "base policy here: {:.1} % (episode 0, {seeds} seeds)",
                    100.0 * rate
                ),
            ));
        }
        // The default's band under everything; the ablations thin with whiskers; the
        // default's line last, over them.
        for (c, colour) in conditions
            .iter()
            .filter(|(c, _)| c.condition == DEFAULT_CONDITION)
        {
            let mut band: Vec<(u32, f64)> = c
                .checkpoints
                .iter()
                .map(|p| (p.episodes, 100.0 * p.nominal.bootstrap.hi))
                .collect();
            band.extend(
                c.checkpoints
                    .iter()
                    .rev()
                    .map(|p| (p.episodes, 100.0 * p.nominal.bootstrap.lo)),
            );
            chart
                .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.2))))
                .map_err(plot_error)?;
        }
        for (k, (c, colour)) in conditions.iter().enumerate().rev() {
            let emphasised = c.condition == DEFAULT_CONDITION;
            let at = |p: &CheckpointSummary| p.episodes + if emphasised { 0 } else { dodge(k) };
            let points: Vec<(u32, f64)> = c
                .checkpoints
                .iter()
                .map(|p| (at(p), 100.0 * p.nominal.mean))
                .collect();
            if !emphasised {
                chart
                    .draw_series(c.checkpoints.iter().map(|p| {
                        ErrorBar::new_vertical(
                            at(p),
                            100.0 * p.nominal.bootstrap.lo,
                            100.0 * p.nominal.mean,
                            100.0 * p.nominal.bootstrap.hi,
                            colour.mix(0.8).stroke_width(1),
                            6,
                        )
                    }))
                    .map_err(plot_error)?;
            }
            let width = if emphasised { 4 } else { 2 };
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(width)))
                .map_err(plot_error)?;
            chart
                .draw_series(
                    points
                        .iter()
                        .map(|&p| Circle::new(p, if emphasised { 5 } else { 3 }, colour.filled())),
                )
                .map_err(plot_error)?;
        }
        for (c, colour) in &conditions {
            let emphasised = c.condition == DEFAULT_CONDITION;
            keys.push((
                Key::Line(*colour, if emphasised { 4 } else { 2 }, false),
                format!("{} ({} seeds): mean over seeds", c.condition, c.seeds.len()),
            ));
        }
        if let Some(points) = paper {
            let pixels: Vec<(u32, f64)> = points.iter().map(|&(e, r)| (e, 100.0 * r)).collect();
            chart
                .draw_series(DashedLineSeries::new(
                    pixels.clone(),
                    3,
                    5,
                    PAPER_COLOUR.stroke_width(1),
                ))
                .map_err(plot_error)?;
            chart
                .draw_series(
                    pixels
                        .iter()
                        .map(|&p| TriangleMarker::new(p, 7, PAPER_COLOUR.filled())),
                )
                .map_err(plot_error)?;
            keys.push((
                Key::Triangle(PAPER_COLOUR),
                "the paper's Table 1 (one run on the real robot)".to_owned(),
            ));
        }
        if conditions
            .iter()
            .any(|(c, _)| c.condition == DEFAULT_CONDITION)
        {
            keys.push((
                Key::Band(DEFAULT_COLOUR),
                "default: bootstrap 95 % interval across seeds".to_owned(),
            ));
        }
        if conditions
            .iter()
            .any(|(c, _)| c.condition != DEFAULT_CONDITION)
        {
            keys.push((
                Key::Whisker,
                "others: bootstrap 95 % across seeds (drawn beside their checkpoint)".to_owned(),
            ));
        }
        legend(&right, &keys)
    })?;
    Ok(Drawn::Yes)
}

/// `training-<task>.png`.
pub(super) fn training(study: &StudySummary, task: &str, path: &Path) -> Result<Drawn> {
    let all = conditions_of(study, task);
    let conditions: Vec<_> = all
        .iter()
        .filter(|(c, _)| !c.training.is_empty())
        .copied()
        .collect();
    if conditions.is_empty() {
        return Ok(Drawn::NoData(format!(
            "no {task} report holds training blocks (runs: {})",
            runs_named(&all)
        )));
    }
    let max = conditions
        .iter()
        .flat_map(|(c, _)| c.training.iter().map(|b| b.last))
        .max()
        .unwrap_or(1)
        .max(1);
    write_png(path, (1200, 760), |root| {
        let (left, right) = root.split_horizontally(1200 - LEGEND_WIDTH);
        let left = left
            .titled(
                &format!("{task}: training episodes, per block of episodes"),
                ("sans-serif", 22),
            )
            .map_err(plot_error)?;
        let panels = left.split_evenly((2, 1));
        type Rate = fn(&super::TrainingSummary) -> (f64, Interval);
        let measures: [(&str, Rate); 2] = [
            ("success, % of the block's episodes", |b| {
                (b.success_rate, b.success_interval)
            }),
            ("operator intervened, % of the block's episodes", |b| {
                (b.intervention_rate, b.intervention_interval)
            }),
        ];
        for (area, (y_desc, measure)) in panels.iter().zip(measures) {
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(55)
                .build_cartesian_2d(0u32..max + 1, 0f64..100f64)
                .map_err(plot_error)?;
            chart
                .configure_mesh()
                .x_desc("training episode (block midpoint)")
                .y_desc(y_desc)
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(plot_error)?;
            let mid = |b: &super::TrainingSummary| (b.first + b.last) / 2;
            // The default's band under every line, its line over them.
            for (c, colour) in conditions
                .iter()
                .filter(|(c, _)| c.condition == DEFAULT_CONDITION)
            {
                let mut band: Vec<(u32, f64)> = c
                    .training
                    .iter()
                    .map(|b| (mid(b), 100.0 * measure(b).1.hi))
                    .collect();
                band.extend(
                    c.training
                        .iter()
                        .rev()
                        .map(|b| (mid(b), 100.0 * measure(b).1.lo)),
                );
                chart
                    .draw_series(std::iter::once(Polygon::new(band, colour.mix(0.2))))
                    .map_err(plot_error)?;
            }
            for (c, colour) in conditions.iter().rev() {
                let emphasised = c.condition == DEFAULT_CONDITION;
                chart
                    .draw_series(LineSeries::new(
                        c.training
                            .iter()
                            .map(|b| (mid(b), 100.0 * measure(b).0))
                            .collect::<Vec<_>>(),
                        colour.stroke_width(if emphasised { 3 } else { 1 }),
                    ))
                    .map_err(plot_error)?;
            }
        }
        let mut keys: Vec<(Key, String)> = conditions
            .iter()
            .map(|(c, colour)| {
                let emphasised = c.condition == DEFAULT_CONDITION;
                (
                    Key::Line(*colour, if emphasised { 3 } else { 1 }, false),
                    format!("{} ({} seeds): mean over seeds", c.condition, c.seeds.len()),
                )
            })
            .collect();
        if conditions
            .iter()
            .any(|(c, _)| c.condition == DEFAULT_CONDITION)
        {
            keys.push((
                Key::Band(DEFAULT_COLOUR),
                "default: Wilson 95 % interval on the block's pooled episodes".to_owned(),
            ));
        } else {
            keys.push((
                Key::Note,
                "no default condition: intervals are in study.json".to_owned(),
            ));
        }
        legend(&right, &keys)
    })?;
    Ok(Drawn::Yes)
}

/// `smoothness-<task>.png`.
pub(super) fn smoothness(study: &StudySummary, task: &str, path: &Path) -> Result<Drawn> {
    let all = conditions_of(study, task);
    let bars: Vec<(
        &ConditionSummary,
        RGBColor,
        &CheckpointSummary,
        &CheckpointSummary,
    )> = all
        .iter()
        .filter_map(|&(c, colour)| {
            let (base, last) = base_and_tuned(c)?;
            (base.chunks.measured() && last.chunks.measured()).then_some((c, colour, base, last))
        })
        .collect();
    if bars.is_empty() {
        return Ok(Drawn::NoData(format!(
            "no {task} report holds per-chunk smoothness at the base and a later point; \
             rerun these with the current smoothrl: {}",
            runs_named(&all)
        )));
    }
    let left_out: Vec<String> = all
        .iter()
        .filter(|(c, _)| !bars.iter().any(|b| b.0.condition == c.condition))
        .map(|(c, _)| format!("{} (seeds {})", c.condition, seeds_list(&c.seeds)))
        .collect();
    write_png(path, (1200, 900), |root| {
        let (left, right) = root.split_horizontally(1200 - LEGEND_WIDTH);
        let left = left
            .titled(
                &format!("{task}: right end effector on the nominal set"),
                ("sans-serif", 22),
            )
            .map_err(plot_error)?;
        let names: Vec<String> = bars
            .iter()
            .map(|(c, _, base, _)| {
                let measured = base.seeds - base.chunks_unmeasured.len();
                format!("{} ({measured} seeds)", c.condition)
            })
            .collect();
        let panels = left.split_evenly((3, 1));
        for (k, (area, (label, measure, _))) in panels.iter().zip(CHUNK_MEASURES).enumerate() {
            // A mean from one seed has no spread: its whisker is a point.
            let interval_of = |p: &CheckpointSummary, k: usize| {
                p.chunk_intervals.map(|i| i[k]).unwrap_or(Interval {
                    lo: measure(&p.chunks),
                    hi: measure(&p.chunks),
                })
            };
            let top = bars
                .iter()
                .flat_map(|(_, _, b, l)| [interval_of(b, k).hi, interval_of(l, k).hi])
                .fold(0.0, f64::max)
                .max(1e-9)
                * 1.15;
            let slots = bars.len() as f64;
            let mut chart = ChartBuilder::on(area)
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(65)
                .build_cartesian_2d(0f64..slots, 0f64..top)
                .map_err(plot_error)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(bars.len() * 2 + 1)
                .x_label_formatter(&|x| {
                    let slot = x.floor() as usize;
                    if (x - x.floor() - 0.5).abs() < 0.01 {
                        names.get(slot).cloned().unwrap_or_default()
                    } else {
                        String::new()
                    }
                })
                .y_desc(label)
                .label_style(("sans-serif", 13))
                .draw()
                .map_err(plot_error)?;
            for (slot, (_, colour, base, last)) in bars.iter().enumerate() {
                let x = slot as f64;
                for (p, (x0, x1), fill) in [
                    (base, (x + 0.12, x + 0.48), colour.mix(0.35)),
                    (last, (x + 0.52, x + 0.88), colour.mix(1.0)),
                ] {
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(x0, 0.0), (x1, measure(&p.chunks))],
                            fill.filled(),
                        )))
                        .map_err(plot_error)?;
                    let i = interval_of(p, k);
                    chart
                        .draw_series(std::iter::once(ErrorBar::new_vertical(
                            (x0 + x1) / 2.0,
                            i.lo,
                            measure(&p.chunks),
                            i.hi,
                            BLACK.stroke_width(1),
                            8,
                        )))
                        .map_err(plot_error)?;
                }
            }
        }
        let mut keys: Vec<(Key, String)> = bars
            .iter()
            .map(|(c, colour, _, last)| {
                (
                    Key::Bars(*colour),
                    format!(
                        "{}: light the base policy, dark after {} episodes",
                        c.condition, last.episodes
                    ),
                )
            })
            .collect();
        keys.push((
            Key::Whisker,
            "bootstrap 95 % interval across the seeds that measured it".to_owned(),
        ));
        if !left_out.is_empty() {
            keys.push((
                Key::Note,
                format!(
                    "left out, their reports predate per-chunk smoothness: {}",
                    left_out.join("; ")
                ),
            ));
        }
        legend(&right, &keys)
    })?;
    Ok(Drawn::Yes)
}
