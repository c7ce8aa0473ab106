//! A multi-seed study: the reports of many runs, pooled per task, condition and checkpoint,
//! with 95 % intervals, written as `study.json`, `table.md` and plots.
//!
//! Two intervals are given for every mean success rate, because they answer different
//! questions:
//!
//! * **Wilson** on the pooled trials (every evaluation episode of every seed): how well
//!   the rate is known if the seeds were one long run. It ignores seed-to-seed variation.
//! * **Bootstrap across seeds** (the seeds' own rates resampled with replacement): how
//!   well the mean over training runs is known. With few seeds it is the honest one.
//!
//! A gap between two conditions is the difference of their seed means, with a bootstrap
//! interval that resamples each condition's seeds independently.

mod plots;

use crate::report::{CheckpointResult, ChunkSmoothness, Report, TrainingBlock};
use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// z for a two-sided 95 % interval.
const Z95: f64 = 1.959_964;
/// Bootstrap resamples per interval.
const RESAMPLES: usize = 4000;
/// Seed of the bootstrap's generator (the intervals are reproducible).
const BOOTSTRAP_SEED: u64 = 0x5EED_B007;

/// A lower and an upper bound.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Lower bound.
    pub lo: f64,
    /// Upper bound.
    pub hi: f64,
}

/// The Wilson score interval (95 %) of `successes` in `trials` (`[0, 1]` for no trials).
pub fn wilson(successes: u32, trials: u32) -> Interval {
    if trials == 0 {
        return Interval { lo: 0.0, hi: 1.0 };
    }
    let n = f64::from(trials);
    let p = f64::from(successes.min(trials)) / n;
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Interval {
        lo: (centre - half).max(0.0),
        hi: (centre + half).min(1.0),
    }
}

fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        0.0
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

/// The 2.5 % and 97.5 % quantiles of `draws` (sorted in place).
fn percentile_interval(draws: &mut [f64]) -> Interval {
    draws.sort_by(f64::total_cmp);
    let at = |q: f64| draws[((draws.len() - 1) as f64 * q).round() as usize];
    Interval {
        lo: at(0.025),
        hi: at(0.975),
    }
}

fn resample_mean(xs: &[f64], rng: &mut ChaCha8Rng) -> f64 {
    let sum: f64 = (0..xs.len()).map(|_| xs[rng.gen_range(0..xs.len())]).sum();
    sum / xs.len() as f64
}

/// Percentile bootstrap interval (95 %) of the mean of `xs` (`None` for no values).
pub fn bootstrap_mean(xs: &[f64]) -> Option<Interval> {
    if xs.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(BOOTSTRAP_SEED);
    let mut draws: Vec<f64> = (0..RESAMPLES)
        .map(|_| resample_mean(xs, &mut rng))
        .collect();
    Some(percentile_interval(&mut draws))
}

/// Percentile bootstrap interval (95 %) of `mean(a) − mean(b)`, each resampled on its own.
pub fn bootstrap_gap(a: &[f64], b: &[f64]) -> Option<Interval> {
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(BOOTSTRAP_SEED ^ 1);
    let mut draws: Vec<f64> = (0..RESAMPLES)
        .map(|_| resample_mean(a, &mut rng) - resample_mean(b, &mut rng))
        .collect();
    Some(percentile_interval(&mut draws))
}

/// One finished run of the study.
#[derive(Debug, Clone)]
pub struct StudyRun {
    /// Task.
    pub task: String,
    /// Condition (`default` or an ablation's name).
    pub condition: String,
    /// Run seed.
    pub seed: u64,
    /// Its report.
    pub report: Report,
}

/// Success on one evaluation set at one checkpoint, over the seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pooled {
    /// Mean of the seeds' success rates.
    pub mean: f64,
    /// Successes over every seed's trials.
    pub successes: u32,
    /// Trials over every seed.
    pub trials: u32,
    /// Wilson interval of the pooled trials.
    pub wilson: Interval,
    /// Bootstrap interval of the mean across seeds.
    pub bootstrap: Interval,
    /// Each seed's rate, in seed order.
    pub per_seed: Vec<f64>,
}

impl Pooled {
    fn of(rates: &[(u32, u32)]) -> Option<Self> {
        let per_seed: Vec<f64> = rates
            .iter()
            .filter(|(_, t)| *t > 0)
            .map(|&(s, t)| f64::from(s) / f64::from(t))
            .collect();
        let bootstrap = bootstrap_mean(&per_seed)?;
        let successes = rates.iter().map(|r| r.0).sum();
        let trials = rates.iter().map(|r| r.1).sum();
        Some(Self {
            mean: mean(&per_seed),
            successes,
            trials,
            wilson: wilson(successes, trials),
            bootstrap,
            per_seed,
        })
    }
}

/// One checkpoint of one (task, condition).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointSummary {
    /// Cumulative episodes (0: the base policy).
    pub episodes: u32,
    /// Seeds that reached it.
    pub seeds: usize,
    /// The nominal evaluation set.
    pub nominal: Pooled,
    /// The held-out set (varied resets), where the runs had one.
    pub held_out: Option<Pooled>,
    /// Mean RMS end-effector acceleration on the nominal set, m/s².
    pub rms_acc: f64,
    /// Mean RMS end-effector jerk on the nominal set, m/s³.
    pub rms_jerk: f64,
    /// The right end effector per chunk and across handovers: each the mean over the
    /// seeds whose reports measured it (0: none did).
    #[serde(flatten)]
    pub chunks: ChunkSmoothness,
    /// Bootstrap 95 % intervals across those seeds of the three [`ChunkSmoothness`]
    /// measures, in their order; `None` where no report measured them.
    #[serde(default)]
    pub chunk_intervals: Option<[Interval; 3]>,
    /// Seeds whose reports hold no per-chunk smoothness here (they predate it).
    #[serde(default)]
    pub chunks_unmeasured: Vec<u64>,
}

