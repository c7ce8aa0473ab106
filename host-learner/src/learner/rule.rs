//! The learning rule, in one place, as training runs it: the method paper's chunk-skip
//! backup over the objective's `2n` frames (Eq. 3 as §3.3 restricts it) for the critics
//! (Algorithm 1, lines 24–28), and for the actor the objective with its value-gradient
//! truncation (Eq. 4) as the loss of Eq. 5 (line 30).
//!
//! ```text
//! critic:  a'  = clamp( π⁻(z', s', ā') + clip(ε, ±c),  ā' ± b ),    ε ~ N(0, σ²)
//!          y   = r + γ^{2n} (1 − done) · min_{i∈M} Q⁻_i(z', s', ã'[0,n), a'[n,2n))
//!          L_Q = Σ_i mean_B ( Q_i(z, s, ã[0,n), a[n,2n)) − y )²
//!          (κ > 0, `intervention_margin`: each intervened row adds the row
//!           ( z, s, ã[0,n), π(z, s, ā)[n,2n) ) with target y − κ·rms(π − a)[n,2n) / b)
//! actor:   L_π = − w_q · mean_i Q_i(z, s, sg[ã[0,n)], a[n,2n))   (or, guarded,
//!                  − w_q · (mean_i Q_i − β·std_i Q_i) per sample: `value_lower_bound`)
//!                + w_bc · ‖a − a_target‖²_[0,2n)
//!                + w_smooth · Σ_{k=1..3} w_k ‖Δ^k (sg[ã[0,n)] ++ a[n,2n))‖²
//!                  (or of the residual, sg[ã − ā][0,n) ++ (a − ā)[n,2n): `smoothness_of`)
//! ```
//!
//! `a = π_θ(z, s, ā)` is the actor's chunk over `[0, 2n)`, `ã` the committed frames the
//! robot really issued, `M` a random subset of the `N` target critics (REDQ), `a'` the
//! target actor's chunk with TD3's clipped noise. **Gradient truncation**: the critics take
//! the recorded `ã`, detached, for the committed region, so the value gradient reaches the
//! actor only through `a[n, 2n)` ([`first_valued_frame`]).
//!
//! [`Learner::critic_step`](super::Learner::critic_step) and
//! [`Learner::actor_step`](super::Learner::actor_step) call [`td_target`],
//! [`critic_loss`] and [`actor_loss`]; the backend ([`super::backend`]) evaluates only the
//! networks these functions name (through autograd, or by hand on the CPU) and hands back
//! what they need: the target networks' outputs, and the value term as a [`ValueTerm`].
//! The CPU backend fits each critic with [`critic_loss_and_gradient`], the slice form of
//! [`critic_loss`]. The learner's tests hold every backend to these functions run through
//! autograd on the batched ensembles, on the same batch (`learner/update.rs`).
//!
//! Norms: `‖x‖²` sums over frames and trainable dims and averages over the batch. The
//! critic loss averages the squared TD error over the batch and sums it over the ensemble
//! (Algorithm 1 sums over the batch; the mean only rescales the step).

use super::batch::Batch;
use super::config::{CommittedInput, LearnerConfig, Shapes, SmoothnessOf};
use super::nets::{CriticArgs, CriticEnsemble};
use super::rng::LearnerRng;
use super::update::ActorStats;
use tch::{Device, Kind, Tensor};

/// The rule's constants for one learner, derived once from its checked configuration and
/// its shapes ([`Rule::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rule {
    /// `n`, the frames of the committed and of the execution region.
    pub n: i64,
    /// `γ^{2n}`: the discount of one backup over the objective span.
    pub span_discount: f64,
    /// `b`, the largest residual the actor may add to `ā`.
    pub bound: f64,
    /// `σ` of TD3's target-smoothing noise, in action units.
    pub target_noise_std: f64,
    /// `c`, the clip of that noise, in action units.
    pub target_noise_clip: f64,
    /// `N`, the critics.
    pub critics: usize,
    /// `M`, the target subset's size.
    pub subset: usize,
    /// What the critics take for the committed region (the truncation's ablations).
    pub committed_input: CommittedInput,
    /// `κ` of the intervention margin ([`margin_targets`]); 0 adds no row.
    pub margin: f64,
    /// The actor loss's weights.
    pub actor: ActorWeights,
}

impl Rule {
    /// The rule `config` configures on `shapes`.
    pub fn new(config: &LearnerConfig, shapes: &Shapes) -> Self {
        Self {
            n: shapes.region_frames as i64,
            span_discount: span_discount(config.gamma, shapes),
            bound: config.correction_bound,
            target_noise_std: config.target_noise_std(),
            target_noise_clip: config.target_noise_limit(),
            critics: config.critics,
            subset: config.critic_subset,
            committed_input: config.committed_input,
            margin: config.intervention_margin,
            actor: ActorWeights::new(config, shapes),
        }
    }
}

/// `γ^{2n}`, the discount of one backup: a transition spans `2n` frames.
pub fn span_discount(gamma: f64, shapes: &Shapes) -> f64 {
    gamma.powi(shapes.span() as i32)
}

