//! What the critic knows: measurements of the learner against data it did not train on
//! and against the operator's corrections, cheap enough to take at every checkpoint.
//!
//! * **Calibration** on held-out episodes (evaluation episodes of the current actor, never
//!   in the replay): the ensemble-mean `Q` of each recorded decision against its
//!   Monte-Carlo discounted return (bias, correlation), and how well `Q` separates the
//!   episodes that succeeded from those that failed, by phase of the episode (AUC).
//! * **Ensemble spread**: the standard deviation of `Q` across the members.
//! * **Action ranking** on intervened chunks of the replay: the cosine between the value
//!   gradient `∇_a Q` at the current actor's execution region and the operator's correction
//!   (issued minus actor), and `Q(issued) − Q(actor)`, split by the episode's outcome.
//! * **The actor loss's terms**: the RMS of each term's gradient with respect to the
//!   actor's chunk, so one can see which term leads.
//! * **Residual use**: how much of the correction bound the actor uses.
//! * **Action spread of the replay**: the executed execution region against the base
//!   policy's reference, so one can see whether the data holds any action contrast.

use super::batch::Batch;
use super::rule::{self, ActorWeights};
use super::transition::Transition;
use super::update::Learner;
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// Phases of an episode the AUC is taken over (equal frame ranges).
pub const PHASES: usize = 4;

/// A decision of a held-out episode, with what the episode became.
#[derive(Debug, Clone)]
pub struct HeldOutDecision {
    /// The transition as the replay would have stored it.
    pub transition: Transition,
    /// Its Monte-Carlo discounted return over the rest of the episode.
    pub mc_return: f64,
    /// Whether the episode succeeded.
    pub success: bool,
    /// The episode's length in frames (for the phase).
    pub episode_frames: u32,
}

/// An intervened chunk of the replay with its episode's outcome.
#[derive(Debug, Clone)]
pub struct IntervenedChunk {
    /// The transition (its `executed` frames are what the operator issued).
    pub transition: Transition,
    /// Whether its episode succeeded.
    pub success: bool,
}

/// Monte-Carlo returns of one episode's transitions (in any order): `G_k = r_k +
/// γ^{2n}(1 − done_k) G_{k+2}`, following each transition to its successor two decisions
/// on. `None` where the chain is cut (a successor missing or excluded).
pub fn mc_returns(transitions: &[Transition], span_discount: f64) -> Vec<Option<f64>> {
    let by_seq: std::collections::BTreeMap<u32, usize> = transitions
        .iter()
        .enumerate()
        .map(|(i, t)| (t.seq, i))
        .collect();
    let mut memo: Vec<Option<Option<f64>>> = vec![None; transitions.len()];
    // Successors have larger `seq`: resolving from the last decision down needs no recursion.
    for (&seq, &i) in by_seq.iter().rev() {
        let t = &transitions[i];
        let value = if t.excluded {
            None
        } else if t.done {
            Some(f64::from(t.reward))
        } else {
            by_seq
                .get(&(seq + 2))
                .and_then(|&j| memo[j].flatten())
                .map(|next| f64::from(t.reward) + span_discount * next)
        };
        memo[i] = Some(value);
    }
    memo.into_iter().map(Option::flatten).collect()
}

/// Calibration of `Q` on held-out decisions.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Decisions measured.
    pub decisions: usize,
    /// Mean of `Q − G` (ensemble-mean `Q`).
    pub bias: f64,
    /// Pearson correlation of `Q` with `G` (0 when either is constant).
    pub correlation: f64,
    /// Mean `Q`.
    pub q_mean: f64,
    /// Mean Monte-Carlo return.
    pub return_mean: f64,
    /// Mean over decisions of the standard deviation of `Q` across the ensemble.
    pub ensemble_spread: f64,
    /// AUC of `Q` for the episode's success, per phase (`None`: one class only).
    pub auc_by_phase: Vec<PhaseAuc>,
}

/// AUC of one phase.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseAuc {
    /// First frame of the phase.
    pub first_frame: u32,
    /// One past its last frame.
    pub end_frame: u32,
    /// Decisions in it.
    pub decisions: usize,
    /// The AUC (probability that a success's `Q` exceeds a failure's), if both occur.
    pub auc: Option<f64>,
}