/// Training episodes `first..=last`, over the seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// First episode.
    pub first: u32,
    /// Last episode.
    pub last: u32,
    /// Mean training success rate.
    pub success_rate: f64,
    /// Mean fraction of episodes the operator intervened in.
    pub intervention_rate: f64,
    /// Episodes in the block over every seed.
    #[serde(default)]
    pub episodes: u32,
    /// Wilson 95 % interval of the success rate on the pooled episodes.
    #[serde(default = "no_interval")]
    pub success_interval: Interval,
    /// Wilson 95 % interval of the intervention rate on the pooled episodes.
    #[serde(default = "no_interval")]
    pub intervention_interval: Interval,
}

/// What a field without an interval reads as: the whole `[0, 1]`.
fn no_interval() -> Interval {
    Interval { lo: 0.0, hi: 1.0 }
}

/// One (task, condition).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionSummary {
    /// Task.
    pub task: String,
    /// Condition.
    pub condition: String,
    /// Seeds of the runs.
    pub seeds: Vec<u64>,
    /// Per checkpoint, in episode order.
    pub checkpoints: Vec<CheckpointSummary>,
    /// Training curve per block of 10 episodes.
    pub training: Vec<TrainingSummary>,
    /// Per seed, in seed order: the training episodes the operator intervened in, and
    /// the training episodes run. The operator's data volume, which a comparison of
    /// conditions has to state beside their success.
    #[serde(default)]
    pub interventions: Vec<(u32, u32)>,
    /// What the critic knew at the last checkpoint, over the seeds whose reports hold
    /// its diagnostics there.
    #[serde(default)]
    pub critic: Option<CriticSummary>,
}

/// The critic diagnostics of one (task, condition) at its last checkpoint, each the mean
/// over the seeds that measured it (`smoothrl/README.md`, "What the critic knows").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CriticSummary {
    /// Cumulative episodes of the checkpoint.
    pub episodes: u32,
    /// Seeds whose reports hold the diagnostics there.
    pub seeds: usize,
    /// Mean `Q` minus the Monte-Carlo return on held-out decisions.
    pub bias: f64,
    /// At the base policy's action on intervened chunks: the cosine of `∇ₐQ` with the
    /// operator's correction, and the fraction of chunks where it is positive (seeds with
    /// intervened chunks only).
    pub cos_at_base: Option<(f64, f64)>,
    /// `Q(operator) − Q(base)` on the intervened chunks of episodes that succeeded.
    pub q_gap_at_base_success: Option<f64>,
    /// `Q(operator) − Q(actor)` on the intervened chunks of episodes that succeeded.
    pub q_gap_at_actor_success: Option<f64>,
    /// The actor loss's value-term gradient over its smoothness-term gradient (RMS), over
    /// the runs with a smoothness term (`None` without one: `no-smooth`).
    pub value_over_smooth: Option<f64>,
}

impl CriticSummary {
    /// From the last trained checkpoint of each run in `group` that has diagnostics.
    fn of(group: &[&StudyRun]) -> Option<Self> {
        let last: Vec<&crate::report::CheckpointDiagnostics> = group
            .iter()
            .filter_map(|r| r.report.critic.last())
            .collect();
        let episodes = last.iter().map(|d| d.episodes).max()?;
        let at: Vec<_> = last
            .iter()
            .filter(|d| d.episodes == episodes)
            .map(|d| &d.critic)
            .collect();
        let some_mean = |xs: Vec<f64>| (!xs.is_empty()).then(|| mean(&xs));
        let alignments: Vec<_> = at.iter().filter_map(|c| c.alignment.as_ref()).collect();
        Some(Self {
            episodes,
            seeds: at.len(),
            bias: mean(&at.iter().map(|c| c.calibration.bias).collect::<Vec<_>>()),
            cos_at_base: some_mean(alignments.iter().map(|a| a.at_base.cos_mean).collect()).zip(
                some_mean(alignments.iter().map(|a| a.at_base.cos_positive).collect()),
            ),
            q_gap_at_base_success: some_mean(
                alignments
                    .iter()
                    .filter_map(|a| a.at_base.q_gap_success)
                    .collect(),
            ),
            q_gap_at_actor_success: some_mean(
                alignments
                    .iter()
                    .filter_map(|a| a.at_actor.q_gap_success)
                    .collect(),
            ),
            value_over_smooth: some_mean(
                at.iter()
                    .filter(|c| c.actor_terms.smooth > 0.0)
                    .map(|c| c.actor_terms.value / c.actor_terms.smooth)
                    .collect(),
            ),
        })
    }
}

/// The default method against another condition at the last common checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gap {
    /// Task.
    pub task: String,
    /// The condition compared with `default`.
    pub condition: String,
    /// Checkpoint (cumulative episodes).
    pub episodes: u32,
    /// `mean(default) − mean(condition)` on the nominal set.
    pub gap: f64,
    /// Its bootstrap interval.
    pub interval: Interval,
}

/// One condition against the base policy on the same seeds, at its last checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gain {
    /// Task.
    pub task: String,
    /// Condition.
    pub condition: String,
    /// Checkpoint (cumulative episodes).
    pub episodes: u32,
    /// The mean over seeds of each seed's success there minus its base policy's, on the
    /// nominal set.
    pub gain: f64,
    /// Bootstrap interval of that mean across seeds (the differences paired by seed).
    pub interval: Interval,
}