// ---------------------------------------------------------------------------------------
// The critic: the chunk-skip backup with TD3's target smoothing and REDQ's subset minimum.
// ---------------------------------------------------------------------------------------

/// The TD target `y [B, 1]` of `batch`. `target_actor` is `π⁻(z', s', ā')` (the chunk,
/// `[B, 2n, A]`), `target_critics` evaluates `Q⁻_i` for `i ∈ M` on the arguments it is
/// given (`[M, B, 1]`); `clipped_noise` is TD3's `clip(ε)` ([`clipped_noise`]). Call it
/// under `no_grad`: the target carries no gradient.
pub fn td_target(
    batch: &Batch,
    rule: &Rule,
    clipped_noise: &Tensor,
    target_actor: impl FnOnce() -> Tensor,
    target_critics: impl FnOnce(CriticArgs<'_>) -> Tensor,
) -> Tensor {
    let n = rule.n;
    let next = smoothed_target_action(
        &target_actor(),
        &batch.next_reference,
        clipped_noise,
        rule.bound,
    );
    let committed = target_committed(rule.committed_input, &batch.next_committed, &next, n);
    let q = target_critics(CriticArgs {
        z: &batch.next_z,
        state: &batch.next_state,
        committed: &committed,
        executed: &next.narrow(1, n, n),
        reference: &batch.next_reference,
    });
    critic_target(&batch.reward, &batch.done, rule.span_discount, &q)
}

/// `y = r + γ^{2n} (1 − done) · min_{i∈M} Q⁻_i`, from the subset's values `[M, B, 1]`.
/// `span_discount` is `γ^{2n}`.
pub fn critic_target(
    reward: &Tensor,
    done: &Tensor,
    span_discount: f64,
    subset_q: &Tensor,
) -> Tensor {
    let min_q = subset_q.amin(0, false);
    let alive = done.neg() + 1.0;
    reward + alive * min_q * span_discount
}

/// TD3's target noise: Gaussian with `std`, clipped to `±clip`, drawn from `rng`.
pub fn clipped_noise(
    rng: &mut LearnerRng,
    dims: &[i64],
    std: f64,
    clip: f64,
    device: Device,
) -> Tensor {
    let count = dims.iter().product::<i64>().max(0) as usize;
    let mut values = vec![0f32; count];
    rng.fill_normal(&mut values);
    let noise = (Tensor::from_slice(&values).reshape(dims) * std).clamp(-clip, clip);
    if device == Device::Cpu {
        noise
    } else {
        noise.to_device(device)
    }
}

/// `a' = π⁻(z', s', ā') + clip(ε)`, kept inside the residual bound around `ā'` so the
/// smoothed action is one the actor could have produced.
pub fn smoothed_target_action(
    target_chunk: &Tensor,
    reference: &Tensor,
    clipped_noise: &Tensor,
    bound: f64,
) -> Tensor {
    let lo = reference - bound;
    let hi = reference + bound;
    (target_chunk + clipped_noise).maximum(&lo).minimum(&hi)
}

/// The committed frames the target critics take: the next decision's `ã'` from the replay,
/// or, under the `no-truncation` ablation ([`CommittedInput::ActorUntruncated`]), the
/// target actor's own smoothed `a'[0,n)`.
pub fn target_committed(
    input: CommittedInput,
    next_committed: &Tensor,
    smoothed: &Tensor,
    n: i64,
) -> Tensor {
    match input {
        CommittedInput::ActorUntruncated => smoothed.narrow(1, 0, n),
        CommittedInput::Recorded | CommittedInput::Omitted => next_committed.shallow_clone(),
    }
}

/// `Σ_i mean_B (Q_i − y)²` for `q [N, B, 1]` and a fixed target `y [B, 1]`.
pub fn critic_loss(q: &Tensor, y: &Tensor) -> Tensor {
    let per_member = (q - y.detach()).square().mean_dim(1, false, Kind::Float);
    per_member.sum(Kind::Float)
}

/// One critic's term of [`critic_loss`] over plain values, and its gradient: for its
/// predictions `q` and the targets `y` (one per batch row) it writes `∂/∂q_b = 2(q_b −
/// y_b)/B` into `grad` and returns `(mean_B (q − y)², mean_B q)`. The CPU backend fits
/// each critic with it.
pub fn critic_loss_and_gradient(q: &[f32], y: &[f32], grad: &mut [f32]) -> (f64, f64) {
    let rows = q.len();
    let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
    let scale = 2.0 / rows as f32;
    for ((g, &q), &y) in grad.iter_mut().zip(q).zip(y) {
        let d = q - y;
        loss += f64::from(d * d);
        q_sum += f64::from(q);
        *g = scale * d;
    }
    (loss / rows as f64, q_sum / rows as f64)
}

/// The targets of the intervention margin's rows (off in the paper's rule: `κ = 0`).
///
/// At an intervened chunk the operator's frames `a[n,2n)` were issued instead of the
/// actor's, and their row keeps its TD target `y`. The margin adds a row for the actor's
/// own choice there, `π(z, s, ā)[n,2n)` with the same `z, s, ã[0,n)`, valued at
/// `y − κ·d`, where `d` is the RMS over frames and dims of `π − a` in units of the bound
/// `b`. It is the large-margin loss of learning from demonstrations (DQfD), on the
/// operator's corrections: the operator stepped in because the actor's choice was worse,
/// by more the further it was from the correction, and by nothing where they agree. It
/// gives the critics the one contrast the replay lacks, two actions at the same decision.
///
/// `y` is `[R, 1]`, `actor` and `operator` `[R, n, A]` for the `R` intervened rows.
pub fn margin_targets(
    y: &Tensor,
    actor: &Tensor,
    operator: &Tensor,
    kappa: f64,
    bound: f64,
) -> Tensor {
    let distance = ((actor - operator) / bound)
        .square()
        .mean_dim([1i64, 2].as_slice(), false, Kind::Float)
        .sqrt()
        .unsqueeze(1);
    y - distance * kappa
}

// ---------------------------------------------------------------------------------------
// The actor: Eq. 5, with Eq. 4's gradient truncation.
// ---------------------------------------------------------------------------------------

/// Weights of the actor loss.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActorWeights {
    /// `w_q`, the value term's weight.
    pub q: f64,
    /// Scale the value term by `1 / mean |Q|` (detached), as TD3+BC does.
    pub q_normalised: bool,
    /// `β`: the value term is the ensemble's lower bound `mean_i Q_i − β·std_i Q_i` per
    /// sample (0: the ensemble mean).
    pub lower_bound: f64,
    /// `w_bc` (divided by `2n·A` when the configuration asks for the per-frame mean).
    pub bc: f64,
    /// `w_smooth`.
    pub smooth: f64,
    /// `w_k`, k = 1..3.
    pub orders: [f64; 3],
    /// What the smoothness term is taken over ([`smoothed_sequence`]).
    pub smoothness_of: SmoothnessOf,
}

