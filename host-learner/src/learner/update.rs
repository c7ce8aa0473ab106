//! The learner: actor, critic ensemble, their targets and optimisers, and the update
//! schedule of Algorithm 1 (Process 2).

use super::batch::Batch;
use super::by_hand::{self, Input, WorkspacePool, floats};
use super::config::{CommittedInput, LearnerConfig, Shapes};
use super::error::{LearnerError, Result};
use super::losses::{self, ActorWeights};
use super::nets::{Actor, CriticArgs, CriticEnsemble, EnsembleMlp, MemberMlp, soft_update};
use super::optim::{Adam, AdamSlice, AdamStep};
use super::parallel::{IntraOpThreads, compute_then_finish};
use super::rng::LearnerRng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

/// How far training has gone (part of a checkpoint).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Critic iterations run.
    pub critic_steps: u64,
    /// Actor steps (and soft target updates) run.
    pub actor_steps: u64,
    /// Episodes trained on (each gave `G` critic iterations).
    pub episodes: u64,
}

/// What a critic step measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CriticStats {
    /// The summed critic loss.
    pub loss: f64,
    /// Mean prediction over members and batch.
    pub q_mean: f64,
    /// Mean target `y`.
    pub target_mean: f64,
}

/// What an actor step measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActorStats {
    /// The total actor loss.
    pub loss: f64,
    /// The value term (ensemble mean of Q).
    pub q: f64,
    /// The BC term before its weight.
    pub bc: f64,
    /// The smoothness term before `w_smooth`.
    pub smooth: f64,
}

/// One iteration: a critic step and, every `D`-th, an actor step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterationStats {
    /// The critic step.
    pub critic: CriticStats,
    /// The actor step, when this was a `D`-th iteration.
    pub actor: Option<ActorStats>,
}

/// Actor, critics, targets and optimisers on one libtorch device.
#[derive(Debug)]
pub struct Learner {
    config: LearnerConfig,
    shapes: Shapes,
    device: Device,
    pub(crate) actor_vs: nn::VarStore,
    actor: Actor,
    pub(crate) actor_target_vs: nn::VarStore,
    actor_target: Actor,
    pub(crate) critic_vs: nn::VarStore,
    critics: CriticEnsemble,
    pub(crate) critic_target_vs: nn::VarStore,
    critic_targets: CriticEnsemble,
    pub(crate) actor_opt: Adam,
    pub(crate) critic_opt: Adam,
    /// For each of the actor's and the critics' stacked tensors ([`EnsembleMlp::stacked`]
    /// order), its variable in the optimiser and how it is updated.
    actor_slots: Vec<Slot>,
    critic_slots: Vec<Slot>,
    pub(crate) rng: LearnerRng,
    pub(crate) counters: Counters,
    /// CPU threads the critics' per-member work is split over ([`Learner::set_threads`]).
    threads: usize,
    /// How each critic's forward and backward is computed.
    member_pass: MemberPass,
    /// The by-hand passes' buffers, kept from step to step.
    workspaces: WorkspacePool,
}

/// How a step computes each critic's forward and backward.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum MemberPass {
    /// libtorch operations and autograd (any device).
    Autograd,
    /// Written out by hand over CPU memory ([`by_hand`]), the CPU default.
    ByHand,
}

impl Learner {
    /// Fresh networks for `shapes` on `device`, targets equal to them, seeded by
    /// `config.seed`.
    pub fn new(config: LearnerConfig, shapes: Shapes, device: Device) -> Result<Self> {
        config.validate()?;
        shapes.validate()?;
        // Refuse sizes beyond the memory budget before any tensor is allocated.
        config.memory_bytes(&shapes)?;
        // The initial weights come from streams seeded by `config.seed` (see `nets`); the
        // learner's own stream draws the rest, so a checkpoint can carry it.
        let actor_vs = nn::VarStore::new(device);
        let actor = Actor::new(&(actor_vs.root() / "actor"), &shapes, &config);
        let mut actor_target_vs = nn::VarStore::new(device);
        let actor_target = Actor::new(&(actor_target_vs.root() / "actor"), &shapes, &config);
        let critic_vs = nn::VarStore::new(device);
        let critics = CriticEnsemble::new(&(critic_vs.root() / "critic"), &shapes, &config);
        let mut critic_target_vs = nn::VarStore::new(device);
        let critic_targets =
            CriticEnsemble::new(&(critic_target_vs.root() / "critic"), &shapes, &config);
        actor_target_vs.copy(&actor_vs)?;
        critic_target_vs.copy(&critic_vs)?;
        // Targets move only by soft updates, never by gradients.
        actor_target_vs.freeze();
        critic_target_vs.freeze();
        let actor_opt = Adam::new(&actor_vs, config.actor_lr);
        let critic_opt = Adam::new(&critic_vs, config.critic_lr);
        let actor_slots = optimiser_slots(&actor_opt, actor.mlp())?;
        let critic_slots = optimiser_slots(&critic_opt, critics.mlp())?;
        let rng = LearnerRng::from_seed(config.seed ^ 0x5EED_0F5A_1007);
        Ok(Self {
            config,
            shapes,
            device,
            actor_vs,
            actor,
            actor_target_vs,
            actor_target,
            critic_vs,
            critics,
            critic_target_vs,
            critic_targets,
            actor_opt,
            critic_opt,
            actor_slots,
            critic_slots,
            rng,
            counters: Counters::default(),
            threads: default_threads(device),
            member_pass: match device {
                Device::Cpu => MemberPass::ByHand,
                _ => MemberPass::Autograd,
            },
            workspaces: WorkspacePool::default(),
        })
    }