/// `study.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudySummary {
    /// Per (task, condition).
    pub conditions: Vec<ConditionSummary>,
    /// The default method against each other condition.
    pub gaps: Vec<Gap>,
    /// Each condition against the base policy.
    #[serde(default)]
    pub gains: Vec<Gain>,
}

/// The condition every gap is measured from.
pub const DEFAULT_CONDITION: &str = "default";

/// Pools `runs` per task and condition.
pub fn summarise(runs: &[StudyRun]) -> StudySummary {
    let mut groups: BTreeMap<(String, String), Vec<&StudyRun>> = BTreeMap::new();
    for run in runs {
        groups
            .entry((run.task.clone(), run.condition.clone()))
            .or_default()
            .push(run);
    }
    let mut conditions = Vec::new();
    for ((task, condition), mut group) in groups {
        group.sort_by_key(|r| r.seed);
        let mut at: BTreeMap<u32, Vec<&CheckpointResult>> = BTreeMap::new();
        for run in &group {
            for c in &run.report.checkpoints {
                at.entry(c.episodes).or_default().push(c);
            }
        }
        let checkpoints = at
            .into_iter()
            .filter_map(|(episodes, points)| {
                let chunks_unmeasured: Vec<u64> = group
                    .iter()
                    .filter(|run| {
                        run.report
                            .checkpoints
                            .iter()
                            .any(|c| c.episodes == episodes && !c.chunks.measured())
                    })
                    .map(|run| run.seed)
                    .collect();
                let nominal: Vec<(u32, u32)> =
                    points.iter().map(|c| (c.successes, c.trials)).collect();
                let held: Vec<(u32, u32)> = points
                    .iter()
                    .filter(|c| c.held_out_trials > 0)
                    .map(|c| (c.held_out_successes, c.held_out_trials))
                    .collect();
                let mean_of = |f: fn(&CheckpointResult) -> f64| {
                    mean(&points.iter().map(|c| f(c)).collect::<Vec<_>>())
                };
                // Over the reports that measured them (older ones hold 0).
                let measured: Vec<&ChunkSmoothness> = points
                    .iter()
                    .map(|c| &c.chunks)
                    .filter(|c| c.measured())
                    .collect();
                let mean_measured = |f: fn(&ChunkSmoothness) -> f64| {
                    mean(&measured.iter().map(|c| f(c)).collect::<Vec<_>>())
                };
                let interval_measured = |f: fn(&ChunkSmoothness) -> f64| {
                    bootstrap_mean(&measured.iter().map(|c| f(c)).collect::<Vec<_>>())
                };
                let chunk_intervals = CHUNK_MEASURES
                    .map(|m| interval_measured(m.1))
                    .into_iter()
                    .collect::<Option<Vec<Interval>>>()
                    .and_then(|v| <[Interval; 3]>::try_from(v).ok());
                Some(CheckpointSummary {
                    episodes,
                    seeds: points.len(),
                    nominal: Pooled::of(&nominal)?,
                    held_out: Pooled::of(&held),
                    rms_acc: mean_of(|c| c.rms_acc),
                    rms_jerk: mean_of(|c| c.rms_jerk),
                    chunks: ChunkSmoothness {
                        right_chunk_acc: mean_measured(|c| c.right_chunk_acc),
                        right_chunk_jerk: mean_measured(|c| c.right_chunk_jerk),
                        right_boundary_jerk: mean_measured(|c| c.right_boundary_jerk),
                    },
                    chunk_intervals,
                    chunks_unmeasured,
                })
            })
            .collect();
        let mut blocks: BTreeMap<(u32, u32), Vec<&TrainingBlock>> = BTreeMap::new();
        for run in &group {
            for b in &run.report.training {
                blocks.entry((b.first, b.last)).or_default().push(b);
            }
        }
        let training = blocks
            .into_iter()
            .map(|((first, last), v)| {
                let rate_of = |count: u32, n: u32| f64::from(count) / f64::from(n.max(1));
                let episodes: u32 = v.iter().map(|b| b.episodes()).sum();
                let successes: u32 = v.iter().map(|b| b.successes).sum();
                let intervened: u32 = v.iter().map(|b| b.intervened).sum();
                TrainingSummary {
                    first,
                    last,
                    success_rate: mean(
                        &v.iter()
                            .map(|b| rate_of(b.successes, b.episodes()))
                            .collect::<Vec<_>>(),
                    ),
                    intervention_rate: mean(
                        &v.iter()
                            .map(|b| rate_of(b.intervened, b.episodes()))
                            .collect::<Vec<_>>(),
                    ),
                    episodes,
                    success_interval: wilson(successes, episodes),
                    intervention_interval: wilson(intervened, episodes),
                }
            })
            .collect();
        let interventions = group
            .iter()
            .map(|run| {
                let blocks = &run.report.training;
                (
                    blocks.iter().map(|b| b.intervened).sum(),
                    blocks.iter().map(TrainingBlock::episodes).sum(),
                )
            })
            .collect();
        let critic = CriticSummary::of(&group);
        conditions.push(ConditionSummary {
            critic,
            seeds: group.iter().map(|r| r.seed).collect(),
            task,
            condition,
            checkpoints,
            training,
            interventions,
        });
    }
    let gaps = gaps_of(&conditions);
    let gains = conditions.iter().filter_map(gain_of).collect();
    StudySummary {
        conditions,
        gaps,
        gains,
    }
}

