//! How the learning rule's steps are computed: the networks' passes, the threads and the
//! optimiser. [`super::rule`] says what a step computes; a [`Backend`] evaluates the
//! networks the rule names and applies the gradients, with one of two executors:
//!
//! * [`Executor::Autograd`]: libtorch's operations and autograd, member by member through
//!   views of the stacked ensemble weights (`autograd`); any device, the GPU's.
//! * [`Executor::ByHand`]: every network's forward and backward written out over CPU
//!   memory (`by_hand`: the products stay libtorch's, bias, LayerNorm and ReLU are row
//!   passes compiled for AVX-512 or AVX2, `simd`), the batch's rows of the one-member
//!   networks in two fixed parts (`cpu`); the CPU default. Only the losses past the
//!   actor's `tanh` still go through autograd, the rule's own functions.
//!
//! Both split the critics' per-member work over [`Backend::threads`] CPU threads
//! (`parallel`), each critic and each row part computed the same on any thread and summed
//! in a fixed order, so on the CPU the result is bitwise the same for any split. Adam
//! ([`adam`]) is one fused pass over each variable's memory on the CPU.
//!
//! The learner's tests (`learner/update.rs`) hold each executor to the rule run through
//! autograd on the batched ensembles, on the same batch.

pub mod adam;
mod autograd;
mod by_hand;
mod cpu;
mod parallel;
mod simd;

use super::batch::Batch;
use super::error::{LearnerError, Result};
use super::nets::{Actor, CriticArgs, CriticEnsemble, EnsembleMlp, MemberMlp};
use adam::{Adam, AdamSlice, AdamStep};
use by_hand::WorkspacePool;
use parallel::IntraOpThreads;
use tch::{Device, Tensor};

/// How the networks' forwards and backwards are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Executor {
    /// libtorch operations and autograd (any device).
    Autograd,
    /// Written out by hand over CPU memory (the CPU default).
    ByHand,
}

/// The executor, the threads and the by-hand passes' buffers of one learner.
#[derive(Debug)]
pub struct Backend {
    executor: Executor,
    /// CPU threads the per-member work is split over.
    threads: usize,
    /// The by-hand passes' buffers, kept from step to step.
    workspaces: WorkspacePool,
}

impl Backend {
    /// The default backend on `device`: by hand on the CPU, autograd elsewhere; as many
    /// threads as libtorch's intra-op count on the CPU, one on a GPU.
    pub fn new(device: Device) -> Self {
        let (executor, threads) = match device {
            Device::Cpu => (
                Executor::ByHand,
                usize::try_from(tch::get_num_threads()).unwrap_or(1).max(1),
            ),
            _ => (Executor::Autograd, 1),
        };
        Self {
            executor,
            threads,
            workspaces: WorkspacePool::default(),
        }
    }

    /// The executor.
    pub fn executor(&self) -> Executor {
        self.executor
    }

    /// Chooses the executor (tests compare them on the CPU; by hand needs CPU tensors).
    #[cfg(test)]
    pub(crate) fn set_executor(&mut self, executor: Executor) {
        self.executor = executor;
    }

    /// The threads the per-member work is split over.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Splits the per-member work over `threads` (at least 1).
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// By hand on the CPU, one libtorch intra-op thread for as long as the guard lives (a
    /// step): the step splits its work over [`Backend::threads`] itself.
    pub(crate) fn step_threads(&self) -> Option<IntraOpThreads> {
        (self.executor == Executor::ByHand).then(|| IntraOpThreads::set(1))
    }

    /// `π⁻(z', s', ā')`: the target actor's chunk, with no autograd graph.
    pub(crate) fn target_chunk(
        &self,
        actor: &Actor,
        z: &Tensor,
        state: &Tensor,
        reference: &Tensor,
    ) -> Tensor {
        match self.executor {
            Executor::ByHand => cpu::actor_chunk(self, actor, z, state, reference),
            Executor::Autograd => {
                actor.forward_member(&actor.mlp().member(0, false), z, state, reference)
            }
        }
    }