    /// Splits each step's per-critic work (forward, backward, Adam update) over `threads`
    /// CPU threads, each with one libtorch intra-op thread. On the CPU the networks that
    /// are one member (the target actor, the actor) run by hand with the batch's rows in
    /// two parts over the same threads, and the whole step runs at one intra-op thread;
    /// on a GPU they run on the calling thread. The default is the intra-op thread count
    /// (`tch::set_num_threads`) when the learner was built, on the CPU, and 1 on a GPU.
    /// Each critic's and each row part's arithmetic is the same on any thread and the
    /// sums over them keep their order, so on the CPU the result is bitwise the same for
    /// any split (a test checks it).
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.max(1);
    }

    /// The threads the critics' work is split over.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Chooses how the critics' passes are computed (tests compare the two).
    #[cfg(test)]
    pub(crate) fn set_member_pass(&mut self, pass: MemberPass) {
        self.member_pass = pass;
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &LearnerConfig {
        &self.config
    }

    /// The shapes.
    pub fn shapes(&self) -> &Shapes {
        &self.shapes
    }

    /// The device the networks live on.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The learner's random stream (batch sampling draws from it too).
    pub fn rng_mut(&mut self) -> &mut LearnerRng {
        &mut self.rng
    }

    /// The online actor.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// The online critic ensemble.
    pub fn critics(&self) -> &CriticEnsemble {
        &self.critics
    }

    /// The target critic ensemble.
    pub fn critic_targets(&self) -> &CriticEnsemble {
        &self.critic_targets
    }

    /// The var stores: online actor, target actor, online critics, target critics.
    pub fn var_stores(&self) -> [&nn::VarStore; 4] {
        [
            &self.actor_vs,
            &self.actor_target_vs,
            &self.critic_vs,
            &self.critic_target_vs,
        ]
    }

    /// `γ^{2n}`: the discount of one backup over the objective span.
    pub fn span_discount(&self) -> f64 {
        self.config.gamma.powi(self.shapes.span() as i32)
    }

    /// Whether the replay holds enough episodes to start training (the base-only seed).
    pub fn ready_to_train(&self, complete_episodes: u64) -> bool {
        complete_episodes >= u64::from(self.config.seed_episodes)
    }

    /// The TD target `y [B, 1]` for `batch`, with an explicit critic subset (int64
    /// indices) and clipped noise `[B, 2n, A]`. No gradient flows through it, and no
    /// autograd graph is built: the target networks run under `no_grad` (by hand on the
    /// CPU), the subset through views of the stacked target weights.
    pub fn td_target(&self, batch: &Batch, subset: &Tensor, clipped_noise: &Tensor) -> Tensor {
        let n = self.shapes.region_frames as i64;
        tch::no_grad(|| {
            let chunk = match self.member_pass {
                MemberPass::ByHand => {
                    let input =
                        Actor::input(&batch.next_z, &batch.next_state, &batch.next_reference);
                    let parts = self
                        .forward_in_row_parts(|| self.actor_target.mlp().member(0, false), &input);
                    let chunk = self
                        .actor_target
                        .chunk(&batch.next_reference, &row_parts_output(&parts).tanh());
                    for part in parts {
                        self.workspaces.give_back(part.ws);
                    }
                    chunk
                }
                MemberPass::Autograd => self.actor_target.forward_member(
                    &self.actor_target.mlp().member(0, false),
                    &batch.next_z,
                    &batch.next_state,
                    &batch.next_reference,
                ),
            };
            let smoothed = losses::smoothed_target_action(
                &chunk,
                &batch.next_reference,
                clipped_noise,
                self.actor_target.bound(),
            );
            let committed = target_committed(
                self.critic_targets.committed_input(),
                &batch.next_committed,
                &smoothed,
                n,
            );
            let args = CriticArgs {
                z: &batch.next_z,
                state: &batch.next_state,
                committed: &committed,
                executed: &smoothed.narrow(1, n, n),
                reference: &batch.next_reference,
            };
            let q = match self.member_pass {
                MemberPass::ByHand => self.target_values_by_hand(subset, args),
                MemberPass::Autograd => self.critic_targets.forward_members(subset, args),
            };
            losses::critic_target(&batch.reward, &batch.done, self.span_discount(), &q)
        })
    }

    /// The target critics in `subset` (int64 indices) on `args`, `[M, B, 1]`, by hand on
    /// the CPU ([`by_hand`]), split over [`Learner::threads`].
    fn target_values_by_hand(&self, subset: &Tensor, args: CriticArgs<'_>) -> Tensor {
        let indices = Vec::<i64>::try_from(subset.reshape([-1]))
            .unwrap_or_else(|e| panic!("the target subset must be an int64 vector: {e}"));
        let x = self.critic_targets.input(args);
        let rows = x.size()[0];
        let mlp = self.critic_targets.mlp();
        let pool = &self.workspaces;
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
        Tensor::stack(&compute_then_finish(self.threads, jobs, compute, |q| q), 0)
    }

    /// One network's forward by hand ([`by_hand`]) on `x`'s rows in [`ROW_PARTS`] parts,
    /// split over [`Learner::threads`]; `net` gives the network's views for each part.
    fn forward_in_row_parts(&self, net: impl Fn() -> MemberMlp, x: &Tensor) -> Vec<RowPart> {
        let rows = x.size()[0];
        let per_part = (rows + ROW_PARTS - 1) / ROW_PARTS;
        let jobs: Vec<(MemberMlp, Tensor)> = (0..ROW_PARTS)
            .map(|k| k * per_part)
            .filter(|&start| start < rows)
            .map(|start| (net(), x.narrow(0, start, per_part.min(rows - start))))
            .collect();
        let pool = &self.workspaces;
        let compute = |(net, x): (MemberMlp, Tensor)| {
            let mut ws = pool.take(x.size()[0], &net);
            by_hand::forward(&net, Input::Whole(&x), &mut ws);
            RowPart { net, x, ws }
        };
        compute_then_finish(self.threads, jobs, compute, |p| p)
    }

    /// By hand on the CPU, one libtorch intra-op thread for a step's length: the step
    /// splits its work over [`Learner::threads`] threads itself ([`IntraOpThreads`]).
    fn one_intra_op_thread(&self) -> Option<IntraOpThreads> {
        (self.member_pass == MemberPass::ByHand).then(|| IntraOpThreads::set(1))
    }

    /// Draws this batch's subset `M` (one subset per batch, as REDQ does) and clipped noise.
    pub fn draw_target_randomness(&mut self, batch: &Batch) -> (Tensor, Tensor) {
        let members = self
            .rng
            .subset(self.config.critics, self.config.critic_subset);
        let members: Vec<i64> = members.into_iter().map(|m| m as i64).collect();
        let subset = Tensor::from_slice(&members).to_device(self.device);
        let dims = [
            batch.size(),
            self.shapes.span() as i64,
            self.shapes.trainable() as i64,
        ];
        let noise = losses::clipped_noise(
            &mut self.rng,
            &dims,
            self.config.target_noise_std(),
            self.config.target_noise_limit(),
            self.device,
        );
        (subset, noise)
    }

    /// One gradient step of every critic towards the TD target (Algorithm 1, lines 24–28).
    ///
    /// The loss `Σ_i mean_B (Q_i − y)²` is a sum of one term per critic, so each critic's
    /// gradient is its own term's: the critics run one by one (split over
    /// [`Learner::threads`]), each forward and backward through views of its rows of the
    /// stacked weights (by hand on the CPU, module `by_hand`; through autograd elsewhere), then
    /// each critic's rows of the weight matrices get their Adam update from its gradient;
    /// the small vectors' gradients are staged and updated once for all critics. Every
    /// variable gets exactly one update of one Adam step, as a whole-ensemble step would
    /// give.
    pub fn critic_step(&mut self, batch: &Batch) -> CriticStats {
        let _threads = self.one_intra_op_thread();
        let (subset, noise) = self.draw_target_randomness(batch);
        let y = self.td_target(batch, &subset, &noise);
        let x = self.critics.input(batch.critic_args());
        let (loss, q_sum) = match self.member_pass {
            MemberPass::ByHand => self.critics_by_hand(&x, &y),
            MemberPass::Autograd => self.critics_by_autograd(&x, &y),
        };
        self.counters.critic_steps += 1;
        CriticStats {
            loss,
            q_mean: q_sum / self.critics.members() as f64,
            target_mean: y.mean(Kind::Float).double_value(&[]),
        }
    }

    /// [`Learner::critic_step`]'s forwards, backwards and updates through autograd: the
    /// summed loss and the summed per-critic mean prediction.
    fn critics_by_autograd(&mut self, x: &Tensor, y: &Tensor) -> (f64, f64) {
        let mlp = self.critics.mlp();
        let step = self.critic_opt.begin_step();
        let jobs: Vec<CriticJob> = (0..mlp.members())
            .map(|i| CriticJob {
                net: mlp.member(i, true),
                slices: self.critic_slices(i),
                x: x.shallow_clone(),
                y: y.shallow_clone(),
            })
            .collect();
        let slots = &self.critic_slots;
        let results = compute_then_finish(
            self.threads,
            jobs,
            CriticJob::compute,
            |(slices, grads, stats): (Vec<AdamSlice>, Vec<Tensor>, (Tensor, Tensor))| {
                for ((slot, slice), grad) in slots.iter().zip(&slices).zip(&grads) {
                    match slot {
                        Slot::Rows(_) => slice.update(&step, grad),
                        Slot::Staged(_) => slice.stage(grad),
                    }
                }
                stats
            },
        );
        self.update_staged_critic_slots(&step);
        // Summed in member order, whatever thread computed each.
        let (loss, q_sum) = tch::no_grad(|| {
            let zero = || Tensor::zeros([], (Kind::Float, self.device));
            results
                .into_iter()
                .fold((zero(), zero()), |(loss, q), (l, m)| (loss + l, q + m))
        });
        (loss.double_value(&[]), q_sum.double_value(&[]))
    }

    /// [`Learner::critic_step`]'s forwards, backwards and updates by hand on the CPU
    /// ([`by_hand`]): each critic is updated right after its backward, as no autograd
    /// graph holds its weights. The summed loss and the summed per-critic mean prediction.
    fn critics_by_hand(&mut self, x: &Tensor, y: &Tensor) -> (f64, f64) {
        let step = self.critic_opt.begin_step();
        let mlp = self.critics.mlp();
        let rows = x.size()[0];
        let targets = y.contiguous();
        let targets = floats(&targets);
        // Tensors are not `Sync`: each job carries its own handle of the input.
        let jobs: Vec<(MemberMlp, Vec<AdamSlice>, Tensor)> = (0..mlp.members())
            .map(|i| {
                (
                    mlp.member(i, false),
                    self.critic_slices(i),
                    x.shallow_clone(),
                )
            })
            .collect();
        let (slots, pool) = (&self.critic_slots, &self.workspaces);
        let compute = |(net, slices, x): (MemberMlp, Vec<AdamSlice>, Tensor)| {
            let mut ws = pool.take(rows, &net);
            by_hand::forward(&net, Input::Whole(&x), &mut ws);
            // Σ_B (q − y)² / B and its gradient 2(q − y)/B.
            let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
            let (q, grad) = ws.output_and_grad();
            let scale = 2.0 / rows as f32;
            for ((g, &q), &y) in grad.iter_mut().zip(q).zip(targets) {
                let d = q - y;
                loss += f64::from(d * d);
                q_sum += f64::from(q);
                *g = scale * d;
            }
            by_hand::weight_gradients(&net, &x, &mut ws);
            for ((slot, slice), grad) in slots.iter().zip(&slices).zip(ws.gradients()) {
                match slot {
                    Slot::Rows(_) => slice.update(&step, grad),
                    Slot::Staged(_) => slice.stage(grad),
                }
            }
            pool.give_back(ws);
            (loss / rows as f64, q_sum / rows as f64)
        };
        let results = compute_then_finish(self.threads, jobs, compute, |r| r);
        self.update_staged_critic_slots(&step);
        // Summed in member order, whatever thread computed each.
        results
            .into_iter()
            .fold((0.0, 0.0), |(loss, q), (l, m)| (loss + l, q + m))
    }

    /// Critic `i`'s rows of each stacked variable in the optimiser, in `critic_slots` order.
    fn critic_slices(&self, i: i64) -> Vec<AdamSlice> {
        self.critic_slots
            .iter()
            .map(|slot| self.critic_opt.slice(slot.index(), Some(i)))
            .collect()
    }

    /// The staged small vectors' updates, once every critic's rows are staged.
    fn update_staged_critic_slots(&self, step: &AdamStep) {
        for slot in &self.critic_slots {
            if let Slot::Staged(index) = *slot {
                self.critic_opt.update_staged(step, index);
            }
        }
    }

    /// One gradient step of the actor on Eq. 5 (Algorithm 1, line 30). The critics stay
    /// fixed: they run on views of their weights that take no gradient, and the value
    /// gradient flows through them to the actor's `a[n,2n)` only (their first layer's
    /// input gradient is computed for those columns alone).
    ///
    /// `−Q` is the mean of one term per critic, so its gradient `g = ∂(−Q)/∂a[n,2n)` is
    /// gathered critic by critic (split over [`Learner::threads`], summed in critic
    /// order), each forward and backward while its activations are in cache; it then
    /// enters the actor's backward as the linear term `⟨a[n,2n), g⟩`, whose gradient is
    /// `g`, next to the BC and smoothness terms. Under the `no-truncation`
    /// ablation ([`CommittedInput::Actor`]) the critics take the actor's own `a[0,n)` for
    /// `ã`, and `g` is the gradient for the whole `a[0,2n)`.
    pub fn actor_step(&mut self, batch: &Batch) -> ActorStats {
        let _threads = self.one_intra_op_thread();
        let n = self.shapes.region_frames as i64;
        let weights = self.actor_weights();
        // The actor's network by hand leaves autograd only the losses from its output
        // through tanh on: the chunk is built from a leaf there.
        let (chunk, actor_pass) = match self.member_pass {
            MemberPass::ByHand => {
                let input = Actor::input(&batch.z, &batch.state, &batch.reference);
                let parts = self.forward_in_row_parts(|| self.actor.mlp().member(0, false), &input);
                let tanh = row_parts_output(&parts).tanh().set_requires_grad(true);
                let chunk = self.actor.chunk(&batch.reference, &tanh);
                (chunk, ActorPass::ByHand { tanh, parts })
            }
            MemberPass::Autograd => {
                let net = self.actor.mlp().member(0, true);
                let chunk =
                    self.actor
                        .forward_member(&net, &batch.z, &batch.state, &batch.reference);
                (chunk, ActorPass::Autograd(net))
            }
        };
        // The actor's frames the critics value (from frame `first`), and the input
        // columns before them.
        let (frames, first, fixed) = match self.critics.committed_input() {
            CommittedInput::Actor => (
                chunk.shallow_clone(),
                0,
                Tensor::cat(&[&batch.z, &batch.state], 1),
            ),
            CommittedInput::Replay | CommittedInput::None => (
                chunk.narrow(1, n, n),
                n,
                self.critics.leading_input(
                    &batch.z,
                    &batch.state,
                    &batch.committed,
                    &batch.reference,
                ),
            ),
        };
        // As the critics take them; an affine map of the frames, so the value gradient
        // gathered for `varying` enters the actor's backward through it.
        let valued = self.critics.actions(&frames, &batch.reference, first);
        let critics = self.critics.mlp();
        let members = critics.members();
        let results = match self.member_pass {
            MemberPass::ByHand => self.values_by_hand(&fixed, &valued.detach()),
            MemberPass::Autograd => {
                let jobs: Vec<ValueJob> = (0..members)
                    .map(|i| ValueJob {
                        net: critics.member(i, false),
                        fixed: fixed.shallow_clone(),
                        valued: valued.detach(),
                        with_abs: weights.q_normalised,
                    })
                    .collect();
                compute_then_finish(self.threads, jobs, ValueJob::compute, |r| r)
            }
        };
        // Summed in member order, whatever thread computed each.
        let (value_grad, q_sum, abs_sum) = tch::no_grad(|| {
            let mut value_grad = valued.zeros_like();
            let mut q_sum = Tensor::zeros([], (Kind::Float, self.device));
            let mut abs_sum = Tensor::zeros([], (Kind::Float, self.device));
            for (grad, q, abs) in results {
                value_grad += grad;
                q_sum += q;
                if weights.q_normalised {
                    abs_sum += abs;
                }
            }
            (value_grad, q_sum, abs_sum)
        });
        let q = q_sum / members as f64;
        let q_weight = if weights.q_normalised {
            weights.q / losses::q_scale(abs_sum.double_value(&[]) / members as f64)
        } else {
            weights.q
        };
        let bc = losses::bc_term(&chunk, &batch.target);
        let smooth = losses::smoothness_term(
            &losses::executed_sequence(&batch.committed, &chunk, n),
            weights.orders,
        );
        let value_term = (&valued * (value_grad * (-q_weight / members as f64))).sum(Kind::Float);
        let surrogate = &bc * weights.bc + &smooth * weights.smooth + value_term;
        let step = self.actor_opt.begin_step();
        match actor_pass {
            ActorPass::Autograd(net) => {
                let grads = Tensor::run_backward(&[&surrogate], &net.parameters(), false, false);
                for (slot, grad) in self.actor_slots.iter().zip(&grads) {
                    self.actor_opt.update(&step, slot.index(), Some(0), grad);
                }
            }
            ActorPass::ByHand { tanh, parts } => {
                // Through tanh: ∂/∂f = ∂/∂t · (1 − t²).
                let grad_tanh = Tensor::run_backward(&[&surrogate], &[&tanh], false, false);
                let grad_out = tch::no_grad(|| {
                    let t = tanh.detach();
                    let slope: Tensor = 1.0 - &t * &t;
                    (&grad_tanh[0] * slope).contiguous()
                });
                let parts = weight_gradients_in_row_parts(self.threads, parts, &grad_out);
                if let Some(first) = parts.first() {
                    for (slot, grad) in self.actor_slots.iter().zip(first.ws.gradients()) {
                        self.actor_opt.update(&step, slot.index(), Some(0), grad);
                    }
                }
                for part in parts {
                    self.workspaces.give_back(part.ws);
                }
            }
        }
        self.counters.actor_steps += 1;
        let (q, bc, smooth) = (
            q.double_value(&[]),
            bc.double_value(&[]),
            smooth.double_value(&[]),
        );
        ActorStats {
            loss: -q * q_weight + bc * weights.bc + smooth * weights.smooth,
            q,
            bc,
            smooth,
        }
    }

    /// Each critic's `∂ mean(Q_i)/∂ valued`, `mean(Q_i)` and `mean |Q_i|` (as
    /// [`ValueJob::compute`] gives them), by hand on the CPU ([`by_hand`]).
    fn values_by_hand(&self, fixed: &Tensor, valued: &Tensor) -> Vec<(Tensor, Tensor, Tensor)> {
        let critics = self.critics.mlp();
        let rows = fixed.size()[0];
        let fixed_columns = fixed.size()[1];
        let pool = &self.workspaces;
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
            grad.fill((1.0 / count) as f32);
            let input_grad = by_hand::input_gradient(&net, fixed_columns, &mut ws);
            pool.give_back(ws);
            let scalar = |v: f64| Tensor::from(v as f32);
            (input_grad, scalar(q_sum / count), scalar(abs_sum / count))
        };
        compute_then_finish(self.threads, jobs, compute, |r| r)
    }

    /// The actor loss's weights from the configuration.
    pub fn actor_weights(&self) -> ActorWeights {
        let frames_dims = (2 * self.shapes.region_frames * self.shapes.trainable_dims.len()).max(1);
        ActorWeights {
            q: self.config.w_q,
            q_normalised: self.config.q_normalised,
            bc: if self.config.bc_per_frame {
                self.config.w_bc / frames_dims as f64
            } else {
                self.config.w_bc
            },
            smooth: self.config.w_smooth,
            orders: self.config.w_k,
        }
    }

    /// `θ⁻ ← τθ + (1−τ)θ⁻`, `φ_i⁻ ← τφ_i + (1−τ)φ_i⁻` (Algorithm 1, lines 31–32).
    pub fn soft_update_targets(&mut self) {
        soft_update(&self.actor_target_vs, &self.actor_vs, self.config.tau);
        soft_update(&self.critic_target_vs, &self.critic_vs, self.config.tau);
    }

    /// One iteration of the inner loop: a critic step, then on every `D`-th critic step the
    /// actor step and the soft target update, on the same batch.
    pub fn iterate(&mut self, batch: &Batch) -> IterationStats {
        let critic = self.critic_step(batch);
        let actor = if self
            .counters
            .critic_steps
            .is_multiple_of(u64::from(self.config.actor_delay))
        {
            let stats = self.actor_step(batch);
            self.soft_update_targets();
            Some(stats)
        } else {
            None
        };
        IterationStats { critic, actor }
    }

    /// The `G` iterations owed to one appended episode; `sample` draws each batch.
    pub fn train_on_episode<F>(&mut self, mut sample: F) -> Result<Vec<IterationStats>>
    where
        F: FnMut(&mut LearnerRng, usize) -> Result<Batch>,
    {
        let mut stats = Vec::with_capacity(self.config.critic_iterations_per_episode as usize);
        for _ in 0..self.config.critic_iterations_per_episode {
            let batch = sample(&mut self.rng, self.config.batch_size)?;
            stats.push(self.iterate(&batch));
        }
        self.counters.episodes += 1;
        Ok(stats)
    }

    /// The actor's chunk over `[0, 2n)` for one decision, at full action width: the
    /// reference with the residual added on the trainable dims. `reference` is `2n ×
    /// action_dim`.
    pub fn act(&self, z: &[f32], state: &[f32], reference: &[f32]) -> Result<Vec<f32>> {
        let s = &self.shapes;
        let span = s.span();
        let width = s.action_dim;
        for (what, actual, expected) in [
            ("act z", z.len(), s.z_dim),
            ("act state", state.len(), s.state_dim),
            ("act reference", reference.len(), span * width),
        ] {
            if actual != expected {
                return Err(LearnerError::Shape {
                    what: what.to_owned(),
                    expected,
                    actual,
                });
            }
        }
        let picked: Vec<f32> = reference
            .chunks_exact(width)
            .flat_map(|frame| s.trainable_dims.iter().map(move |&d| frame[d]))
            .collect();
        let a = s.trainable() as i64;
        let on = |t: Tensor| t.to_device(self.device);
        let chunk = tch::no_grad(|| {
            self.actor.forward(
                &on(Tensor::from_slice(z).reshape([1, -1])),
                &on(Tensor::from_slice(state).reshape([1, -1])),
                &on(Tensor::from_slice(&picked).reshape([1, span as i64, a])),
            )
        });
        let values = Vec::<f32>::try_from(chunk.to_device(Device::Cpu).reshape([-1]))?;
        let mut out = reference.to_vec();
        for (frame, corrected) in out
            .chunks_exact_mut(width)
            .zip(values.chunks_exact(s.trainable()))
        {
            for (&d, &v) in s.trainable_dims.iter().zip(corrected) {
                frame[d] = v;
            }
        }
        Ok(out)
    }
}

