//! The by-hand executor's steps on the CPU: each network through [`by_hand`]'s passes,
//! the critics split over threads member by member, the one-member networks (the actor
//! and its target) over the batch's rows in [`ROW_PARTS`] fixed parts.

use super::adam::{AdamSlice, AdamStep};
use super::by_hand::{self, Input, floats};
use super::parallel::compute_then_finish;
use super::{ActorNet, ActorPass, Backend, MemberValue, Trained};
use crate::learner::batch::Batch;
use crate::learner::nets::{Actor, CriticArgs, CriticEnsemble, EnsembleMlp, MemberMlp};
use crate::learner::rule;
use tch::Tensor;

/// Batch rows per part when one network's by-hand pass is split by rows: a fixed count,
/// whatever the threads, so the arithmetic (and each bit of it) does not depend on them.
const ROW_PARTS: i64 = 2;

/// One part of a batch's rows through one network by hand: the network's views, the
/// part's input rows and the workspace holding its forward values.
pub(super) struct RowPart {
    net: MemberMlp,
    x: Tensor,
    ws: by_hand::Workspace,
}

/// The actor's chunk `ā + b·tanh(f(z, s, ā))` with no autograd graph.
pub(super) fn actor_chunk(
    backend: &Backend,
    actor: &Actor,
    z: &Tensor,
    state: &Tensor,
    reference: &Tensor,
) -> Tensor {
    let input = Actor::input(z, state, reference);
    let parts = forward_in_row_parts(backend, || actor.mlp().member(0, false), &input);
    let chunk = actor.chunk(reference, &row_parts_output(&parts).tanh());
    for part in parts {
        backend.workspaces.give_back(part.ws);
    }
    chunk
}

/// The actor's forward for a step: the chunk built from a leaf at the network's output
/// through tanh, so autograd runs only the losses from there on.
pub(super) fn actor_forward(backend: &Backend, actor: &Actor, batch: &Batch) -> ActorPass {
    let input = Actor::input(&batch.z, &batch.state, &batch.reference);
    let parts = forward_in_row_parts(backend, || actor.mlp().member(0, false), &input);
    let tanh = row_parts_output(&parts).tanh().set_requires_grad(true);
    let chunk = actor.chunk(&batch.reference, &tanh);
    ActorPass {
        chunk,
        net: ActorNet::ByHand { tanh, parts },
    }
}

/// The actor's backward from `loss` through the leaf `tanh`, then by hand through the
/// network in its row parts; their gradients are summed in row order and applied.
pub(super) fn actor_backward(
    backend: &Backend,
    tanh: Tensor,
    parts: Vec<RowPart>,
    loss: &Tensor,
    actor: &Trained<'_>,
    step: &AdamStep,
) {
    // Through tanh: ∂/∂f = ∂/∂t · (1 − t²).
    let grad_tanh = Tensor::run_backward(&[loss], &[&tanh], false, false);
    let grad_out = tch::no_grad(|| {
        let t = tanh.detach();
        let slope: Tensor = 1.0 - &t * &t;
        (&grad_tanh[0] * slope).contiguous()
    });
    let parts = weight_gradients_in_row_parts(backend.threads, parts, &grad_out);
    if let Some(first) = parts.first() {
        for (slot, grad) in actor.slots.iter().zip(first.ws.gradients()) {
            actor.opt.update(step, slot.index(), Some(0), grad);
        }
    }
    for part in parts {
        backend.workspaces.give_back(part.ws);
    }
}

/// The target critics in `subset` (int64 indices) on `args`, `[M, B, 1]`, split over the
/// backend's threads.
pub(super) fn target_values(
    backend: &Backend,
    critics: &CriticEnsemble,
    subset: &Tensor,
    args: CriticArgs<'_>,
) -> Tensor {
    let indices = Vec::<i64>::try_from(subset.reshape([-1]))
        .unwrap_or_else(|e| panic!("the target subset must be an int64 vector: {e}"));
    let x = critics.input(args);
    let rows = x.size()[0];
    let mlp = critics.mlp();
    let pool = &backend.workspaces;
    // Tensors are not `Sync`: each job carries its own handle of the input.
    let jobs: Vec<(MemberMlp, Tensor)> = indices
        .iter()
        .map(|&i| (mlp.member(i, false), x.shallow_clone()))
        .collect();
    let compute = |(net, x): (MemberMlp, Tensor)| {
        let mut ws = pool.take(rows, &net);
        by_hand::forward(&net, Input::Whole(&x), &mut ws);
        let q = ws.output().copy();
        pool.give_back(ws);
        q
    };
    Tensor::stack(
        &compute_then_finish(backend.threads, jobs, compute, |q| q),
        0,
    )
}