    /// `Q⁻_i` for the critics in `subset` (int64 indices) on `args`, `[M, B, 1]`, through
    /// views of their rows of the stacked weights (nothing gathered or copied).
    pub(crate) fn target_values(
        &self,
        critics: &CriticEnsemble,
        subset: &Tensor,
        args: CriticArgs<'_>,
    ) -> Tensor {
        match self.executor {
            Executor::ByHand => cpu::target_values(self, critics, subset, args),
            Executor::Autograd => critics.forward_members(subset, args),
        }
    }

    /// One Adam step of every critic on its term of the rule's critic loss, `mean_B (Q_i(x)
    /// − y)²`: each critic's forward and backward through views of its rows, its rows of
    /// the weight matrices updated from its own gradient, the small vectors staged and
    /// updated once for all (every variable gets exactly one update of one Adam step, as a
    /// whole-ensemble step would give). Returns the summed loss and the summed per-critic
    /// mean prediction, summed in member order.
    pub(crate) fn fit_critics(
        &self,
        critics: Trained<'_>,
        step: &AdamStep,
        x: &Tensor,
        y: &Tensor,
    ) -> (f64, f64) {
        let sums = match self.executor {
            Executor::ByHand => cpu::fit_critics(self, &critics, step, x, y),
            Executor::Autograd => autograd::fit_critics(self, &critics, step, x, y),
        };
        critics.update_staged(step);
        sums
    }

    /// `a = π_θ(z, s, ā)` on `batch`, and what the backward needs.
    pub(crate) fn actor_forward(&self, actor: &Actor, batch: &Batch) -> ActorPass {
        match self.executor {
            Executor::ByHand => cpu::actor_forward(self, actor, batch),
            Executor::Autograd => {
                let net = actor.mlp().member(0, true);
                let chunk = actor.forward_member(&net, &batch.z, &batch.state, &batch.reference);
                ActorPass {
                    chunk,
                    net: ActorNet::Autograd(net),
                }
            }
        }
    }

    /// For each critic, on the input `[fixed, valued]` (columns; `valued` without
    /// autograd history): `∂ mean_B Q_i / ∂ valued`, `mean_B Q_i`, with `with_abs`
    /// `mean_B |Q_i|` (else zero or measured anyway) and with `with_rows` every sample's
    /// `Q_i`, in member order. The critics take no gradient, and their first layer's input
    /// gradient is computed for `valued` only.
    pub(crate) fn value_gradients(
        &self,
        critics: &EnsembleMlp,
        fixed: &Tensor,
        valued: &Tensor,
        (with_abs, with_rows): (bool, bool),
    ) -> Vec<MemberValue> {
        match self.executor {
            Executor::ByHand => cpu::value_gradients(self, critics, fixed, valued, with_rows),
            Executor::Autograd => {
                autograd::value_gradients(self, critics, fixed, valued, (with_abs, with_rows))
            }
        }
    }

    /// The actor's backward from `loss` (the rule's actor loss of `pass.chunk`) and one
    /// Adam step of its weights.
    pub(crate) fn actor_backward(
        &self,
        pass: ActorPass,
        loss: &Tensor,
        actor: Trained<'_>,
        step: &AdamStep,
    ) {
        match pass.net {
            ActorNet::Autograd(net) => {
                let grads = Tensor::run_backward(&[loss], &net.parameters(), false, false);
                for (slot, grad) in actor.slots.iter().zip(&grads) {
                    actor.opt.update(step, slot.index(), Some(0), grad);
                }
            }
            ActorNet::ByHand { tanh, parts } => {
                cpu::actor_backward(self, tanh, parts, loss, &actor, step);
            }
        }
    }
}