/// How the critic ranks the operator's chunks against an anchor action.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Ranking {
    /// Mean cosine of `∇_a Q` at the anchor with `issued − anchor`.
    pub cos_mean: f64,
    /// Fraction of chunks with a positive cosine.
    pub cos_positive: f64,
    /// Mean `Q(issued) − Q(anchor)` over all chunks.
    pub q_gap: f64,
    /// ... over the chunks of episodes that succeeded (`None`: none).
    pub q_gap_success: Option<f64>,
    /// ... over the chunks of episodes that failed (`None`: none).
    pub q_gap_failure: Option<f64>,
    /// RMS of `issued − anchor` over the execution region, action units.
    pub offset_rms: f64,
}

/// How the critic ranks the operator's chunks (issued on intervened chunks), taken at two
/// anchors. At the actor's own action the actor loss is near its equilibrium, where the
/// value gradient balances the BC pull toward the operator's action and the smoothness
/// term, so there the cosine is negative by construction wherever BC matters; the
/// question "does the critic prefer the operator's correction?" is answered at the base
/// policy's action `ā`, where no loss has settled.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// Intervened chunks measured.
    pub chunks: usize,
    /// Anchored at the current actor's execution region (`issued − actor` is the
    /// operator's correction of the actor).
    pub at_actor: Ranking,
    /// Anchored at the base policy's reference `ā[n,2n)`.
    pub at_base: Ranking,
}

/// RMS per element of each actor-loss term's gradient with respect to the actor's chunk.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TermGradients {
    /// Of `−w_q·Q`.
    pub value: f64,
    /// Of `w_bc·BC`.
    pub bc: f64,
    /// Of `w_smooth·Σ w_k ‖Δ^k‖²`.
    pub smooth: f64,
}

/// How much of the correction bound the actor uses on a batch's execution regions.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ResidualUse {
    /// RMS of `(a − ā) / bound` over `[n, 2n)`.
    pub rms_fraction: f64,
    /// Fraction of elements with `|a − ā| > 0.9 · bound`.
    pub saturated: f64,
}

/// The replay's executed execution regions against the base policy's reference.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActionSpread {
    /// Transitions measured.
    pub transitions: usize,
    /// RMS of `a[n,2n) − ā[n,2n)` over every measured transition, action units.
    pub all_rms: f64,
    /// ... over intervened transitions (`None`: none).
    pub intervened_rms: Option<f64>,
    /// ... over the others (`None`: none).
    pub other_rms: Option<f64>,
}

/// Everything measured at one checkpoint.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CriticDiagnostics {
    /// On held-out episodes.
    pub calibration: Calibration,
    /// On the replay's intervened chunks (`None`: none sampled).
    pub alignment: Option<Alignment>,
    /// On a replay batch.
    pub actor_terms: TermGradients,
    /// On a replay batch.
    pub residual: ResidualUse,
    /// On the replay sample.
    pub replay_spread: ActionSpread,
}

/// Measures `learner` on `held_out` decisions, `intervened` chunks, a `batch` of replay
/// transitions (the actor loss's terms, the residual's use) and a larger replay `sample`
/// (the action spread, which needs no network). Rows that fail their shape check are an
/// error (they came from the same run).
pub fn diagnose(
    learner: &Learner,
    held_out: &[HeldOutDecision],
    intervened: &[IntervenedChunk],
    batch: &[Transition],
    sample: &[Transition],
) -> super::Result<CriticDiagnostics> {
    Ok(CriticDiagnostics {
        calibration: calibration(learner, held_out)?,
        alignment: alignment(learner, intervened)?,
        actor_terms: actor_terms(learner, batch)?,
        residual: residual_use(learner, batch)?,
        replay_spread: action_spread(learner, sample),
    })
}

impl CriticDiagnostics {
    /// Whether every measurement is a finite number. A diverging learner gives NaN or
    /// infinities, which JSON cannot hold: such a point is reported as not finite and not
    /// stored.
    pub fn is_finite(&self) -> bool {
        let c = &self.calibration;
        let mut values = vec![
            c.bias,
            c.correlation,
            c.q_mean,
            c.return_mean,
            c.ensemble_spread,
            self.actor_terms.value,
            self.actor_terms.bc,
            self.actor_terms.smooth,
            self.residual.rms_fraction,
            self.residual.saturated,
            self.replay_spread.all_rms,
        ];
        values.extend(c.auc_by_phase.iter().filter_map(|p| p.auc));
        values.extend(self.replay_spread.intervened_rms);
        values.extend(self.replay_spread.other_rms);
        if let Some(a) = &self.alignment {
            for r in [&a.at_actor, &a.at_base] {
                values.extend([r.cos_mean, r.cos_positive, r.q_gap, r.offset_rms]);
                values.extend(r.q_gap_success);
                values.extend(r.q_gap_failure);
            }
        }
        values.iter().all(|v| v.is_finite())
    }