/// `c`'s last checkpoint against its base policy, seed by seed; `None` without both or
/// where they were reached by different seeds.
fn gain_of(c: &ConditionSummary) -> Option<Gain> {
    let base = c.checkpoints.iter().find(|p| p.episodes == 0)?;
    let last = c.checkpoints.last().filter(|p| p.episodes > 0)?;
    let (before, after) = (&base.nominal.per_seed, &last.nominal.per_seed);
    if before.len() != after.len() || base.seeds != last.seeds {
        return None;
    }
    let differences: Vec<f64> = after.iter().zip(before).map(|(a, b)| a - b).collect();
    Some(Gain {
        task: c.task.clone(),
        condition: c.condition.clone(),
        episodes: last.episodes,
        gain: mean(&differences),
        interval: bootstrap_mean(&differences)?,
    })
}

fn gaps_of(conditions: &[ConditionSummary]) -> Vec<Gap> {
    let mut gaps = Vec::new();
    for default in conditions
        .iter()
        .filter(|c| c.condition == DEFAULT_CONDITION)
    {
        for other in conditions
            .iter()
            .filter(|c| c.task == default.task && c.condition != DEFAULT_CONDITION)
        {
            // The last checkpoint both reached.
            let common = default.checkpoints.iter().rev().find_map(|d| {
                let o = other
                    .checkpoints
                    .iter()
                    .find(|o| o.episodes == d.episodes)?;
                Some((d, o))
            });
            let Some((d, o)) = common else { continue };
            let Some(interval) = bootstrap_gap(&d.nominal.per_seed, &o.nominal.per_seed) else {
                continue;
            };
            gaps.push(Gap {
                task: default.task.clone(),
                condition: other.condition.clone(),
                episodes: d.episodes,
                gap: d.nominal.mean - o.nominal.mean,
                interval,
            });
        }
    }
    gaps
}