impl ActorWeights {
    /// The weights `config` sets on `shapes`.
    pub fn new(config: &LearnerConfig, shapes: &Shapes) -> Self {
        let frames_dims = (shapes.span() * shapes.trainable_dims.len()).max(1);
        Self {
            q: config.w_q,
            q_normalised: config.q_normalised,
            lower_bound: config.value_lower_bound,
            bc: if config.bc_per_frame {
                config.w_bc / frames_dims as f64
            } else {
                config.w_bc
            },
            smooth: config.w_smooth,
            orders: config.w_k,
            smoothness_of: config.smoothness_of,
        }
    }

    /// The value term's weight: `w_q`, or `w_q / mean |Q|` when normalised (`mean_abs_q`
    /// is asked only then).
    pub fn value_weight(&self, mean_abs_q: impl FnOnce() -> f64) -> f64 {
        if self.q_normalised {
            self.q / q_scale(mean_abs_q())
        } else {
            self.q
        }
    }
}

/// The first frame of the actor's chunk the critics value, and so the first its value
/// gradient reaches: `n` (the truncation: `a[n,2n)` only), or `0` under the `no-truncation`
/// ablation, where the critics take the actor's own `a[0,n)` for `ã`.
pub fn first_valued_frame(input: CommittedInput, n: i64) -> i64 {
    match input {
        CommittedInput::ActorUntruncated => 0,
        CommittedInput::Recorded | CommittedInput::Omitted => n,
    }
}

/// The value term `mean_i Q_i(z, s, sg[ã], a[n,2n))` of Eq. 5, as a backend computed it.
#[derive(Debug)]
pub enum ValueTerm {
    /// Every critic's values `[N, B, 1]`, differentiable in the actor's chunk (autograd
    /// through the critics: [`ValueTerm::through_critics`]).
    Autograd(Tensor),
    /// The critics run outside autograd; what they gave.
    Gathered(GatheredValue),
}

/// The value term gathered critic by critic outside autograd: it enters the actor's
/// backward as its linearisation at the current chunk, `⟨valued, ∂Q/∂valued⟩`, whose
/// gradient in the actor's weights is the value term's.
#[derive(Debug)]
pub struct GatheredValue {
    /// The frames the critics value, as they take them ([`CriticEnsemble::actions`]),
    /// with the actor's autograd history: from [`first_valued_frame`] on.
    pub valued: Tensor,
    /// `Σ_i ∂ mean_B Q_i / ∂ valued`, summed in member order (no autograd history); with
    /// the lower bound, each member's rows weighted by [`lower_bound_member_weights`], so
    /// that it is `N ∂ mean_B LB / ∂ valued`.
    pub gradient_sum: Tensor,
    /// `Σ_i mean_B Q_i`; with the lower bound, `N mean_B LB`.
    pub q_sum: Tensor,
    /// `Σ_i mean_B |Q_i|` (measured only for [`ActorWeights::q_normalised`]).
    pub abs_sum: Tensor,
    /// `N`, the critics summed over.
    pub members: i64,
}