    /// One paragraph for a terminal: each measurement with its unit.
    pub fn summary(&self) -> String {
        let c = &self.calibration;
        let aucs: Vec<String> = c
            .auc_by_phase
            .iter()
            .map(|p| p.auc.map_or_else(|| "-".to_owned(), |a| format!("{a:.2}")))
            .collect();
        let mut out = format!(
            "Q on {} held-out decisions: bias {:+.3} against the Monte-Carlo return (mean Q {:.3}, return {:.3}), correlation {:.2}, AUC by phase [{}], ensemble spread {:.3}",
            c.decisions,
            c.bias,
            c.q_mean,
            c.return_mean,
            c.correlation,
            aucs.join(", "),
            c.ensemble_spread,
        );
        match &self.alignment {
            Some(a) => {
                let gap = |g: Option<f64>| g.map_or_else(|| "-".to_owned(), |g| format!("{g:+.3}"));
                for (anchor, r) in [("the actor", &a.at_actor), ("the base", &a.at_base)] {
                    out += &format!(
                        "\n  {} intervened chunks, at {anchor} (issued {:.1} mm RMS away): cos(grad_a Q, issued - {anchor}) {:+.2}, positive on {:.0} %; Q(issued) - Q({anchor}) {:+.3} (episodes that succeeded {}, failed {})",
                        a.chunks,
                        r.offset_rms * 1e3,
                        r.cos_mean,
                        r.cos_positive * 100.0,
                        r.q_gap,
                        gap(r.q_gap_success),
                        gap(r.q_gap_failure),
                    );
                }
            }
            None => out += "\n  no intervened chunks in the recent replay",
        }
        let t = &self.actor_terms;
        let r = &self.residual;
        let s = &self.replay_spread;
        let mm = |x: Option<f64>| x.map_or_else(|| "-".to_owned(), |x| format!("{:.2}", x * 1e3));
        out += &format!(
            "\n  actor-loss gradient RMS: value {:.2e}, BC {:.2e}, smoothness {:.2e}; residual {:.0} % of the bound RMS, {:.1} % of entries near it; replay executed - base {:.2} mm RMS (intervened {}, others {})",
            t.value,
            t.bc,
            t.smooth,
            r.rms_fraction * 100.0,
            r.saturated * 100.0,
            s.all_rms * 1e3,
            mm(s.intervened_rms),
            mm(s.other_rms),
        );
        out
    }
}

fn batch_of(learner: &Learner, rows: &[Transition]) -> super::Result<Batch> {
    Batch::from_transitions(learner.shapes(), rows, learner.device())
}

fn floats(t: &Tensor) -> Vec<f64> {
    let t = t
        .to_kind(Kind::Double)
        .to_device(tch::Device::Cpu)
        .reshape([-1]);
    Vec::<f64>::try_from(&t).unwrap_or_default()
}

/// Ensemble mean and standard deviation of `Q` on the batch's own actions.
fn q_mean_spread(learner: &Learner, batch: &Batch) -> (Vec<f64>, Vec<f64>) {
    tch::no_grad(|| {
        let q = learner
            .critics()
            .forward(batch.critic_args())
            .squeeze_dim(2);
        let mean = q.mean_dim(0, false, Kind::Float);
        let spread = if q.size()[0] > 1 {
            q.std_dim(0, true, false)
        } else {
            mean.zeros_like()
        };
        (floats(&mean), floats(&spread))
    })
}

/// The critics' value of each transition's own, executed action: the ensemble mean of `Q`
/// and its standard deviation across the members, one pair per row, in order.
pub fn ensemble_q(learner: &Learner, rows: &[Transition]) -> super::Result<Vec<(f64, f64)>> {
    let mut out = Vec::with_capacity(rows.len());
    for rows in rows.chunks(256) {
        let (mean, spread) = q_mean_spread(learner, &batch_of(learner, rows)?);
        out.extend(mean.into_iter().zip(spread));
    }
    Ok(out)
}