/// [`Backend::fit_critics`] by hand: each critic is updated right after its backward, as
/// no autograd graph holds its weights. The summed loss and the summed per-critic mean
/// prediction (the staged small vectors are left to the caller).
pub(super) fn fit_critics(
    backend: &Backend,
    critics: &Trained<'_>,
    step: &AdamStep,
    x: &Tensor,
    y: &Tensor,
) -> (f64, f64) {
    let (mlp, slots) = (critics.mlp, critics.slots);
    let rows = x.size()[0];
    let targets = y.contiguous();
    let targets = floats(&targets);
    // Tensors are not `Sync`: each job carries its own handle of the input.
    let jobs: Vec<(MemberMlp, Vec<AdamSlice>, Tensor)> = (0..mlp.members())
        .map(|i| (mlp.member(i, false), critics.slices(i), x.shallow_clone()))
        .collect();
    let pool = &backend.workspaces;
    let compute = |(net, slices, x): (MemberMlp, Vec<AdamSlice>, Tensor)| {
        let mut ws = pool.take(rows, &net);
        by_hand::forward(&net, Input::Whole(&x), &mut ws);
        let (q, grad) = ws.output_and_grad();
        let sums = rule::critic_loss_and_gradient(q, targets, grad);
        by_hand::weight_gradients(&net, &x, &mut ws);
        super::apply(slots, step, &slices, ws.gradients());
        pool.give_back(ws);
        sums
    };
    let results = compute_then_finish(backend.threads, jobs, compute, |r| r);
    // Summed in member order, whatever thread computed each.
    results
        .into_iter()
        .fold((0.0, 0.0), |(loss, q), (l, m)| (loss + l, q + m))
}

/// [`Backend::value_gradients`] by hand (`mean |Q_i|` is always measured).
pub(super) fn value_gradients(
    backend: &Backend,
    critics: &EnsembleMlp,
    fixed: &Tensor,
    valued: &Tensor,
    with_rows: bool,
) -> Vec<MemberValue> {
    let rows = fixed.size()[0];
    let fixed_columns = fixed.size()[1];
    let pool = &backend.workspaces;
    // Tensors are not `Sync`: each job carries its own handles of the inputs.
    let jobs: Vec<(MemberMlp, Tensor, Tensor)> = (0..critics.members())
        .map(|i| {
            (
                critics.member(i, false),
                fixed.shallow_clone(),
                valued.shallow_clone(),
            )
        })
        .collect();
    let compute = |(net, fixed, varying): (MemberMlp, Tensor, Tensor)| {
        let mut ws = pool.take(rows, &net);
        let input = Input::Split {
            fixed: &fixed,
            varying: &varying,
        };
        by_hand::forward(&net, input, &mut ws);
        let (q, grad) = ws.output_and_grad();
        let count = q.len().max(1) as f64;
        let q_sum: f64 = q.iter().map(|&q| f64::from(q)).sum();
        let abs_sum: f64 = q.iter().map(|&q| f64::from(q.abs())).sum();
        let per_sample = with_rows.then(|| Tensor::from_slice(q).view([rows, 1]));
        // The gradient of mean_B Q_i with respect to each Q_i.
        grad.fill((1.0 / count) as f32);
        let input_grad = by_hand::input_gradient(&net, fixed_columns, &mut ws);
        pool.give_back(ws);
        let scalar = |v: f64| Tensor::from(v as f32);
        (
            input_grad,
            scalar(q_sum / count),
            scalar(abs_sum / count),
            per_sample,
        )
    };
    compute_then_finish(
        backend.threads,
        jobs,
        compute,
        |(gradient, q_mean, abs_mean, q)| MemberValue {
            gradient,
            q_mean,
            abs_mean,
            q,
        },
    )
}

/// One network's forward by hand on `x`'s rows in [`ROW_PARTS`] parts, split over the
/// backend's threads; `net` gives the network's views for each part.
fn forward_in_row_parts(
    backend: &Backend,
    net: impl Fn() -> MemberMlp,
    x: &Tensor,
) -> Vec<RowPart> {
    let rows = x.size()[0];
    let per_part = (rows + ROW_PARTS - 1) / ROW_PARTS;
    let jobs: Vec<(MemberMlp, Tensor)> = (0..ROW_PARTS)
        .map(|k| k * per_part)
        .filter(|&start| start < rows)
        .map(|start| (net(), x.narrow(0, start, per_part.min(rows - start))))
        .collect();
    let pool = &backend.workspaces;
    let compute = |(net, x): (MemberMlp, Tensor)| {
        let mut ws = pool.take(x.size()[0], &net);
        by_hand::forward(&net, Input::Whole(&x), &mut ws);
        RowPart { net, x, ws }
    };
    compute_then_finish(backend.threads, jobs, compute, |p| p)
}

/// The network's output over every row, the parts' outputs in row order.
fn row_parts_output(parts: &[RowPart]) -> Tensor {
    let outputs: Vec<&Tensor> = parts.iter().map(|p| p.ws.output()).collect();
    Tensor::cat(&outputs, 0)
}

/// Each part's parameter gradients from its rows of `grad_out` (`[B, out]`), split over
/// `threads`, then summed into the first part's (in row order).
fn weight_gradients_in_row_parts(
    threads: usize,
    parts: Vec<RowPart>,
    grad_out: &Tensor,
) -> Vec<RowPart> {
    let mut start = 0;
    let jobs: Vec<(RowPart, Tensor)> = parts
        .into_iter()
        .map(|part| {
            let rows = part.x.size()[0];
            let grad = grad_out.narrow(0, start, rows);
            start += rows;
            (part, grad)
        })
        .collect();
    let compute = |(mut part, grad): (RowPart, Tensor)| {
        part.ws.output_and_grad().1.copy_from_slice(floats(&grad));
        by_hand::weight_gradients(&part.net, &part.x, &mut part.ws);
        part
    };
    let mut parts = compute_then_finish(threads, jobs, compute, |p| p);
    if let Some((first, rest)) = parts.split_first_mut() {
        for part in rest {
            first.ws.add_gradients(&part.ws);
        }
    }
    parts
}