/// The committed frames the target critics take: the next decision's `ã` from the replay,
/// or, under the `no-truncation` ablation, the target actor's own smoothed `a[0,n)`.
pub(crate) fn target_committed(
    input: CommittedInput,
    next_committed: &Tensor,
    smoothed: &Tensor,
    n: i64,
) -> Tensor {
    match input {
        CommittedInput::Actor => smoothed.narrow(1, 0, n),
        CommittedInput::Replay | CommittedInput::None => next_committed.shallow_clone(),
    }
}

/// The CPU default of [`Learner::set_threads`]: the building thread's libtorch intra-op
/// thread count.
fn default_threads(device: Device) -> usize {
    match device {
        Device::Cpu => usize::try_from(tch::get_num_threads()).unwrap_or(1).max(1),
        _ => 1,
    }
}

/// How an actor step runs the actor's network, and what its backward needs.
enum ActorPass {
    /// Through autograd, on trainable views.
    Autograd(MemberMlp),
    /// By hand ([`by_hand`]): the network's output through tanh (the leaf the losses'
    /// autograd stops at) and the batch's row parts with their forward values.
    ByHand { tanh: Tensor, parts: Vec<RowPart> },
}

/// Batch rows per part when one network's by-hand pass is split by rows: a fixed count,
/// whatever the threads, so the arithmetic (and each bit of it) does not depend on them.
const ROW_PARTS: i64 = 2;