fn calibration(learner: &Learner, held_out: &[HeldOutDecision]) -> super::Result<Calibration> {
    if held_out.is_empty() {
        return Ok(Calibration::default());
    }
    let mut q = Vec::with_capacity(held_out.len());
    let mut spread = Vec::with_capacity(held_out.len());
    for rows in held_out.chunks(256) {
        let transitions: Vec<Transition> = rows.iter().map(|d| d.transition.clone()).collect();
        let (m, s) = q_mean_spread(learner, &batch_of(learner, &transitions)?);
        q.extend(m);
        spread.extend(s);
    }
    let g: Vec<f64> = held_out.iter().map(|d| d.mc_return).collect();
    let n = q.len() as f64;
    let q_mean = q.iter().sum::<f64>() / n;
    let return_mean = g.iter().sum::<f64>() / n;
    let longest = held_out
        .iter()
        .map(|d| d.episode_frames)
        .max()
        .unwrap_or(1)
        .max(1);
    let auc_by_phase = (0..PHASES)
        .map(|p| {
            let first = (longest as usize * p / PHASES) as u32;
            let end = (longest as usize * (p + 1) / PHASES) as u32;
            let (pos, neg): (Vec<_>, Vec<_>) = held_out
                .iter()
                .zip(&q)
                .filter(|(d, _)| d.transition.frame >= first && d.transition.frame < end)
                .partition(|(d, _)| d.success);
            let pos: Vec<f64> = pos.into_iter().map(|(_, &q)| q).collect();
            let neg: Vec<f64> = neg.into_iter().map(|(_, &q)| q).collect();
            PhaseAuc {
                first_frame: first,
                end_frame: end,
                decisions: pos.len() + neg.len(),
                auc: auc(&pos, &neg),
            }
        })
        .collect();
    Ok(Calibration {
        decisions: held_out.len(),
        bias: q_mean - return_mean,
        correlation: correlation(&q, &g),
        q_mean,
        return_mean,
        ensemble_spread: spread.iter().sum::<f64>() / n,
        auc_by_phase,
    })
}

/// The probability that a positive's score exceeds a negative's (ties count one half).
pub fn auc(positives: &[f64], negatives: &[f64]) -> Option<f64> {
    if positives.is_empty() || negatives.is_empty() {
        return None;
    }
    let mut wins = 0.0;
    for p in positives {
        for q in negatives {
            wins += if p > q {
                1.0
            } else if p == q {
                0.5
            } else {
                0.0
            };
        }
    }
    Some(wins / (positives.len() * negatives.len()) as f64)
}

/// Pearson correlation (0 when either side has no variance).
pub fn correlation(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    if n < 2 {
        return 0.0;
    }
    let mx = x[..n].iter().sum::<f64>() / n as f64;
    let my = y[..n].iter().sum::<f64>() / n as f64;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x[..n].iter().zip(&y[..n]) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    if sxx <= 0.0 || syy <= 0.0 {
        0.0
    } else {
        sxy / (sxx * syy).sqrt()
    }
}

/// The current actor's chunk for the batch's decisions (no gradient).
fn actor_chunk(learner: &Learner, batch: &Batch) -> Tensor {
    tch::no_grad(|| {
        learner
            .actor()
            .forward(&batch.z, &batch.state, &batch.reference)
    })
}

fn alignment(
    learner: &Learner,
    intervened: &[IntervenedChunk],
) -> super::Result<Option<Alignment>> {
    if intervened.is_empty() {
        return Ok(None);
    }
    let n = learner.shapes().region_frames as i64;
    let success: Vec<bool> = intervened.iter().map(|c| c.success).collect();
    let mut at_actor = RankingSums::default();
    let mut at_base = RankingSums::default();
    for rows in intervened.chunks(256) {
        let transitions: Vec<Transition> = rows.iter().map(|c| c.transition.clone()).collect();
        let batch = batch_of(learner, &transitions)?;
        let q_issued = tch::no_grad(|| {
            learner
                .critics()
                .forward(batch.critic_args())
                .mean_dim(0, false, Kind::Float)
        });
        let actor = actor_chunk(learner, &batch).narrow(1, n, n);
        let base = batch.reference.narrow(1, n, n);
        at_actor.add(learner, &batch, &q_issued, &actor);
        at_base.add(learner, &batch, &q_issued, &base);
    }
    Ok(Some(Alignment {
        chunks: intervened.len(),
        at_actor: at_actor.ranking(&success),
        at_base: at_base.ranking(&success),
    }))
}