impl ValueTerm {
    /// The value term through autograd: every critic of `critics` on the batch's `z`, `s`
    /// and the committed frames the truncation gives them (the recorded `ã`, detached; the
    /// actor's own `a[0,n)` under `no-truncation`), and the actor's `a[n,2n)`.
    pub fn through_critics(
        critics: &CriticEnsemble,
        batch: &Batch,
        chunk: &Tensor,
        n: i64,
    ) -> Self {
        Self::Autograd(q_values(
            critics,
            &batch.z,
            &batch.state,
            &batch.committed,
            chunk,
            &batch.reference,
            n,
        ))
    }
}

/// Every critic's `Q` for every sample, `[N, B, 1]`, with the truncation: the committed
/// region enters as the recorded, executed `ã` (detached), never as the actor's own
/// `a[0,n)`, so the value gradient reaches the actor only through `a[n,2n)`.
pub fn q_values(
    critics: &CriticEnsemble,
    z: &Tensor,
    state: &Tensor,
    committed: &Tensor,
    chunk: &Tensor,
    reference: &Tensor,
    n: i64,
) -> Tensor {
    let executed = chunk.narrow(1, n, n);
    let committed = match critics.committed_input() {
        // The `no-truncation` ablation: the actor's own committed frames, gradient and all.
        CommittedInput::ActorUntruncated => chunk.narrow(1, 0, n),
        CommittedInput::Recorded | CommittedInput::Omitted => committed.detach(),
    };
    critics.forward(CriticArgs {
        z,
        state,
        committed: &committed,
        executed: &executed,
        reference: &reference.detach(),
    })
}

/// Keeps the ensemble's standard deviation off zero, so that its gradient stays finite
/// where every critic agrees.
const STD_FLOOR_VARIANCE: f64 = 1e-12;

/// The value term per sample, guarded: `mean_i Q_i − β·std_i Q_i` over the ensemble's
/// `values [N, B, 1]` (population std), `[B, 1]`. At `β = 0` the ensemble mean of Eq. 5.
/// The actor cannot raise it by moving where the critics disagree, which is where one
/// critic's overestimate would lead it.
pub fn ensemble_lower_bound(values: &Tensor, beta: f64) -> Tensor {
    let mean = values.mean_dim(0, false, Kind::Float);
    if beta == 0.0 {
        return mean;
    }
    let variance = (values - &mean).square().mean_dim(0, false, Kind::Float);
    mean - (variance + STD_FLOOR_VARIANCE).sqrt() * beta
}

/// `∂(N · ensemble_lower_bound)/∂Q_i` for `values [N, B, 1]`: `1 − β (Q_i − μ)/σ`, the
/// weight of each member's value gradient on each sample when the members' gradients are
/// summed into the lower bound's (all ones at `β = 0`: the plain sum).
pub fn lower_bound_member_weights(values: &Tensor, beta: f64) -> Tensor {
    let mean = values.mean_dim(0, true, Kind::Float);
    let deviation = values - &mean;
    let std = (deviation.square().mean_dim(0, true, Kind::Float) + STD_FLOOR_VARIANCE).sqrt();
    (deviation / std) * (-beta) + 1.0
}

/// TD3+BC's normaliser: `mean |Q|` of a batch, detached, kept away from zero.
pub fn q_scale(mean_abs_q: f64) -> f64 {
    if mean_abs_q.is_finite() {
        mean_abs_q.max(1e-6)
    } else {
        1.0
    }
}

/// `‖a − a_target‖²` over `[0, 2n)`.
pub fn bc_term(chunk: &Tensor, target: &Tensor) -> Tensor {
    per_sample_sq_norm(&(chunk - target.detach()))
}

/// The sequence the robot executes over `[0, 2n)`: `sg[ã[0,n)] ++ a[n,2n)`.
pub fn executed_sequence(committed: &Tensor, chunk: &Tensor, n: i64) -> Tensor {
    Tensor::cat(&[committed.detach(), chunk.narrow(1, n, n)], 1)
}

/// The sequence the smoothness term differentiates: the executed one (Eq. 5), or under
/// [`SmoothnessOf::Residual`] what the actor adds to it, `sg[ã[0,n) − ā[0,n)] ++ (a −
/// ā)[n,2n)`, with `ā` the decision's reference.
pub fn smoothed_sequence(batch: &Batch, chunk: &Tensor, n: i64, of: SmoothnessOf) -> Tensor {
    match of {
        SmoothnessOf::Action => executed_sequence(&batch.committed, chunk, n),
        SmoothnessOf::Residual => executed_sequence(
            &(&batch.committed - batch.reference.narrow(1, 0, n)),
            &(chunk - batch.reference.detach()),
            n,
        ),
    }
}

/// `Σ_k w_k ‖Δ^k x‖²` with `Δ` the difference between consecutive frames of `x [B, F, A]`.
/// Orders with no difference left (`k ≥ F`) contribute nothing.
pub fn smoothness_term(sequence: &Tensor, weights: [f64; 3]) -> Tensor {
    let mut total = sequence.zeros_like().sum(Kind::Float);
    let mut diff = sequence.shallow_clone();
    for w in weights {
        let frames = diff.size()[1];
        if frames < 2 {
            break;
        }
        diff = diff.narrow(1, 1, frames - 1) - diff.narrow(1, 0, frames - 1);
        total += per_sample_sq_norm(&diff) * w;
    }
    total
}