/// One critic's share of the actor's value term, from [`Backend::value_gradients`].
pub(crate) struct MemberValue {
    /// `∂ mean_B Q_i / ∂ valued`: each sample's row is its own `∂Q_i/∂valued`, over `B`.
    pub gradient: Tensor,
    /// `mean_B Q_i` (a scalar).
    pub q_mean: Tensor,
    /// `mean_B |Q_i|` (a scalar; zero where not asked for).
    pub abs_mean: Tensor,
    /// Every sample's `Q_i`, `[B, 1]`, where asked for.
    pub q: Option<Tensor>,
}

/// The actor's chunk from [`Backend::actor_forward`], and how its network ran.
pub(crate) struct ActorPass {
    /// `a = π_θ(z, s, ā)`, `[B, 2n, A]`, differentiable in the actor's weights.
    pub chunk: Tensor,
    net: ActorNet,
}

/// How an actor step ran the actor's network, and what its backward needs.
enum ActorNet {
    /// Through autograd, on trainable views.
    Autograd(MemberMlp),
    /// By hand: the network's output through tanh (the leaf the losses' autograd stops
    /// at) and the batch's row parts with their forward values.
    ByHand {
        tanh: Tensor,
        parts: Vec<cpu::RowPart>,
    },
}

/// A trained network's stacked weights, its optimiser and how each variable is updated.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Trained<'a> {
    /// The stacked network.
    pub mlp: &'a EnsembleMlp,
    /// Its optimiser.
    pub opt: &'a Adam,
    /// For each of [`EnsembleMlp::stacked`], its variable in `opt` and how it is updated.
    pub slots: &'a [Slot],
}

impl Trained<'_> {
    /// Member `i`'s rows of each stacked variable in the optimiser, in `slots` order.
    fn slices(&self, i: i64) -> Vec<AdamSlice> {
        self.slots
            .iter()
            .map(|slot| self.opt.slice(slot.index(), Some(i)))
            .collect()
    }

    /// The staged small vectors' updates, once every member's rows are staged.
    fn update_staged(&self, step: &AdamStep) {
        for slot in self.slots {
            if let Slot::Staged(index) = *slot {
                self.opt.update_staged(step, index);
            }
        }
    }
}

/// How a stacked tensor's variable is updated in a step that runs member by member.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Slot {
    /// Row by row, each right after its member's backward (the weight matrices).
    Rows(usize),
    /// Gradients staged row by row, then one update of the whole variable (the small
    /// vectors, whose per-row updates would cost more in calls than in arithmetic).
    Staged(usize),
}

/// Applies a member's gradients (in `slots` order) to its slices: rows now, small vectors
/// staged.
fn apply(slots: &[Slot], step: &AdamStep, slices: &[AdamSlice], grads: &[Tensor]) {
    for ((slot, slice), grad) in slots.iter().zip(slices).zip(grads) {
        match slot {
            Slot::Rows(_) => slice.update(step, grad),
            Slot::Staged(_) => slice.stage(grad),
        }
    }
}

impl Slot {
    /// Rows of at least this many values are updated as they come.
    pub(crate) const ROW_UPDATE_MIN: i64 = 1 << 14;

    fn index(self) -> usize {
        match self {
            Self::Rows(index) | Self::Staged(index) => index,
        }
    }
}

/// For each of `mlp`'s stacked tensors, its variable in `opt` and how it is updated.
pub(crate) fn optimiser_slots(opt: &Adam, mlp: &EnsembleMlp) -> Result<Vec<Slot>> {
    mlp.stacked()
        .into_iter()
        .map(|t| {
            let index = opt.index_of(t).ok_or_else(|| LearnerError::Shape {
                what: "network tensor among the optimiser's variables".to_owned(),
                expected: 1,
                actual: 0,
            })?;
            let row = t.numel() as i64 / t.size().first().copied().unwrap_or(1).max(1);
            Ok(if row >= Slot::ROW_UPDATE_MIN {
                Slot::Rows(index)
            } else {
                Slot::Staged(index)
            })
        })
        .collect()
}