/// Per-chunk cosines and `Q` gaps at one anchor, gathered over batches.
#[derive(Default)]
struct RankingSums {
    cos: Vec<f64>,
    gaps: Vec<f64>,
    offset_sq: f64,
    offset_count: usize,
}

impl RankingSums {
    /// The batch's chunks at `anchor` (`[B, n, A]`, the frames the critics value).
    fn add(&mut self, learner: &Learner, batch: &Batch, q_issued: &Tensor, anchor: &Tensor) {
        let leaf = anchor.detach().set_requires_grad(true);
        let args = super::nets::CriticArgs {
            z: &batch.z,
            state: &batch.state,
            committed: &batch.committed,
            executed: &leaf,
            reference: &batch.reference,
        };
        let q_anchor = learner
            .critics()
            .forward(args)
            .mean_dim(0, false, Kind::Float);
        let grads = Tensor::run_backward(&[q_anchor.sum(Kind::Float)], &[&leaf], false, false);
        let grad = grads[0].reshape([batch.size(), -1]);
        let offset = (&batch.executed - anchor.detach()).reshape([batch.size(), -1]);
        let dot = (&grad * &offset).sum_dim_intlist(1, false, Kind::Float);
        let norms =
            grad.norm_scalaropt_dim(2, [1], false) * offset.norm_scalaropt_dim(2, [1], false);
        self.cos.extend(floats(&(dot / norms.clamp_min(1e-12))));
        self.gaps
            .extend(floats(&(q_issued - q_anchor.detach()).reshape([-1])));
        self.offset_sq += offset.square().sum(Kind::Double).double_value(&[]);
        self.offset_count += offset.numel();
    }

    fn ranking(&self, success: &[bool]) -> Ranking {
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let split = |want: bool| {
            let picked: Vec<f64> = success
                .iter()
                .zip(&self.gaps)
                .filter(|&(&s, _)| s == want)
                .map(|(_, &g)| g)
                .collect();
            (!picked.is_empty()).then(|| mean(&picked))
        };
        Ranking {
            cos_mean: mean(&self.cos),
            cos_positive: self.cos.iter().filter(|&&c| c > 0.0).count() as f64
                / self.cos.len().max(1) as f64,
            q_gap: mean(&self.gaps),
            q_gap_success: split(true),
            q_gap_failure: split(false),
            offset_rms: (self.offset_sq / self.offset_count.max(1) as f64).sqrt(),
        }
    }
}

fn actor_terms(learner: &Learner, replay: &[Transition]) -> super::Result<TermGradients> {
    if replay.is_empty() {
        return Ok(TermGradients::default());
    }
    let weights = ActorWeights::new(learner.config(), learner.shapes());
    let n = learner.shapes().region_frames as i64;
    let batch = batch_of(learner, replay)?;
    let chunk = actor_chunk(learner, &batch)
        .detach()
        .set_requires_grad(true);
    let grad_rms = |term: Tensor| -> f64 {
        let g = Tensor::run_backward(&[term], &[&chunk], false, false);
        g[0].square().mean(Kind::Double).double_value(&[]).sqrt()
    };
    let values = rule::q_values(
        learner.critics(),
        &batch.z,
        &batch.state,
        &batch.committed,
        &chunk,
        &batch.reference,
        n,
    );
    let q_weight = weights.value_weight(|| values.abs().mean(Kind::Float).double_value(&[]));
    let value = grad_rms(values.mean(Kind::Float) * (-q_weight));
    let bc = grad_rms(rule::bc_term(&chunk, &batch.target) * weights.bc);
    let smooth = grad_rms(
        rule::smoothness_term(
            &rule::executed_sequence(&batch.committed, &chunk, n),
            weights.orders,
        ) * weights.smooth,
    );
    Ok(TermGradients { value, bc, smooth })
}

fn residual_use(learner: &Learner, replay: &[Transition]) -> super::Result<ResidualUse> {
    if replay.is_empty() {
        return Ok(ResidualUse::default());
    }
    let n = learner.shapes().region_frames as i64;
    let bound = learner.config().correction_bound;
    let batch = batch_of(learner, replay)?;
    let fraction = ((actor_chunk(learner, &batch) - &batch.reference) / bound).narrow(1, n, n);
    Ok(ResidualUse {
        rms_fraction: fraction
            .square()
            .mean(Kind::Double)
            .double_value(&[])
            .sqrt(),
        saturated: fraction
            .abs()
            .gt(0.9)
            .to_kind(Kind::Double)
            .mean(Kind::Double)
            .double_value(&[]),
    })
}