/// Squared norm over every dim but the first, averaged over the first.
fn per_sample_sq_norm(x: &Tensor) -> Tensor {
    let batch = x.size()[0].max(1) as f64;
    x.square().sum(Kind::Float) / batch
}

/// The actor loss and its terms.
#[derive(Debug)]
pub struct ActorLoss {
    /// What the actor's backward differentiates: `w_bc·BC + w_smooth·S − w·Q` with the
    /// value term as the backend gave it. Its gradient is Eq. 5's; its value is Eq. 5's
    /// for [`ValueTerm::Autograd`] (a gathered value term enters as its linearisation).
    pub total: Tensor,
    /// The value term `Q` (ensemble mean), detached for a gathered value term.
    pub q: Tensor,
    /// The BC term before its weight.
    pub bc: Tensor,
    /// The smoothness term `Σ_k w_k ‖Δ^k‖²` before `w_smooth`.
    pub smooth: Tensor,
    /// The value term's weight `w` (`w_q`, or `w_q / mean |Q|`).
    pub q_weight: f64,
}

impl ActorLoss {
    /// What the step reports, with `weights` the loss was built with:
    /// `−w·Q + w_bc·BC + w_smooth·S` and its terms.
    pub fn stats(&self, weights: &ActorWeights) -> ActorStats {
        let (q, bc, smooth) = (
            self.q.double_value(&[]),
            self.bc.double_value(&[]),
            self.smooth.double_value(&[]),
        );
        ActorStats {
            loss: -q * self.q_weight + bc * weights.bc + smooth * weights.smooth,
            q,
            bc,
            smooth,
        }
    }
}

