//! The autograd executor's per-member work: each critic's forward and backward through
//! libtorch's autograd on views of its rows of the stacked weights, split over threads.

use super::adam::{AdamSlice, AdamStep};
use super::parallel::compute_then_finish;
use super::{Backend, MemberValue, Trained};
use crate::learner::nets::{EnsembleMlp, MemberMlp};
use crate::learner::rule;
use tch::{Kind, Tensor};

/// [`Backend::fit_critics`] through autograd: the summed loss and the summed per-critic
/// mean prediction (the staged small vectors are left to the caller).
pub(super) fn fit_critics(
    backend: &Backend,
    critics: &Trained<'_>,
    step: &AdamStep,
    x: &Tensor,
    y: &Tensor,
) -> (f64, f64) {
    let (mlp, slots) = (critics.mlp, critics.slots);
    let jobs: Vec<CriticJob> = (0..mlp.members())
        .map(|i| CriticJob {
            net: mlp.member(i, true),
            slices: critics.slices(i),
            x: x.shallow_clone(),
            y: y.shallow_clone(),
        })
        .collect();
    let results = compute_then_finish(
        backend.threads,
        jobs,
        CriticJob::compute,
        |(slices, grads, stats): (Vec<AdamSlice>, Vec<Tensor>, (Tensor, Tensor))| {
            super::apply(slots, step, &slices, &grads);
            stats
        },
    );
    // Summed in member order, whatever thread computed each.
    let (loss, q_sum) = tch::no_grad(|| {
        let zero = || Tensor::zeros([], (Kind::Float, x.device()));
        results
            .into_iter()
            .fold((zero(), zero()), |(loss, q), (l, m)| (loss + l, q + m))
    });
    (loss.double_value(&[]), q_sum.double_value(&[]))
}

/// [`Backend::value_gradients`] through autograd.
pub(super) fn value_gradients(
    backend: &Backend,
    critics: &EnsembleMlp,
    fixed: &Tensor,
    valued: &Tensor,
    (with_abs, with_rows): (bool, bool),
) -> Vec<MemberValue> {
    let jobs: Vec<ValueJob> = (0..critics.members())
        .map(|i| ValueJob {
            net: critics.member(i, false),
            fixed: fixed.shallow_clone(),
            // A tensor of its own per job: each marks its copy as requiring grad.
            valued: valued.detach(),
            with_abs,
            with_rows,
        })
        .collect();
    compute_then_finish(backend.threads, jobs, ValueJob::compute, |r| r)
}

/// One critic's share of a critic step, movable to another thread.
struct CriticJob {
    net: MemberMlp,
    /// The critic's rows of each stacked variable in the optimiser, in slot order.
    slices: Vec<AdamSlice>,
    x: Tensor,
    y: Tensor,
}

impl CriticJob {
    /// Forward and backward of the critic's term of the rule's critic loss: its
    /// gradients, and its loss and mean prediction.
    fn compute(self) -> (Vec<AdamSlice>, Vec<Tensor>, (Tensor, Tensor)) {
        let q = self.net.forward(&self.x);
        let loss = rule::critic_loss(&q.unsqueeze(0), &self.y);
        let grads = Tensor::run_backward(&[&loss], &self.net.parameters(), false, false);
        let stats = tch::no_grad(|| (loss.detach(), q.detach().mean(Kind::Float)));
        (self.slices, grads, stats)
    }
}

/// One critic's share of the value gradient in an actor step, movable to another thread.
struct ValueJob {
    net: MemberMlp,
    /// The input columns before the valued frames.
    fixed: Tensor,
    /// The valued frames as the critics take them (no autograd history).
    valued: Tensor,
    /// Whether to measure the mean |Q| (for the TD3+BC normalisation).
    with_abs: bool,
    /// Whether to keep every sample's `Q` (for the ensemble's lower bound).
    with_rows: bool,
}

impl ValueJob {
    /// `∂ mean(Q_i)/∂ valued`, `mean(Q_i)` and, if asked, `mean |Q_i|` and each `Q_i`.
    fn compute(self) -> MemberValue {
        let varying = self.valued.set_requires_grad(true);
        let values = self.net.forward_split(&self.fixed, &varying);
        let q = values.mean(Kind::Float);
        let gradient = Tensor::run_backward(&[&q], &[&varying], false, false)
            .into_iter()
            .next()
            .unwrap_or_else(|| varying.zeros_like());
        tch::no_grad(|| {
            let abs_mean = if self.with_abs {
                values.detach().abs().mean(Kind::Float)
            } else {
                q.zeros_like()
            };
            MemberValue {
                gradient,
                q_mean: q.detach(),
                abs_mean,
                q: self.with_rows.then(|| values.detach()),
            }
        })
    }
}