/// One part of a batch's rows through one network by hand: the network's views, the
/// part's input rows and the workspace holding its forward values.
struct RowPart {
    net: MemberMlp,
    x: Tensor,
    ws: by_hand::Workspace,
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

/// One critic's share of a critic step, movable to another thread.
struct CriticJob {
    net: MemberMlp,
    /// The critic's rows of each stacked variable in the optimiser, in `critic_slots` order.
    slices: Vec<AdamSlice>,
    x: Tensor,
    y: Tensor,
}

impl CriticJob {
    /// Forward and backward: the critic's gradients, and its loss and mean prediction.
    fn compute(self) -> (Vec<AdamSlice>, Vec<Tensor>, (Tensor, Tensor)) {
        let q = self.net.forward(&self.x);
        let loss = losses::critic_loss(&q.unsqueeze(0), &self.y);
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
}

impl ValueJob {
    /// `∂ mean(Q_i)/∂ valued`, `mean(Q_i)` and, if asked, `mean |Q_i|`.
    fn compute(self) -> (Tensor, Tensor, Tensor) {
        let varying = self.valued.set_requires_grad(true);
        let values = self.net.forward_split(&self.fixed, &varying);
        let q = values.mean(Kind::Float);
        let grad = Tensor::run_backward(&[&q], &[&varying], false, false)
            .into_iter()
            .next()
            .unwrap_or_else(|| varying.zeros_like());
        tch::no_grad(|| {
            let abs = if self.with_abs {
                values.detach().abs().mean(Kind::Float)
            } else {
                q.zeros_like()
            };
            (grad, q.detach(), abs)
        })
    }
}

/// How a stacked tensor's variable is updated in a step that runs member by member.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    /// Row by row, each right after its member's backward (the weight matrices).
    Rows(usize),
    /// Gradients staged row by row, then one update of the whole variable (the small
    /// vectors, whose per-row updates would cost more in calls than in arithmetic).
    Staged(usize),
}

impl Slot {
    /// Rows of at least this many values are updated as they come.
    const ROW_UPDATE_MIN: i64 = 1 << 14;