/// Eq. 5 for the actor's chunk `a = π_θ(z, s, ā)` (`[B, 2n, A]`) on `batch`, with the
/// value term `value` of the same chunk.
pub fn actor_loss(
    batch: &Batch,
    chunk: &Tensor,
    value: ValueTerm,
    n: i64,
    weights: &ActorWeights,
) -> ActorLoss {
    let (q, q_weight) = match &value {
        ValueTerm::Autograd(values) if weights.lower_bound == 0.0 => (
            values.mean(Kind::Float),
            weights.value_weight(|| values.abs().mean(Kind::Float).double_value(&[])),
        ),
        ValueTerm::Autograd(values) => (
            ensemble_lower_bound(values, weights.lower_bound).mean(Kind::Float),
            weights.value_weight(|| values.abs().mean(Kind::Float).double_value(&[])),
        ),
        ValueTerm::Gathered(g) => (
            &g.q_sum / g.members as f64,
            weights.value_weight(|| g.abs_sum.double_value(&[]) / g.members as f64),
        ),
    };
    let bc = bc_term(chunk, &batch.target);
    let smooth = smoothness_term(
        &smoothed_sequence(batch, chunk, n, weights.smoothness_of),
        weights.orders,
    );
    let value_part = match value {
        ValueTerm::Autograd(_) => -&q * q_weight,
        // ⟨valued, ∂(−w·Q)/∂valued⟩: its gradient in θ is that of −w·Q.
        ValueTerm::Gathered(g) => {
            (&g.valued * (g.gradient_sum * (-q_weight / g.members as f64))).sum(Kind::Float)
        }
    };
    let total = &bc * weights.bc + &smooth * weights.smooth + value_part;
    ActorLoss {
        total,
        q,
        bc,
        smooth,
        q_weight,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::test_support::{set_constant_target_critics, tiny_learner, tiny_shapes};
    use tch::Device;

    fn randn(dims: &[i64]) -> Tensor {
        Tensor::randn(dims, (Kind::Float, Device::Cpu))
    }

    fn max_abs(t: &Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }

    #[test]
    fn value_gradient_reaches_only_the_execution_region() {
        tch::manual_seed(1);
        let learner = tiny_learner();
        let n = 2;
        let chunk = randn(&[4, 2 * n, 2]).set_requires_grad(true);
        let committed = randn(&[4, n, 2]).set_requires_grad(true);
        let q = q_values(
            learner.critics(),
            &randn(&[4, 3]),
            &randn(&[4, 2]),
            &committed,
            &chunk,
            &randn(&[4, 2 * n, 2]),
            n,
        )
        .mean(Kind::Float);
        q.backward();
        let grad = chunk.grad();
        assert_eq!(
            max_abs(&grad.narrow(1, 0, n)),
            0.0,
            "a[0,n) must get no value gradient"
        );
        assert!(
            max_abs(&grad.narrow(1, n, n)) > 0.0,
            "a[n,2n) must get the value gradient"
        );
        let committed_grad = committed.grad();
        assert!(
            !committed_grad.defined() || max_abs(&committed_grad) == 0.0,
            "ã is a stop-gradient input"
        );
    }

    #[test]
    fn actor_loss_gradient_on_the_committed_region_is_the_bc_gradient_alone() {
        tch::manual_seed(2);
        let mut learner = tiny_learner();
        let shapes = tiny_shapes();
        let batch = Batch::synthetic(&shapes, 4, learner.rng_mut(), Device::Cpu);
        let n = 2;
        let chunk = randn(&[4, 2 * n, 2]).set_requires_grad(true);
        let weights = ActorWeights {
            q: 1.0,
            q_normalised: false,
            lower_bound: 0.0,
            bc: 0.7,
            smooth: 3.0,
            orders: [1.0, 1.0, 1.0],
            smoothness_of: SmoothnessOf::Action,
        };
        let value = ValueTerm::through_critics(learner.critics(), &batch, &chunk, n);
        let loss = actor_loss(&batch, &chunk, value, n, &weights);
        loss.total.backward();
        let grad = chunk.grad().narrow(1, 0, n);
        // d/da of w_bc · mean_B Σ (a − a_target)² is 2 w_bc (a − a_target) / B.
        let want = (chunk.narrow(1, 0, n) - batch.target.narrow(1, 0, n)) * (2.0 * 0.7 / 4.0);
        assert!(max_abs(&(grad - want)) < 1e-6);
    }

    #[test]
    fn smoothness_of_the_residual_costs_nothing_for_the_base_policys_own_motion() {
        tch::manual_seed(4);
        let mut learner = tiny_learner();
        let shapes = tiny_shapes();
        let mut batch = Batch::synthetic(&shapes, 4, learner.rng_mut(), Device::Cpu);
        let n = 2;
        // A rough reference, executed exactly: the committed frames are its first n.
        batch.committed = batch.reference.narrow(1, 0, n).copy();
        let on_base = batch.reference.copy();
        let of = |what| smoothness_term(&smoothed_sequence(&batch, &on_base, n, what), [1.0; 3]);
        assert!(of(SmoothnessOf::Action).double_value(&[]) > 1e-3);
        assert_eq!(of(SmoothnessOf::Residual).double_value(&[]), 0.0);
        // A step the actor adds at the seam is penalised, and its gradient reaches only
        // the execution region.
        let chunk = (&on_base + 0.01).set_requires_grad(true);
        let s = smoothness_term(
            &smoothed_sequence(&batch, &chunk, n, SmoothnessOf::Residual),
            [1.0; 3],
        );
        assert!(s.double_value(&[]) > 0.0);
        s.backward();
        let grad = chunk.grad();
        assert_eq!(max_abs(&grad.narrow(1, 0, n)), 0.0);
        assert!(max_abs(&grad.narrow(1, n, n)) > 0.0);
    }

    #[test]
    fn without_the_value_term_the_actor_loss_ignores_the_critics() {
        tch::manual_seed(3);
        let mut learner = tiny_learner();
        let shapes = tiny_shapes();
        let batch = Batch::synthetic(&shapes, 4, learner.rng_mut(), Device::Cpu);
        let n = 2;
        let bc_only = ActorWeights {
            q: 0.0,
            q_normalised: false,
            lower_bound: 0.0,
            bc: 0.7,
            smooth: 3.0,
            orders: [1.0, 1.0, 1.0],
            smoothness_of: SmoothnessOf::Action,
        };
        let chunk = randn(&[4, 2 * n, 2]).set_requires_grad(true);
        let value = ValueTerm::through_critics(learner.critics(), &batch, &chunk, n);
        let loss = actor_loss(&batch, &chunk, value, n, &bc_only);
        loss.total.backward();
        let got = chunk.grad();
        let plain = chunk.detach().set_requires_grad(true);
        let direct = bc_term(&plain, &batch.target) * 0.7
            + smoothness_term(&executed_sequence(&batch.committed, &plain, n), [1.0; 3]) * 3.0;
        direct.backward();
        assert!(max_abs(&(got - plain.grad())) < 1e-6);
        // With it, the execution region's gradient differs: the critics pull on it.
        let with_q = chunk.detach().set_requires_grad(true);
        let value = ValueTerm::through_critics(learner.critics(), &batch, &with_q, n);
        actor_loss(
            &batch,
            &with_q,
            value,
            n,
            &ActorWeights { q: 1.0, ..bc_only },
        )
        .total
        .backward();
        assert!(max_abs(&(with_q.grad().narrow(1, n, n) - plain.grad().narrow(1, n, n))) > 1e-6);
    }

    #[test]
    fn the_lower_bound_is_mean_less_beta_std_and_its_member_weights_are_its_gradient() {
        // Three critics on two samples: they disagree on the first, agree on the second.
        let values = Tensor::from_slice(&[1.0f32, 0.0, 2.0, 0.0, 3.0, 0.0])
            .view([3, 2, 1])
            .set_requires_grad(true);
        let beta = 0.5;
        let lb = ensemble_lower_bound(&values, beta);
        let std = (2.0f64 / 3.0).sqrt();
        assert!((lb.double_value(&[0, 0]) - (2.0 - beta * std)).abs() < 1e-5);
        assert!(
            lb.double_value(&[1, 0]).abs() < 1e-5,
            "agreement costs nothing"
        );
        let grad = Tensor::run_backward(&[&(lb.sum(Kind::Float) * 3.0)], &[&values], false, false);
        let weights = lower_bound_member_weights(&values.detach(), beta);
        assert!(
            max_abs(&(&grad[0] - &weights)) < 1e-5,
            "{grad:?} vs {weights:?}"
        );
        // The most optimistic critic counts least, and the weights still sum to N.
        assert!(weights.double_value(&[2, 0, 0]) < weights.double_value(&[0, 0, 0]));
        let total = weights.sum_dim_intlist(0, false, Kind::Float);
        assert!(max_abs(&(total - 3.0)) < 1e-5);
        // At β = 0 it is the ensemble mean, and every weight is 1.
        let mean = ensemble_lower_bound(&values.detach(), 0.0);
        assert!((mean.double_value(&[0, 0]) - 2.0).abs() < 1e-6);
        assert_eq!(
            max_abs(&(lower_bound_member_weights(&values.detach(), 0.0) - 1.0)),
            0.0
        );
    }

    #[test]
    fn the_margin_values_the_actors_frames_below_the_operators_by_their_distance() {
        let y = Tensor::from_slice(&[0.5f32, 0.9]).view([2, 1]);
        let operator = Tensor::zeros([2, 2, 3], (Kind::Float, Device::Cpu));
        // Row 0 agrees with the operator; row 1 is off by the whole bound everywhere.
        let actor = Tensor::cat(
            &[
                Tensor::zeros([1, 2, 3], (Kind::Float, Device::Cpu)),
                Tensor::full([1, 2, 3], 0.05, (Kind::Float, Device::Cpu)),
            ],
            0,
        );
        let targets = margin_targets(&y, &actor, &operator, 0.3, 0.05);
        let got = Vec::<f32>::try_from(targets.view([-1])).expect("floats");
        assert!(
            (got[0] - 0.5).abs() < 1e-6 && (got[1] - 0.6).abs() < 1e-6,
            "{got:?}"
        );
    }

    #[test]
    fn td_target_uses_gamma_to_the_two_n_and_masks_done() {
        let learner = tiny_learner();
        set_constant_target_critics(&learner, &[2.0; 5]);
        let shapes = tiny_shapes();
        let mut rng = LearnerRng::from_seed(0);
        let mut batch = Batch::synthetic(&shapes, 3, &mut rng, Device::Cpu);
        batch.reward = Tensor::from_slice(&[0.5f32, 0.5, -1.0]).reshape([3, 1]);
        batch.done = Tensor::from_slice(&[0.0f32, 1.0, 0.0]).reshape([3, 1]);
        let noise = Tensor::zeros([3, 4, 2], (Kind::Float, Device::Cpu));
        let y = learner.td_target(&batch, &Tensor::from_slice(&[0i64, 1]), &noise);
        let y = Vec::<f32>::try_from(y.reshape([-1])).expect("floats");
        // γ = 0.9, n = 2: γ^{2n} = 0.9^4 = 0.6561.
        let want = [0.5 + 0.6561 * 2.0, 0.5, -1.0 + 0.6561 * 2.0];
        for (got, want) in y.iter().zip(want) {
            assert!((f64::from(*got) - want).abs() < 1e-5, "{y:?} vs {want}");
        }
    }

    #[test]
    fn td_target_takes_the_minimum_over_the_drawn_subset_only() {
        let mut learner = tiny_learner();
        set_constant_target_critics(&learner, &[5.0, 3.0, 4.0, 1.0, 2.0]);
        let shapes = tiny_shapes();
        let mut batch = Batch::synthetic(&shapes, 2, learner.rng_mut(), Device::Cpu);
        batch.reward = Tensor::zeros([2, 1], (Kind::Float, Device::Cpu));
        batch.done = Tensor::zeros([2, 1], (Kind::Float, Device::Cpu));
        let noise = Tensor::zeros([2, 4, 2], (Kind::Float, Device::Cpu));
        let y_of = |subset: &[i64]| {
            learner
                .td_target(&batch, &Tensor::from_slice(subset), &noise)
                .get(0)
                .double_value(&[0])
                / learner.span_discount()
        };
        assert!((y_of(&[1, 2]) - 3.0).abs() < 1e-5);
        assert!((y_of(&[0, 3]) - 1.0).abs() < 1e-5);
        assert!((y_of(&[0, 2]) - 4.0).abs() < 1e-5);
        assert!((y_of(&[0, 1, 2, 3, 4]) - 1.0).abs() < 1e-5);
        // The subsets the learner draws are M = 2 distinct members, and the target follows.
        let values = [5.0, 3.0, 4.0, 1.0, 2.0];
        for _ in 0..20 {
            let (subset, noise) = learner.draw_target_randomness(&batch);
            let members = Vec::<i64>::try_from(&subset).expect("indices");
            assert_eq!(members.len(), 2);
            assert_ne!(members[0], members[1]);
            let want = members
                .iter()
                .map(|&m| values[m as usize])
                .fold(f64::INFINITY, f64::min);
            let got = learner
                .td_target(&batch, &subset, &noise)
                .get(0)
                .double_value(&[0]);
            assert!((got - want * learner.span_discount()).abs() < 1e-5);
        }
    }

    #[test]
    fn target_noise_is_clipped_and_the_target_action_stays_in_bounds() {
        let mut rng = LearnerRng::from_seed(9);
        let noise = clipped_noise(&mut rng, &[64, 4, 2], 10.0, 0.025, Device::Cpu);
        assert!(max_abs(&noise) <= 0.025 + 1e-9);
        assert!(
            max_abs(&noise) >= 0.025 - 1e-9,
            "a wide Gaussian must hit the clip"
        );
        let reference = randn(&[64, 4, 2]);
        // A target actor already at the edge of its bound, pushed further by the noise.
        let at_edge = &reference + 0.05 * randn(&[64, 4, 2]).sign();
        let smoothed = smoothed_target_action(&at_edge, &reference, &noise, 0.05);
        assert!(max_abs(&(&smoothed - &reference)) <= 0.05 + 1e-6);
        assert!(max_abs(&(&smoothed - &at_edge)) <= 0.025 + 1e-6);
        // Through the learner: defaults give σ = 0.01, clip 0.025.
        let mut learner = tiny_learner();
        let batch = Batch::synthetic(&tiny_shapes(), 64, learner.rng_mut(), Device::Cpu);
        let (_, noise) = learner.draw_target_randomness(&batch);
        assert!(max_abs(&noise) <= 0.025 + 1e-9);
    }

    #[test]
    fn smoothness_penalises_the_jump_at_the_chunk_boundary() {
        // n = 3, A = 2: ã = 0 over [0,3), the actor holds c over [0,6). Its own chunk is
        // perfectly smooth; the executed sequence 0,0,0,c,c,c jumps at frame n.
        let c = 0.1;
        let n = 3;
        let committed = Tensor::zeros([1, n, 2], (Kind::Float, Device::Cpu));
        let chunk = Tensor::full([1, 2 * n, 2], c, (Kind::Float, Device::Cpu));
        let own = smoothness_term(&chunk, [1.0, 1.0, 1.0]).double_value(&[]);
        assert_eq!(own, 0.0);
        let executed = executed_sequence(&committed, &chunk, n);
        let per_order = |w| smoothness_term(&executed, w).double_value(&[]);
        // Δ¹ has one c per dim, Δ² a (c, −c) pair, Δ³ (c, −2c, c): 1, 2 and 6 times c².
        assert!((per_order([1.0, 0.0, 0.0]) - 2.0 * c * c).abs() < 1e-7);
        assert!((per_order([0.0, 1.0, 0.0]) - 2.0 * 2.0 * c * c).abs() < 1e-7);
        assert!((per_order([0.0, 0.0, 1.0]) - 2.0 * 6.0 * c * c).abs() < 1e-7);
        assert!((per_order([1.0, 1.0, 1.0]) - 2.0 * 9.0 * c * c).abs() < 1e-7);
    }

    #[test]
    fn bc_term_is_the_squared_norm_averaged_over_the_batch() {
        let chunk = Tensor::full([2, 4, 2], 0.5, (Kind::Float, Device::Cpu));
        let target = Tensor::zeros([2, 4, 2], (Kind::Float, Device::Cpu));
        assert!((bc_term(&chunk, &target).double_value(&[]) - 8.0 * 0.25).abs() < 1e-7);
    }

    #[test]
    fn critic_loss_sums_members_and_averages_the_batch() {
        let q = Tensor::from_slice(&[1.0f32, 3.0, 0.0, 0.0]).reshape([2, 2, 1]);
        let y = Tensor::from_slice(&[1.0f32, 1.0]).reshape([2, 1]);
        // Member 0: (0² + 2²)/2 = 2; member 1: (1² + 1²)/2 = 1.
        assert!((critic_loss(&q, &y).double_value(&[]) - 3.0).abs() < 1e-7);
    }

    #[test]
    fn the_slice_form_of_the_critic_loss_is_one_members_term_and_its_gradient() {
        let q = [1.0f32, 3.0, -0.5];
        let y = [1.0f32, 1.0, 0.25];
        let mut grad = [0.0f32; 3];
        let (loss, q_mean) = critic_loss_and_gradient(&q, &y, &mut grad);
        let q_t = Tensor::from_slice(&q)
            .reshape([1, 3, 1])
            .set_requires_grad(true);
        let y_t = Tensor::from_slice(&y).reshape([3, 1]);
        let want = critic_loss(&q_t, &y_t);
        assert!((loss - want.double_value(&[])).abs() < 1e-6);
        assert!((q_mean - (1.0 + 3.0 - 0.5) / 3.0).abs() < 1e-6);
        want.backward();
        let autograd = Vec::<f32>::try_from(q_t.grad().reshape([-1])).expect("floats");
        for (g, w) in grad.iter().zip(&autograd) {
            assert!((g - w).abs() < 1e-6, "{grad:?} vs {autograd:?}");
        }
    }
}