/// The right end effector's smoothness measures: label, accessor, decimals in the table.
pub(crate) type ChunkMeasure = (&'static str, fn(&ChunkSmoothness) -> f64, usize);
pub(crate) const CHUNK_MEASURES: [ChunkMeasure; 3] = [
    ("per-chunk RMS acceleration, m/s²", |c| c.right_chunk_acc, 3),
    ("per-chunk RMS jerk, m/s³", |c| c.right_chunk_jerk, 2),
    (
        "RMS jerk across handovers, m/s³",
        |c| c.right_boundary_jerk,
        2,
    ),
];

/// `b` against `a` in per cent, signed.
fn change(a: f64, b: f64) -> String {
    if a > 0.0 {
        format!("{:+.0} %", 100.0 * (b - a) / a)
    } else {
        "—".into()
    }
}

/// A condition's base-policy checkpoint and its last one, when it has both.
pub(crate) fn base_and_tuned(
    c: &ConditionSummary,
) -> Option<(&CheckpointSummary, &CheckpointSummary)> {
    let (base, last) = (c.checkpoints.first()?, c.checkpoints.last()?);
    (base.episodes == 0 && last.episodes > 0).then_some((base, last))
}

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn pooled_cell(p: &Pooled) -> String {
    format!(
        "{} [{}, {}] / [{}, {}]",
        pct(p.mean),
        pct(p.bootstrap.lo),
        pct(p.bootstrap.hi),
        pct(p.wilson.lo),
        pct(p.wilson.hi)
    )
}

impl StudySummary {
    /// `table.md`: per task and condition, the mean success per checkpoint with both
    /// intervals, then the gaps and the smoothness of base and tuned policies.
    pub fn table(&self) -> String {
        let mut t = String::new();
        let _ = writeln!(
            t,
            "Success rate, % (mean over seeds [bootstrap 95 % across seeds] / [Wilson 95 % \
             on pooled trials]).\n"
        );
        let _ = writeln!(
            t,
            "| task | condition | seeds | episodes | nominal | held-out (varied resets) |"
        );
        let _ = writeln!(t, "|---|---|---|---|---|---|");
        for c in &self.conditions {
            for p in &c.checkpoints {
                let label = if p.episodes == 0 {
                    "base".to_owned()
                } else {
                    p.episodes.to_string()
                };
                let held = p.held_out.as_ref().map_or("—".to_owned(), pooled_cell);
                let _ = writeln!(
                    t,
                    "| {} | {} | {} | {label} | {} | {held} |",
                    c.task,
                    c.condition,
                    p.seeds,
                    pooled_cell(&p.nominal)
                );
            }
        }
        if !self.gaps.is_empty() {
            let _ = writeln!(
                t,
                "\nDefault method minus each condition, nominal set, points of success rate \
                 [bootstrap 95 %].\n"
            );
            let _ = writeln!(t, "| task | condition | episodes | gap |");
            let _ = writeln!(t, "|---|---|---|---|");
            for g in &self.gaps {
                let _ = writeln!(
                    t,
                    "| {} | {} | {} | {} [{}, {}] |",
                    g.task,
                    g.condition,
                    g.episodes,
                    pct(g.gap),
                    pct(g.interval.lo),
                    pct(g.interval.hi)
                );
            }
        }
        if !self.gains.is_empty() {
            let _ = writeln!(
                t,
                "\nEach condition minus the base policy on the same seeds (paired), nominal \
                 set, points of success rate [bootstrap 95 %].\n"
            );
            let _ = writeln!(t, "| task | condition | episodes | gain |");
            let _ = writeln!(t, "|---|---|---|---|");
            for g in &self.gains {
                let _ = writeln!(
                    t,
                    "| {} | {} | {} | {} [{}, {}] |",
                    g.task,
                    g.condition,
                    g.episodes,
                    pct(g.gain),
                    pct(g.interval.lo),
                    pct(g.interval.hi)
                );
            }
        }
        if self.conditions.iter().any(|c| c.critic.is_some()) {
            let _ = writeln!(
                t,
                "\nWhat the critic knew at the last checkpoint (mean over seeds): the bias of `Q` \
                 against the Monte-Carlo return; on intervened chunks, at the base policy's \
                 action, the cosine of ∇ₐQ with the operator's correction and the share of \
                 chunks where it is positive, and Q(operator) − Q(base) on successes; \
                 Q(operator) − Q(actor) on successes; the value term's gradient over the \
                 smoothness term's.\n"
            );
            let _ = writeln!(
                t,
                "| task | condition | episodes | seeds | bias | cos at the base | positive | \
                 Q(op) − Q(base) | Q(op) − Q(actor) | value / smoothness |"
            );
            let _ = writeln!(t, "|---|---|---|---|---|---|---|---|---|---|");
            let signed = |x: Option<f64>| x.map_or("—".to_owned(), |x| format!("{x:+.3}"));
            for c in &self.conditions {
                let Some(k) = &c.critic else { continue };
                let (cos, positive) = k
                    .cos_at_base
                    .map_or(("—".to_owned(), "—".to_owned()), |(c, p)| {
                        (format!("{c:+.2}"), format!("{} %", pct(p)))
                    });
                let _ = writeln!(
                    t,
                    "| {} | {} | {} | {} | {:+.2} | {cos} | {positive} | {} | {} | {} |",
                    c.task,
                    c.condition,
                    k.episodes,
                    k.seeds,
                    k.bias,
                    signed(k.q_gap_at_base_success),
                    signed(k.q_gap_at_actor_success),
                    k.value_over_smooth
                        .map_or_else(|| "—".to_owned(), |r| format!("{r:.2}"))
                );
            }
        }
        let _ = writeln!(
            t,
            "\nOperator interventions during training: the episodes the operator stepped \
             into, per run (mean over seeds, each seed's in parentheses), and per 100 training \
             episodes.\n"
        );
        let _ = writeln!(t, "| task | condition | episodes intervened | per 100 |");
        let _ = writeln!(t, "|---|---|---|---|");
        for c in &self.conditions {
            let counts: Vec<f64> = c.interventions.iter().map(|&(n, _)| f64::from(n)).collect();
            let intervened: u32 = c.interventions.iter().map(|r| r.0).sum();
            let episodes: u32 = c.interventions.iter().map(|r| r.1).sum();
            let each: Vec<String> = c.interventions.iter().map(|r| r.0.to_string()).collect();
            let _ = writeln!(
                t,
                "| {} | {} | {:.1} ({}) | {:.1} |",
                c.task,
                c.condition,
                mean(&counts),
                each.join(", "),
                100.0 * f64::from(intervened) / f64::from(episodes.max(1))
            );
        }
        let _ = writeln!(
            t,
            "\nSmoothness on the nominal set, right and left end effectors (RMS, mean over \
             seeds): base policy against the last checkpoint.\n"
        );
        let _ = writeln!(
            t,
            "| task | condition | acc base | acc tuned | change | jerk base | jerk tuned | change |"
        );
        let _ = writeln!(t, "|---|---|---|---|---|---|---|---|");
        for c in &self.conditions {
            let Some((base, last)) = base_and_tuned(c) else {
                continue;
            };
            let _ = writeln!(
                t,
                "| {} | {} | {:.3} | {:.3} | {} | {:.2} | {:.2} | {} |",
                c.task,
                c.condition,
                base.rms_acc,
                last.rms_acc,
                change(base.rms_acc, last.rms_acc),
                base.rms_jerk,
                last.rms_jerk,
                change(base.rms_jerk, last.rms_jerk)
            );
        }
        let measured: Vec<(&ConditionSummary, &CheckpointSummary, &CheckpointSummary)> = self
            .conditions
            .iter()
            .filter_map(|c| Some((c, base_and_tuned(c)?)))
            .filter(|(_, (base, _))| base.chunks.measured())
            .map(|(c, (base, last))| (c, base, last))
            .collect();
        if !measured.is_empty() {
            let _ = writeln!(
                t,
                "\nRight end effector on the nominal set (RMS, mean over seeds): per chunk \
                 window, and the jerk across chunk handovers (the chunk-boundary \
                 discontinuity); base policy against the last checkpoint.\n"
            );
            let _ = writeln!(
                t,
                "| task | condition | chunk acc base | tuned | change | chunk jerk base | tuned | \
                 change | handover jerk base | tuned | change |"
            );
            let _ = writeln!(t, "|---|---|---|---|---|---|---|---|---|---|---|");
            for (c, base, last) in measured {
                let mut row = format!("| {} | {} |", c.task, c.condition);
                for (measure, precision) in CHUNK_MEASURES.iter().map(|m| (m.1, m.2)) {
                    let (b, l) = (measure(&base.chunks), measure(&last.chunks));
                    let _ = write!(
                        row,
                        " {b:.precision$} | {l:.precision$} | {} |",
                        change(b, l)
                    );
                }
                let _ = writeln!(t, "{row}");
            }
        }
        t
    }

    /// Writes `study.json`, `table.md`, and per task `curves-<task>.png`,
    /// `training-<task>.png` and `smoothness-<task>.png` into `dir`; returns the paths
    /// written. A plot with no data to draw is not written: after writing everything
    /// else, that is an error naming the runs that lack it.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut written = Vec::new();
        let json = dir.join("study.json");
        crate::report::write_atomically(&json, serde_json::to_string_pretty(self)?.as_bytes())?;
        written.push(json);
        let table = dir.join("table.md");
        crate::report::write_atomically(&table, self.table().as_bytes())?;
        written.push(table);
        let mut tasks: Vec<&str> = self.conditions.iter().map(|c| c.task.as_str()).collect();
        tasks.dedup();
        let mut refused = Vec::new();
        for task in tasks {
            let plots: [(&str, plots::Plot); 3] = [
                ("curves", plots::curves),
                ("training", plots::training),
                ("smoothness", plots::smoothness),
            ];
            for (name, plot) in plots {
                let path = dir.join(format!("{name}-{task}.png"));
                match plot(self, task, &path)? {
                    plots::Drawn::Yes => written.push(path),
                    plots::Drawn::NoData(why) => {
                        // A stale picture from an earlier study would pass for this one.
                        let _ = std::fs::remove_file(&path);
                        refused.push(format!("{}: {why}", path.display()));
                    }
                }
            }
        }
        if !refused.is_empty() {
            anyhow::bail!(
                "wrote {} files, but these plots have no data and were not written:\n  {}",
                written.len(),
                refused.join("\n  ")
            );
        }
        Ok(written)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::Smoothness;

    #[test]
    fn wilson_matches_the_textbook_values() {
        // 7 of 18: Wilson 95 % is about [0.203, 0.614].
        let i = wilson(7, 18);
        assert!(
            (i.lo - 0.2029).abs() < 1e-3 && (i.hi - 0.6139).abs() < 1e-3,
            "{i:?}"
        );
        // All successes: the upper bound is 1, the lower bound below it.
        let all = wilson(18, 18);
        assert_eq!(all.hi, 1.0);
        assert!((all.lo - 0.8241).abs() < 1e-3, "{all:?}");
        assert_eq!(wilson(0, 0), Interval { lo: 0.0, hi: 1.0 });
    }

    #[test]
    fn bootstrap_intervals_contain_the_mean_and_shrink_to_a_point_without_spread() {
        let xs = [0.8, 0.9, 1.0, 0.85, 0.95];
        let i = bootstrap_mean(&xs).expect("values");
        assert!(
            i.lo < 0.9 && 0.9 < i.hi && i.lo >= 0.8 && i.hi <= 1.0,
            "{i:?}"
        );
        assert_eq!(
            bootstrap_mean(&[0.5; 4]),
            Some(Interval { lo: 0.5, hi: 0.5 })
        );
        assert_eq!(bootstrap_mean(&[]), None);
        let g = bootstrap_gap(&[0.9, 0.95, 1.0], &[0.5, 0.55, 0.6]).expect("gap");
        assert!(g.lo > 0.3 && g.hi < 0.5, "{g:?}");
    }

    fn run(task: &str, condition: &str, seed: u64, rates: &[(u32, u32)]) -> StudyRun {
        let checkpoints = rates
            .iter()
            .zip([0u32, 150, 250])
            .map(|(&(s, t), e)| CheckpointResult {
                held_out_successes: s.saturating_sub(1),
                held_out_trials: t,
                rms_acc: if e == 0 { 2.0 } else { 1.0 },
                rms_jerk: if e == 0 { 40.0 } else { 20.0 },
                chunks: ChunkSmoothness {
                    right_chunk_acc: if e == 0 { 3.0 } else { 1.5 },
                    right_chunk_jerk: if e == 0 { 60.0 } else { 45.0 },
                    right_boundary_jerk: if e == 0 { 80.0 } else { 20.0 },
                },
                ..CheckpointResult::new(e, s, t)
            })
            .collect();
        StudyRun {
            task: task.into(),
            condition: condition.into(),
            seed,
            report: Report {
                task: task.into(),
                seed,
                checkpoints,
                smoothness: Smoothness::default(),
                training: TrainingBlock::blocks(&[(true, true), (false, true), (true, false)], 10),
                critic: Vec::new(),
            },
        }
    }

    /// A run's report with the critic's diagnostics at 250 episodes.
    fn with_critic(mut run: StudyRun, bias: f64, cos: Option<f64>) -> StudyRun {
        use host_learner::learner::diagnostics::{
            Alignment, Calibration, CriticDiagnostics, Ranking, TermGradients,
        };
        let critic = CriticDiagnostics {
            calibration: Calibration {
                bias,
                ..Calibration::default()
            },
            alignment: cos.map(|cos| Alignment {
                chunks: 10,
                at_base: Ranking {
                    cos_mean: cos,
                    cos_positive: 0.5 + cos,
                    q_gap_success: Some(0.01),
                    ..Ranking::default()
                },
                at_actor: Ranking::default(),
            }),
            actor_terms: TermGradients {
                value: 1.0,
                bc: 1.0,
                smooth: 4.0,
            },
            ..CriticDiagnostics::default()
        };
        run.report.critic = vec![crate::report::CheckpointDiagnostics {
            episodes: 250,
            critic,
        }];
        run
    }

    #[test]
    fn the_critics_diagnostics_are_averaged_over_the_seeds_that_measured_them() {
        let rates = [(7, 18), (12, 18), (12, 18)];
        let runs = vec![
            with_critic(run("toss", "default", 0, &rates), -0.2, Some(0.3)),
            with_critic(run("toss", "default", 1, &rates), -0.4, Some(0.1)),
            // No intervened chunk in this one: no alignment.
            with_critic(run("toss", "default", 2, &rates), 0.0, None),
            run("toss", "bc-only", 0, &rates),
        ];
        let study = summarise(&runs);
        let critic = study.conditions[1]
            .critic
            .as_ref()
            .expect("default's critic");
        assert_eq!((critic.episodes, critic.seeds), (250, 3));
        assert!((critic.bias + 0.2).abs() < 1e-12);
        let (cos, positive) = critic.cos_at_base.expect("two seeds measured it");
        assert!((cos - 0.2).abs() < 1e-12 && (positive - 0.7).abs() < 1e-12);
        let ratio = critic.value_over_smooth.expect("a smoothness term");
        assert!((ratio - 0.25).abs() < 1e-12);
        // Without a smoothness term (`no-smooth`) there is no ratio, not a huge one.
        let mut smooth_off = with_critic(run("toss", "no-smooth", 0, &rates), -0.2, Some(0.3));
        for p in &mut smooth_off.report.critic {
            p.critic.actor_terms.smooth = 0.0;
        }
        let without = summarise(&[smooth_off]);
        let no_smooth = without.conditions[0].critic.as_ref().expect("its critic");
        assert_eq!(no_smooth.value_over_smooth, None);
        assert!(
            study.conditions[0].critic.is_none(),
            "bc-only's reports hold none"
        );
        let table = study.table();
        assert!(
            table.contains(
                "| toss | default | 250 | 3 | -0.20 | +0.20 | 70.0 % | +0.010 | — | 0.25 |"
            ),
            "{table}"
        );
    }

    #[test]
    fn per_chunk_smoothness_is_pooled_over_the_reports_that_measured_it() {
        let mut older = run("toss", "default", 1, &[(8, 18), (16, 18), (17, 18)]);
        for c in &mut older.report.checkpoints {
            c.chunks = ChunkSmoothness::default();
        }
        let runs = vec![
            run("toss", "default", 0, &[(7, 18), (17, 18), (18, 18)]),
            older,
        ];
        let study = summarise(&runs);
        let base = &study.conditions[0].checkpoints[0];
        assert_eq!(base.seeds, 2);
        assert_eq!(
            (
                base.chunks.right_chunk_acc,
                base.chunks.right_chunk_jerk,
                base.chunks.right_boundary_jerk
            ),
            (3.0, 60.0, 80.0)
        );
        assert_eq!(base.rms_acc, 2.0);
    }

    #[test]
    fn a_study_pools_per_condition_and_states_the_gap_with_its_interval() {
        let runs = vec![
            run("toss", "default", 0, &[(7, 18), (17, 18), (18, 18)]),
            run("toss", "default", 1, &[(8, 18), (16, 18), (17, 18)]),
            run("toss", "bc-only", 0, &[(7, 18), (12, 18), (12, 18)]),
            run("toss", "bc-only", 1, &[(8, 18), (10, 18), (11, 18)]),
        ];
        let study = summarise(&runs);
        assert_eq!(study.conditions.len(), 2);
        let default = study
            .conditions
            .iter()
            .find(|c| c.condition == "default")
            .expect("default");
        let last = default.checkpoints.last().expect("checkpoint");
        assert_eq!((last.episodes, last.seeds), (250, 2));
        assert_eq!((last.nominal.successes, last.nominal.trials), (35, 36));
        assert!((last.nominal.mean - 35.0 / 36.0).abs() < 1e-12);
        assert_eq!(last.held_out.as_ref().map(|h| h.successes), Some(33));
        assert_eq!(default.training[0].first, 1);
        assert!((default.training[0].intervention_rate - 2.0 / 3.0).abs() < 1e-12);
        let gap = &study.gaps[0];
        assert_eq!((gap.condition.as_str(), gap.episodes), ("bc-only", 250));
        assert!((gap.gap - (35.0 / 36.0 - 23.0 / 36.0)).abs() < 1e-12);
        assert!(gap.interval.lo > 0.0 && gap.interval.lo <= gap.gap && gap.gap <= gap.interval.hi);
        let table = study.table();
        assert!(
            table.contains("| toss | default | 2 | 250 | 97.2"),
            "{table}"
        );
        assert!(table.contains("| toss | bc-only | 250 |"), "{table}");
        assert!(table.contains("-50 %"), "smoothness change: {table}");
        // Seed 0 went from 7 to 18 of 18, seed 1 from 8 to 17: 11 and 9 more, 10 in the mean.
        let gain = &study.gains[0];
        assert_eq!((gain.condition.as_str(), gain.episodes), ("bc-only", 250));
        assert!(
            (study.gains[1].gain - 10.0 / 18.0).abs() < 1e-12,
            "{:?}",
            study.gains
        );
        assert!(
            table.contains("| toss | default | 250 | 55.6 [50.0, 61.1] |"),
            "{table}"
        );
        // Each seed's operator stepped into 2 of its 3 training episodes.
        assert_eq!(default.interventions, [(2, 3), (2, 3)]);
        assert!(
            table.contains("| toss | default | 2.0 (2, 2) | 66.7 |"),
            "{table}"
        );
        // The right end effector per chunk and across handovers: -50 %, -25 %, -75 %.
        assert!(
            table.contains(
                "| toss | default | 3.000 | 1.500 | -50 % | 60.00 | 45.00 | -25 % | 80.00 | 20.00 \
                 | -75 % |"
            ),
            "{table}"
        );
        let dir = tempfile::tempdir().expect("temp dir");
        let files = study.write(dir.path()).expect("write");
        assert_eq!(files.len(), 5);
        assert!(files[4].ends_with("smoothness-toss.png"));
        let back: StudySummary =
            serde_json::from_str(&std::fs::read_to_string(&files[0]).expect("json"))
                .expect("parse");
        assert_eq!(back, study);
    }

    /// The pixels of a PNG the study wrote, and a count of those near a colour.
    struct Picture {
        width: usize,
        pixels: Vec<u8>,
    }

    impl Picture {
        fn read(path: &Path) -> Self {
            let decoder = png::Decoder::new(std::io::BufReader::new(
                std::fs::File::open(path).expect("png"),
            ));
            let mut reader = decoder.read_info().expect("png header");
            let mut pixels = vec![0; reader.output_buffer_size()];
            let frame = reader.next_frame(&mut pixels).expect("png frame");
            assert_eq!(frame.color_type, png::ColorType::Rgb);
            Self {
                width: frame.width as usize,
                pixels,
            }
        }

        /// Pixels within a few levels of `colour` in rows `rows`.
        fn count(&self, (r, g, b): (u8, u8, u8), rows: std::ops::Range<usize>) -> usize {
            self.pixels
                .chunks_exact(3)
                .enumerate()
                .filter(|(i, _)| rows.contains(&(i / self.width)))
                .filter(|(_, p)| {
                    p[0].abs_diff(r) <= 6 && p[1].abs_diff(g) <= 6 && p[2].abs_diff(b) <= 6
                })
                .count()
        }
    }

    /// `colour` at `alpha` over white, as plotters blends it.
    fn over_white((r, g, b): (u8, u8, u8), alpha: f64) -> (u8, u8, u8) {
        let mix = |c: u8| (f64::from(c) * alpha + 255.0 * (1.0 - alpha)).round() as u8;
        (mix(r), mix(g), mix(b))
    }

    /// Two conditions on toss, each run with 200 training episodes in blocks of 10.
    fn fixture() -> Vec<StudyRun> {
        let mut runs = vec![
            run("toss", "default", 0, &[(7, 18), (14, 18), (16, 18)]),
            run("toss", "default", 1, &[(8, 18), (12, 18), (17, 18)]),
            run("toss", "default", 2, &[(6, 18), (13, 18), (15, 18)]),
            run("toss", "bc-only", 0, &[(7, 18), (10, 18), (9, 18)]),
            run("toss", "bc-only", 1, &[(8, 18), (11, 18), (12, 18)]),
        ];
        for (k, run) in runs.iter_mut().enumerate() {
            let episodes: Vec<(bool, bool)> = (0..200usize)
                // bc-only (runs 3 and 4) succeeds less and is helped more.
                .map(|e| {
                    let (success, help) = if k < 3 { (3, 3) } else { (1, 7) };
                    ((e * 7 + k) % 10 < success + e / 40, (e * 3 + k) % 10 < help)
                })
                .collect();
            run.report.training = TrainingBlock::blocks(&episodes, 10);
        }
        runs
    }

    const DEFAULT: (u8, u8, u8) = (20, 80, 200);
    const FIRST_OTHER: (u8, u8, u8) = (230, 120, 20);

    #[test]
    fn the_curves_draw_the_default_with_its_band_the_others_the_base_and_the_paper() {
        let dir = tempfile::tempdir().expect("temp dir");
        summarise(&fixture()).write(dir.path()).expect("write");
        let picture = Picture::read(&dir.path().join("curves-toss.png"));
        let all = 0..600;
        // The default's 4-pixel line across most of the chart, and its band.
        assert!(picture.count(DEFAULT, all.clone()) > 1500, "default line");
        assert!(
            picture.count(over_white(DEFAULT, 0.2), all.clone()) > 3000,
            "default band"
        );
        assert!(
            picture.count(FIRST_OTHER, all.clone()) > 600,
            "bc-only line"
        );
        // The paper's four triangles and its dotted line; the base policy's dashed line.
        assert!(
            picture.count((200, 30, 30), all.clone()) > 150,
            "paper points"
        );
        assert!(picture.count((110, 110, 110), all) > 500, "base line");
    }

    #[test]
    fn the_training_plot_draws_success_and_interventions_in_two_panels() {
        let dir = tempfile::tempdir().expect("temp dir");
        summarise(&fixture()).write(dir.path()).expect("write");
        let picture = Picture::read(&dir.path().join("training-toss.png"));
        // Title, then two panels of about 360 rows each: the default's line in both,
        // its Wilson band in both.
        for rows in [40..400, 400..760] {
            assert!(picture.count(DEFAULT, rows.clone()) > 200, "{rows:?}: line");
            assert!(
                picture.count(over_white(DEFAULT, 0.2), rows.clone()) > 2000,
                "{rows:?}: band"
            );
            assert!(
                picture.count(FIRST_OTHER, rows.clone()) > 100,
                "{rows:?}: bc-only"
            );
        }
    }

    #[test]
    fn the_smoothness_plot_draws_base_and_tuned_bars_per_condition() {
        let dir = tempfile::tempdir().expect("temp dir");
        summarise(&fixture()).write(dir.path()).expect("write");
        let picture = Picture::read(&dir.path().join("smoothness-toss.png"));
        for (colour, name) in [(DEFAULT, "default"), (FIRST_OTHER, "bc-only")] {
            // Three panels of filled bars, light (base) and dark (tuned).
            assert!(picture.count(colour, 0..900) > 5000, "{name}: tuned bars");
            assert!(
                picture.count(over_white(colour, 0.35), 0..900) > 5000,
                "{name}: base bars"
            );
        }
    }

    #[test]
    fn a_plot_without_data_is_an_error_that_names_the_runs_not_an_empty_picture() {
        let mut runs = fixture();
        for run in &mut runs {
            for c in &mut run.report.checkpoints {
                c.chunks = ChunkSmoothness::default();
            }
        }
        let dir = tempfile::tempdir().expect("temp dir");
        // A stale picture of an earlier study is not left to pass for this one.
        std::fs::write(dir.path().join("smoothness-toss.png"), b"stale").expect("stale");
        let error = summarise(&runs)
            .write(dir.path())
            .expect_err("no per-chunk smoothness");
        let message = format!("{error:#}");
        assert!(message.contains("smoothness-toss.png"), "{message}");
        assert!(
            message.contains("default seeds 0, 1, 2") && message.contains("bc-only seeds 0, 1"),
            "{message}"
        );
        assert!(!dir.path().join("smoothness-toss.png").exists());
        // The rest is written.
        assert!(dir.path().join("curves-toss.png").exists());
        assert!(dir.path().join("table.md").exists());
    }
}