    fn index(self) -> usize {
        match self {
            Self::Rows(index) | Self::Staged(index) => index,
        }
    }
}

/// For each of `mlp`'s stacked tensors, its variable in `opt` and how it is updated.
fn optimiser_slots(opt: &Adam, mlp: &EnsembleMlp) -> Result<Vec<Slot>> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::config::CriticActions;
    use crate::learner::nets::weight_fingerprint;
    use crate::learner::test_support::{tiny_config, tiny_learner, tiny_shapes};

    fn fingerprints(l: &Learner) -> [f64; 4] {
        l.var_stores().map(weight_fingerprint)
    }

    #[test]
    fn the_seed_fixes_the_initial_weights_whatever_else_draws_from_libtorch() {
        let fingerprints = |l: &Learner| -> Vec<f64> {
            l.var_stores()
                .iter()
                .map(|vs| weight_fingerprint(vs))
                .collect()
        };
        let alone = fingerprints(
            &Learner::new(tiny_config(), tiny_shapes(), Device::Cpu).expect("learner"),
        );
        // Another thread keeps reseeding and drawing from libtorch's global generator
        // while learners are built.
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let noise = {
            let stop = std::sync::Arc::clone(&stop);
            std::thread::spawn(move || {
                let mut k = 0;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    tch::manual_seed(k);
                    let _ = Tensor::randn([64, 64], (Kind::Float, Device::Cpu));
                    k += 1;
                }
            })
        };
        for _ in 0..5 {
            let again = Learner::new(tiny_config(), tiny_shapes(), Device::Cpu).expect("learner");
            assert_eq!(fingerprints(&again), alone);
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        noise.join().expect("noise thread");
        let other = LearnerConfig {
            seed: tiny_config().seed + 1,
            ..tiny_config()
        };
        let other = Learner::new(other, tiny_shapes(), Device::Cpu).expect("learner");
        assert_ne!(fingerprints(&other), alone, "another seed, other weights");
    }