fn action_spread(learner: &Learner, replay: &[Transition]) -> ActionSpread {
    let shapes = learner.shapes();
    let (n, d) = (shapes.region_frames, shapes.action_dim);
    let mut sums = [(0.0f64, 0usize); 2];
    for t in replay {
        let reference = &t.reference[n * d..2 * n * d];
        let slot = &mut sums[usize::from(t.intervened)];
        for frame in 0..n {
            for &dim in &shapes.trainable_dims {
                let e = f64::from(t.executed[frame * d + dim] - reference[frame * d + dim]);
                slot.0 += e * e;
                slot.1 += 1;
            }
        }
    }
    let rms = |(sum, count): (f64, usize)| (count > 0).then(|| (sum / count as f64).sqrt());
    ActionSpread {
        transitions: replay.len(),
        all_rms: rms((sums[0].0 + sums[1].0, sums[0].1 + sums[1].1)).unwrap_or(0.0),
        intervened_rms: rms(sums[1]),
        other_rms: rms(sums[0]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::test_support::{tiny_learner, tiny_shapes};

    /// A transition of the tiny shapes: decision `seq`, every action value `action`.
    fn transition(seq: u32, reward: f32, done: bool, action: f32) -> Transition {
        let s = tiny_shapes();
        let (n, d) = (s.region_frames, s.action_dim);
        Transition {
            seq,
            frame: seq * n as u32,
            state: vec![0.1; s.state_dim],
            z: vec![0.2; s.z_dim],
            committed: vec![action; n * d],
            executed: vec![action; n * d],
            target: vec![action; 2 * n * d],
            reference: vec![0.0; 2 * n * d],
            reward,
            next_state: vec![0.1; s.state_dim],
            next_z: vec![0.2; s.z_dim],
            next_reference: vec![0.0; 2 * n * d],
            next_committed: vec![action; n * d],
            done,
            intervened: false,
            excluded: false,
        }
    }

    /// Makes every online critic output `value` whatever its input.
    fn set_constant_critics(learner: &Learner, value: f32) {
        let vars = learner.var_stores()[2].variables();
        let mut weight = vars["critic.out.weight"].shallow_clone();
        let mut bias = vars["critic.out.bias"].shallow_clone();
        tch::no_grad(|| {
            let _ = weight.zero_();
            let _ = bias.fill_(f64::from(value));
        });
    }

    #[test]
    fn ensemble_q_gives_every_row_its_value_across_batches() {
        let learner = tiny_learner();
        // More rows than one batch of 256 takes, so the second batch is read as well.
        let rows: Vec<Transition> = (0..300).map(|k| transition(k, 0.0, false, 0.1)).collect();
        set_constant_critics(&learner, 0.75);
        let q = ensemble_q(&learner, &rows).expect("Q of every row");
        assert_eq!(q.len(), rows.len());
        for (mean, spread) in q {
            assert!((mean - 0.75).abs() < 1e-6, "mean {mean}");
            assert!(spread.abs() < 1e-6, "spread {spread}");
        }
        assert!(ensemble_q(&learner, &[]).expect("no rows").is_empty());
    }

    #[test]
    fn monte_carlo_returns_follow_each_decision_two_on_and_stop_at_a_cut() {
        let g = 0.5;
        // Two interleaved chains (seq 0, 2, 4 and 1, 3): 4 ends with reward 1, 3 is cut
        // (its successor 5 is missing) and so is 1 behind it.
        let ts = [
            transition(0, 0.0, false, 0.0),
            transition(1, 0.0, false, 0.0),
            transition(2, 0.25, false, 0.0),
            transition(3, 0.0, false, 0.0),
            transition(4, 1.0, true, 0.0),
        ];
        let r = mc_returns(&ts, g);
        assert_eq!(
            r,
            [
                Some(0.25 * g + g * g),
                None,
                Some(0.25 + g),
                None,
                Some(1.0)
            ]
        );
        // An excluded decision cuts its chain too.
        let mut cut = ts.clone();
        cut[4].excluded = true;
        assert_eq!(mc_returns(&cut, g), [None, None, None, None, None]);
    }

    #[test]
    fn a_constant_critic_is_measured_as_one() {
        let learner = tiny_learner();
        set_constant_critics(&learner, 0.7);
        let held_out: Vec<HeldOutDecision> = (0..6)
            .map(|k| HeldOutDecision {
                transition: transition(k, 0.0, false, 0.01 * k as f32),
                mc_return: f64::from(k % 2),
                success: k % 2 == 1,
                episode_frames: 12,
            })
            .collect();
        let c = calibration(&learner, &held_out).expect("calibration");
        assert_eq!(c.decisions, 6);
        assert!((c.q_mean - 0.7).abs() < 1e-6, "{c:?}");
        assert!((c.bias - 0.2).abs() < 1e-6, "{c:?}");
        assert_eq!(c.correlation, 0.0);
        assert!(c.ensemble_spread < 1e-6);
        // Every phase with both outcomes ranks them by a tie: 0.5.
        for phase in &c.auc_by_phase {
            if let Some(auc) = phase.auc {
                assert_eq!(auc, 0.5, "{phase:?}");
            }
        }
        let intervened: Vec<IntervenedChunk> = held_out
            .iter()
            .map(|d| IntervenedChunk {
                transition: d.transition.clone(),
                success: d.success,
            })
            .collect();
        let a = alignment(&learner, &intervened)
            .expect("alignment")
            .expect("chunks");
        assert_eq!(a.chunks, 6);
        // No gradient: no cosine; the same Q everywhere: no gap.
        for r in [&a.at_actor, &a.at_base] {
            assert_eq!(r.cos_positive, 0.0);
            assert!(r.q_gap.abs() < 1e-6 && r.cos_mean.abs() < 1e-6, "{a:?}");
        }
        // Issued 0.01·k against a zero reference: the offset from the base is its RMS.
        let want = (held_out
            .iter()
            .map(|d| f64::from(d.transition.executed[0]).powi(2))
            .sum::<f64>()
            / 6.0)
            .sqrt();
        assert!((a.at_base.offset_rms - want).abs() < 1e-6, "{a:?}");
        let t = actor_terms(
            &learner,
            &held_out
                .iter()
                .map(|d| d.transition.clone())
                .collect::<Vec<_>>(),
        )
        .expect("terms");
        assert_eq!(t.value, 0.0);
        assert!(t.bc > 0.0 && t.smooth > 0.0, "{t:?}");
        let mut d = CriticDiagnostics {
            calibration: c,
            alignment: Some(a),
            actor_terms: t,
            ..CriticDiagnostics::default()
        };
        assert!(d.is_finite());
        if let Some(a) = d.alignment.as_mut() {
            a.at_base.q_gap_failure = Some(f64::NAN);
        }
        assert!(!d.is_finite());
    }

    #[test]
    fn the_replay_spread_is_the_executed_regions_offset_from_the_base() {
        let learner = tiny_learner();
        let mut ts = vec![
            transition(0, 0.0, false, 0.003),
            transition(1, 0.0, false, 0.004),
        ];
        ts[1].intervened = true;
        let s = action_spread(&learner, &ts);
        assert_eq!(s.transitions, 2);
        assert!((s.other_rms.expect("others") - 0.003).abs() < 1e-7, "{s:?}");
        assert!(
            (s.intervened_rms.expect("intervened") - 0.004).abs() < 1e-7,
            "{s:?}"
        );
        assert!((s.all_rms - (0.5f64 * (0.003f64.powi(2) + 0.004f64.powi(2))).sqrt()).abs() < 1e-7);
    }

    #[test]
    fn auc_counts_pairs_and_ties() {
        assert_eq!(auc(&[2.0, 3.0], &[1.0]), Some(1.0));
        assert_eq!(auc(&[1.0], &[2.0, 3.0]), Some(0.0));
        assert_eq!(auc(&[1.0], &[1.0]), Some(0.5));
        assert_eq!(auc(&[], &[1.0]), None);
    }

    #[test]
    fn correlation_of_a_line_is_one_and_of_a_constant_zero() {
        let x = [1.0, 2.0, 3.0];
        assert!((correlation(&x, &[2.0, 4.0, 6.0]) - 1.0).abs() < 1e-12);
        assert!((correlation(&x, &[3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        assert_eq!(correlation(&x, &[1.0, 1.0, 1.0]), 0.0);
    }
}