    #[test]
    fn critic_step_moves_only_the_critics_and_actor_step_only_the_actor() {
        let mut l = tiny_learner();
        let batch = Batch::synthetic(&tiny_shapes(), 8, l.rng_mut(), Device::Cpu);
        let before = fingerprints(&l);
        l.critic_step(&batch);
        let after = fingerprints(&l);
        assert_eq!(
            (after[0], after[1], after[3]),
            (before[0], before[1], before[3])
        );
        assert_ne!(after[2], before[2]);
        let before = after;
        l.actor_step(&batch);
        let after = fingerprints(&l);
        assert_ne!(after[0], before[0]);
        assert_eq!(
            (after[1], after[2], after[3]),
            (before[1], before[2], before[3])
        );
        // The critics get gradients again after the actor step.
        l.critic_step(&batch);
        assert_ne!(fingerprints(&l)[2], after[2]);
    }

    #[test]
    fn actor_and_targets_update_every_d_th_iteration() {
        let mut l = tiny_learner();
        let batch = Batch::synthetic(&tiny_shapes(), 8, l.rng_mut(), Device::Cpu);
        let mut target_changes = Vec::new();
        for i in 1..=10 {
            let before = fingerprints(&l);
            let stats = l.iterate(&batch);
            let after = fingerprints(&l);
            assert_eq!(stats.actor.is_some(), i % 5 == 0, "iteration {i}");
            if after[1] != before[1] || after[3] != before[3] {
                target_changes.push(i);
            }
        }
        assert_eq!(target_changes, [5, 10]);
        assert_eq!(l.counters().critic_steps, 10);
        assert_eq!(l.counters().actor_steps, 2);
    }

    #[test]
    fn train_on_episode_runs_g_iterations() {
        let mut l = tiny_learner();
        let shapes = tiny_shapes();
        let stats = l
            .train_on_episode(|rng, b| Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu)))
            .expect("training");
        assert_eq!(stats.len(), 5);
        assert_eq!(l.counters().episodes, 1);
        assert!(!l.ready_to_train(49) && l.ready_to_train(50));
    }

    fn fixed_batch(l: &mut Learner, reward: f32, done: f32) -> Batch {
        let mut batch = Batch::synthetic(&tiny_shapes(), 32, l.rng_mut(), Device::Cpu);
        batch.reward = Tensor::full([32, 1], f64::from(reward), (Kind::Float, Device::Cpu));
        batch.done = Tensor::full([32, 1], f64::from(done), (Kind::Float, Device::Cpu));
        batch
    }

    #[test]
    fn a_few_hundred_critic_steps_fit_a_constant_reward() {
        let config = LearnerConfig {
            critic_lr: 1e-3,
            ..tiny_config()
        };
        let mut l = Learner::new(config, tiny_shapes(), Device::Cpu).expect("learner");
        let batch = fixed_batch(&mut l, 0.7, 1.0);
        let first = l.critic_step(&batch);
        let mut last = first;
        for _ in 0..300 {
            last = l.critic_step(&batch);
        }
        assert!((last.q_mean - 0.7).abs() < 0.03, "{first:?} -> {last:?}");
        assert!(last.loss < 0.05 * first.loss, "{first:?} -> {last:?}");
    }

    #[test]
    fn bootstrapped_critics_reach_the_discounted_fixed_point() {
        // Q* = r / (1 − γ^{2n}) with γ = 0.5, n = 1: 0.5 / 0.75.
        let config = LearnerConfig {
            critic_lr: 1e-3,
            gamma: 0.5,
            tau: 0.05,
            actor_delay: 1,
            ..tiny_config()
        };
        let shapes = Shapes {
            region_frames: 1,
            ..tiny_shapes()
        };
        let mut l = Learner::new(config, shapes.clone(), Device::Cpu).expect("learner");
        let mut batch = Batch::synthetic(&shapes, 32, l.rng_mut(), Device::Cpu);
        batch.reward = Tensor::full([32, 1], 0.5, (Kind::Float, Device::Cpu));
        batch.done = Tensor::zeros([32, 1], (Kind::Float, Device::Cpu));
        let mut last = None;
        for _ in 0..400 {
            last = Some(l.iterate(&batch).critic);
        }
        let last = last.expect("ran");
        assert!((last.q_mean - 0.5 / 0.75).abs() < 0.05, "{last:?}");
    }

    fn grads_of(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
        crate::learner::nets::sorted_variables(vs)
            .into_iter()
            .map(|(name, t)| (name, t.grad().copy()))
            .collect()
    }

    /// The gradient Adam's first step saw, from its first moment: `m = (1 − β1)·g` after
    /// one step from zero.
    fn first_step_gradients(opt: &Adam) -> Vec<(String, Tensor)> {
        assert_eq!(opt.steps(), 1);
        opt.state()
            .into_iter()
            .filter_map(|(name, t)| {
                let var = name.strip_prefix("m.")?.to_owned();
                Some((var, t / 0.1))
            })
            .collect()
    }

    fn assert_close(got: &[(String, Tensor)], want: &[(String, Tensor)], what: &str) {
        assert_eq!(got.len(), want.len());
        for ((name, g), (_, w)) in got.iter().zip(want) {
            let scale = w.abs().max().double_value(&[]).max(1e-6);
            let diff = (g - w).abs().max().double_value(&[]);
            assert!(diff <= 2e-4 * scale, "{what} {name}: {diff} of {scale}");
        }
    }

    /// A learner whose LayerNorm gains and shifts are away from 1 and 0 and whose actor's
    /// residual is sizeable, so every part of the math shows in the gradients.
    fn perturbed_learner_with(config: LearnerConfig) -> (Learner, Batch) {
        perturbed_learner_on_rows(config, 8)
    }

    /// [`perturbed_learner_with`] and a batch of `rows` rows.
    fn perturbed_learner_on_rows(config: LearnerConfig, rows: usize) -> (Learner, Batch) {
        // 128 units: the 128 × 128 weight rows are updated row by row as each member's
        // backward ends, the smaller tensors staged (see `Slot`); both paths are checked.
        let config = LearnerConfig {
            hidden_width: 128,
            ..config
        };
        assert_eq!(128 * 128, Slot::ROW_UPDATE_MIN);
        let mut l = Learner::new(config, tiny_shapes(), Device::Cpu).expect("learner");
        // From a stream of this test's own (libtorch's global generator is shared with
        // the tests running alongside), in name order: the same draws land on the same
        // variables in every learner.
        let mut rng = LearnerRng::from_seed(7);
        tch::no_grad(|| {
            for vs in l.var_stores() {
                for (name, mut t) in crate::learner::nets::sorted_variables(vs) {
                    if name.contains("norm") {
                        let mut values = vec![0f32; t.numel()];
                        rng.fill_normal(&mut values);
                        let noise = Tensor::from_slice(&values).reshape(t.size());
                        t.copy_(&(noise * 0.5 + 0.5));
                    } else if name.starts_with("actor.out") {
                        t *= 300.0;
                    }
                }
            }
        });
        let batch = Batch::synthetic(&tiny_shapes(), rows, l.rng_mut(), Device::Cpu);
        (l, batch)
    }

    /// Each way of computing the critics' and the actor's passes, and the rows of the
    /// batch it is checked on: by hand, on an even batch and on an odd one (the actor's
    /// rows split in unequal parts), and through autograd (as on a GPU).
    const PASSES: [(MemberPass, usize); 3] = [
        (MemberPass::ByHand, 8),
        (MemberPass::ByHand, 7),
        (MemberPass::Autograd, 8),
    ];

    #[test]
    fn critic_step_gradients_equal_autograd_through_the_batched_ensemble() {
        critic_step_matches_autograd(tiny_config());
    }

    /// The ablations of what the critics see of `[0, n)`: each step still equals its
    /// literal form, and each changes the steps.
    #[test]
    fn the_committed_input_ablations_keep_the_steps_exact_and_change_them() {
        for committed_input in [CommittedInput::None, CommittedInput::Actor] {
            let config = LearnerConfig {
                committed_input,
                ..tiny_config()
            };
            critic_step_matches_autograd(config.clone());
            actor_step_matches_autograd(config.clone());
            let (mut with, batch) = perturbed_learner_with(config.clone());
            let (mut without, _) = perturbed_learner_with(tiny_config());
            let (a, b) = (with.critic_step(&batch), without.critic_step(&batch));
            assert!((a.loss - b.loss).abs() > 1e-6, "{committed_input:?}");
            let (a, b) = (with.actor_step(&batch), without.actor_step(&batch));
            assert!((a.q - b.q).abs() > 1e-6, "{committed_input:?}");
        }
        // Without the committed frames the critics' first layer is n·A columns narrower.
        let shapes = tiny_shapes();
        let none = LearnerConfig {
            committed_input: CommittedInput::None,
            ..tiny_config()
        };
        let l = Learner::new(none.clone(), shapes.clone(), Device::Cpu).expect("learner");
        let first = l.critics().mlp().stacked()[0].size();
        assert_eq!(
            first[1] as usize,
            shapes.critic_input() - shapes.region_frames * shapes.trainable()
        );
        assert_eq!(none.critic_input(&shapes), first[1] as usize);
    }

    /// Action frames as offsets from the reference in units of the bound: both steps equal
    /// their literal form, alone and with `no-truncation`, and the input is what it says.
    #[test]
    fn offset_critic_actions_keep_the_steps_exact_and_measure_from_the_reference() {
        for committed_input in [CommittedInput::Replay, CommittedInput::Actor] {
            let config = LearnerConfig {
                critic_actions: CriticActions::Offset,
                committed_input,
                ..tiny_config()
            };
            critic_step_matches_autograd(config.clone());
            actor_step_matches_autograd(config);
        }
        let offset = LearnerConfig {
            critic_actions: CriticActions::Offset,
            ..tiny_config()
        };
        let (mut with, batch) = perturbed_learner_with(offset);
        let (mut without, _) = perturbed_learner_with(tiny_config());
        let n = with.shapes.region_frames as i64;
        let x = with.critics.input(batch.critic_args());
        let b = batch.size();
        let k = batch.z.size()[1] + batch.state.size()[1];
        let want = (Tensor::cat(&[&batch.committed, &batch.executed], 1) - &batch.reference)
            / with.config.correction_bound;
        assert!(max_diff(&x.narrow(1, k, 2 * n * 2), &want.reshape([b, -1])) < 1e-5);
        let (a, c) = (with.critic_step(&batch), without.critic_step(&batch));
        assert!((a.loss - c.loss).abs() > 1e-6, "{a:?} vs {c:?}");
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    /// Under `no-truncation`, the value gradient reaches the actor's committed frames;
    /// under the method it does not.
    #[test]
    fn only_no_truncation_lets_the_value_gradient_into_the_committed_frames() {
        let value_grad_on_committed = |committed_input| {
            let config = LearnerConfig {
                committed_input,
                ..tiny_config()
            };
            let (l, batch) = perturbed_learner_with(config);
            let n = l.shapes.region_frames as i64;
            let chunk = l
                .actor
                .forward(&batch.z, &batch.state, &batch.reference)
                .detach()
                .set_requires_grad(true);
            let q = losses::q_values(
                &l.critics,
                &batch.z,
                &batch.state,
                &batch.committed,
                &chunk,
                &batch.reference,
                n,
            )
            .mean(Kind::Float);
            let grad = Tensor::run_backward(&[&q], &[&chunk], false, false);
            grad[0].narrow(1, 0, n).abs().max().double_value(&[])
        };
        assert_eq!(value_grad_on_committed(CommittedInput::Replay), 0.0);
        assert!(value_grad_on_committed(CommittedInput::Actor) > 0.0);
    }

    /// Two equal perturbed learners and a batch of `rows` rows: the one to check, running
    /// its passes by `pass`, and the one to write the step out plainly with.
    fn fast_and_plain(
        config: LearnerConfig,
        pass: MemberPass,
        rows: usize,
    ) -> (Learner, Learner, Batch) {
        let (mut fast, batch) = perturbed_learner_on_rows(config.clone(), rows);
        fast.set_member_pass(pass);
        let (plain, _) = perturbed_learner_on_rows(config, rows);
        (fast, plain, batch)
    }

    fn critic_step_matches_autograd(config: LearnerConfig) {
        for (pass, rows) in PASSES {
            let (fast, plain, batch) = fast_and_plain(config.clone(), pass, rows);
            critic_step_matches_autograd_by(fast, plain, batch, pass, rows);
        }
    }

    fn critic_step_matches_autograd_by(
        mut fast: Learner,
        mut plain: Learner,
        batch: Batch,
        pass: MemberPass,
        rows: usize,
    ) {
        // The same step written the direct way: the whole ensemble batched, the target
        // subset gathered from every target critic's output, one backward of the summed
        // loss.
        let (subset, noise) = plain.draw_target_randomness(&batch);
        let n = plain.shapes.region_frames as i64;
        let y = tch::no_grad(|| {
            let chunk =
                plain
                    .actor_target
                    .forward(&batch.next_z, &batch.next_state, &batch.next_reference);
            let smoothed =
                losses::smoothed_target_action(&chunk, &batch.next_reference, &noise, 0.05);
            let committed = match plain.config.committed_input {
                CommittedInput::Actor => smoothed.narrow(1, 0, n),
                CommittedInput::Replay | CommittedInput::None => batch.next_committed.copy(),
            };
            let every = plain.critic_targets.forward(CriticArgs {
                z: &batch.next_z,
                state: &batch.next_state,
                committed: &committed,
                executed: &smoothed.narrow(1, n, n),
                reference: &batch.next_reference,
            });
            let q = every.index_select(0, &subset);
            losses::critic_target(&batch.reward, &batch.done, plain.span_discount(), &q)
        });
        plain.critic_opt.zero_grad();
        let q = plain.critics.forward(batch.critic_args());
        let loss = losses::critic_loss(&q, &y);
        loss.backward();
        let want = grads_of(&plain.critic_vs);

        let stats = fast.critic_step(&batch);
        assert_close(
            &first_step_gradients(&fast.critic_opt),
            &want,
            &format!("critic gradient, {pass:?} on {rows} rows"),
        );
        assert!((stats.loss - loss.double_value(&[])).abs() < 1e-4 * stats.loss.abs().max(1.0));
        let q_mean = q.mean(Kind::Float).double_value(&[]);
        assert!(
            (stats.q_mean - q_mean).abs() < 1e-5,
            "{stats:?} vs {q_mean}"
        );
        let y_mean = y.mean(Kind::Float).double_value(&[]);
        assert!(
            (stats.target_mean - y_mean).abs() < 1e-5,
            "{stats:?} vs {y_mean}"
        );
    }

    #[test]
    fn actor_step_gradients_equal_autograd_through_eq_5() {
        actor_step_matches_autograd(tiny_config());
    }

    #[test]
    fn actor_step_with_per_frame_bc_and_normalised_q_equals_autograd() {
        let config = LearnerConfig {
            bc_per_frame: true,
            q_normalised: true,
            w_q: 2.5,
            ..tiny_config()
        };
        actor_step_matches_autograd(config.clone());
        // Each option changes the step.
        let (mut with, batch) = perturbed_learner_with(config.clone());
        let (mut without, _) = perturbed_learner_with(tiny_config());
        let (a, b) = (with.actor_step(&batch), without.actor_step(&batch));
        assert!((a.loss - b.loss).abs() > 1e-6, "{a:?} vs {b:?}");
        let weights = with.actor_weights();
        let frames_dims = 2 * with.shapes.region_frames * with.shapes.trainable_dims.len();
        assert!((weights.bc * frames_dims as f64 - config.w_bc).abs() < 1e-12);
    }

    fn actor_step_matches_autograd(config: LearnerConfig) {
        for (pass, rows) in PASSES {
            let (fast, plain, batch) = fast_and_plain(config.clone(), pass, rows);
            actor_step_matches_autograd_by(fast, plain, batch, pass, rows);
        }
    }

    fn actor_step_matches_autograd_by(
        mut fast: Learner,
        mut plain: Learner,
        batch: Batch,
        pass: MemberPass,
        rows: usize,
    ) {
        // Eq. 5 the direct way: the batched actor and critics, critics frozen, one backward.
        plain.critic_vs.freeze();
        plain.actor_opt.zero_grad();
        let chunk = plain
            .actor
            .forward(&batch.z, &batch.state, &batch.reference);
        let n = plain.shapes.region_frames as i64;
        let loss = losses::actor_loss(&plain.critics, &batch, &chunk, n, plain.actor_weights());
        loss.total.backward();
        let want = grads_of(&plain.actor_vs);
        let critics_before = weight_fingerprint(&fast.critic_vs);

        let stats = fast.actor_step(&batch);
        assert_close(
            &first_step_gradients(&fast.actor_opt),
            &want,
            &format!("actor gradient, {pass:?} on {rows} rows"),
        );
        for (got, want) in [
            (stats.loss, loss.total.double_value(&[])),
            (stats.q, loss.q.double_value(&[])),
            (stats.bc, loss.bc.double_value(&[])),
            (stats.smooth, loss.smooth.double_value(&[])),
        ] {
            assert!((got - want).abs() < 1e-5 * want.abs().max(1.0), "{stats:?}");
        }
        // The critics and their optimiser are untouched by the actor step.
        assert_eq!(weight_fingerprint(&fast.critic_vs), critics_before);
        assert_eq!(fast.critic_opt.steps(), 0);
    }

    /// Every value of every network, in a fixed order.
    fn values(l: &Learner) -> Vec<Vec<f32>> {
        l.var_stores()
            .iter()
            .flat_map(|vs| crate::learner::nets::sorted_variables(vs))
            .map(|(_, t)| Vec::<f32>::try_from(t.reshape([-1])).expect("floats"))
            .collect()
    }

    #[test]
    fn the_same_seed_gives_bitwise_the_same_training() {
        let run = || {
            let mut l = tiny_learner();
            let shapes = tiny_shapes();
            for _ in 0..2 {
                l.train_on_episode(|rng, b| Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu)))
                    .expect("training");
            }
            assert_eq!(l.counters().actor_steps, 2);
            values(&l)
        };
        let first = run();
        assert_eq!(first, run(), "same seed, same weights to the bit");
        assert_ne!(first, values(&tiny_learner()), "training moved the weights");
    }

    #[test]
    fn splitting_the_critics_over_threads_changes_no_bit() {
        // One intra-op thread on this thread, as on every split-off one, so the only
        // difference between the runs is which thread computes which critic (the count
        // is read first: libtorch would otherwise replace it at the thread's first
        // parallel operation).
        let _ = tch::get_num_threads();
        tch::set_num_threads(1);
        let run = |threads: usize| {
            let config = LearnerConfig {
                q_normalised: true,
                ..tiny_config()
            };
            let mut l = Learner::new(config, tiny_shapes(), Device::Cpu).expect("learner");
            l.set_threads(threads);
            assert_eq!(l.threads(), threads);
            let shapes = tiny_shapes();
            let mut stats = Vec::new();
            for _ in 0..2 {
                stats.extend(
                    l.train_on_episode(|rng, b| Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu)))
                        .expect("training"),
                );
            }
            assert_eq!(l.counters().actor_steps, 2);
            (values(&l), stats)
        };
        let alone = run(1);
        for threads in [2, 3, 5, 8] {
            assert_eq!(run(threads), alone, "{threads} threads");
        }
        assert_ne!(
            alone.0,
            values(&tiny_learner()),
            "training moved the weights"
        );
    }

    #[test]
    fn act_corrects_only_the_trainable_dims_within_the_bound() {
        let l = tiny_learner();
        let reference: Vec<f32> = (0..16).map(|i| i as f32 * 0.1).collect();
        let chunk = l
            .act(&[0.1, 0.2, 0.3], &[1.0, -1.0], &reference)
            .expect("act");
        for (i, (a, r)) in chunk.iter().zip(&reference).enumerate() {
            if [0, 2].contains(&(i % 4)) {
                assert!((a - r).abs() <= 0.05 + 1e-6, "dim {i}");
            } else {
                assert_eq!(a, r, "dim {i} is not trainable");
            }
        }
        assert!(l.act(&[0.0], &[1.0, -1.0], &reference).is_err());
    }
}
