//! The learner: actor, critic ensemble, their targets and optimisers, and the update
//! schedule of Algorithm 1 (process 2). Each step is the rule's ([`super::rule`]) with the
//! networks evaluated by the learner's [`Backend`].

use super::backend::adam::Adam;
use super::backend::{Backend, Slot, Trained, optimiser_slots};
use super::batch::Batch;
use super::config::{Shapes, UpdateUnit, ValidConfig};
use super::error::{LearnerError, Result};
use super::nets::{Actor, CriticArgs, CriticEnsemble, soft_update};
use super::rng::LearnerRng;
use super::rule::{self, ActorWeights, GatheredValue, Rule, ValueTerm};
use super::seeds::LEARNER_STREAM;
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
    config: ValidConfig,
    shapes: Shapes,
    device: Device,
    /// The rule's constants, from `config` and `shapes`.
    rule: Rule,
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
    /// For each of the actor's and the critics' stacked tensors ([`super::nets::EnsembleMlp::stacked`]
    /// order), its variable in the optimiser and how it is updated.
    actor_slots: Vec<Slot>,
    critic_slots: Vec<Slot>,
    pub(crate) rng: LearnerRng,
    pub(crate) counters: Counters,
    /// How the networks are computed: the executor and the threads.
    backend: Backend,
}

impl Learner {
    /// Fresh networks for `shapes` on `device`, targets equal to them, seeded by
    /// `config.seed`.
    pub fn new(config: ValidConfig, shapes: Shapes, device: Device) -> Result<Self> {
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
        let rng = LearnerRng::from_seed(config.seed ^ LEARNER_STREAM);
        Ok(Self {
            rule: Rule::new(&config, &shapes),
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
            backend: Backend::new(device),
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
        self.backend.set_threads(threads);
    }

    /// The threads the critics' work is split over.
    pub fn threads(&self) -> usize {
        self.backend.threads()
    }

    /// How the steps compute the networks (tests compare the executors).
    #[cfg(test)]
    pub(crate) fn backend_mut(&mut self) -> &mut Backend {
        &mut self.backend
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &ValidConfig {
        &self.config
    }

    /// The rule's constants.
    pub fn rule(&self) -> &Rule {
        &self.rule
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
        self.rule.span_discount
    }

    /// Whether the replay holds enough episodes to start training (the base-only seed).
    pub fn ready_to_train(&self, complete_episodes: u64) -> bool {
        complete_episodes >= u64::from(self.config.seed_episodes)
    }

    /// The rule's TD target `y [B, 1]` for `batch` ([`rule::td_target`]), with an
    /// explicit critic subset (int64 indices) and clipped noise `[B, 2n, A]`. No gradient
    /// flows through it, and no autograd graph is built: the target networks run under
    /// `no_grad` (by hand on the CPU), the subset through views of the stacked target
    /// weights.
    pub fn td_target(&self, batch: &Batch, subset: &Tensor, clipped_noise: &Tensor) -> Tensor {
        tch::no_grad(|| {
            rule::td_target(
                batch,
                &self.rule,
                clipped_noise,
                || {
                    self.backend.target_chunk(
                        &self.actor_target,
                        &batch.next_z,
                        &batch.next_state,
                        &batch.next_reference,
                    )
                },
                |args| {
                    self.backend
                        .target_values(&self.critic_targets, subset, args)
                },
            )
        })
    }

    /// Draws this batch's subset `M` (one subset per batch, as REDQ does) and clipped noise.
    pub fn draw_target_randomness(&mut self, batch: &Batch) -> (Tensor, Tensor) {
        let members = self.rng.subset(self.rule.critics, self.rule.subset);
        let members: Vec<i64> = members.into_iter().map(|m| m as i64).collect();
        let subset = Tensor::from_slice(&members).to_device(self.device);
        let dims = [
            batch.size(),
            self.shapes.span() as i64,
            self.shapes.trainable() as i64,
        ];
        let noise = rule::clipped_noise(
            &mut self.rng,
            &dims,
            self.rule.target_noise_std,
            self.rule.target_noise_clip,
            self.device,
        );
        (subset, noise)
    }

    /// One gradient step of every critic towards the TD target (Algorithm 1, lines 24–28):
    /// draw `M` and `ε`, build `y` ([`rule::td_target`]), and take one Adam step of each
    /// critic on its term of [`rule::critic_loss`] (the backend runs them member by
    /// member, split over [`Learner::threads`]).
    pub fn critic_step(&mut self, batch: &Batch) -> CriticStats {
        let _threads = self.backend.step_threads();
        let (subset, noise) = self.draw_target_randomness(batch);
        let y = self.td_target(batch, &subset, &noise);
        let target_mean = y.mean(Kind::Float).double_value(&[]);
        let x = self.critics.input(batch.critic_args());
        let (x, y) = match self.margin_rows(batch, &y) {
            Some((x_margin, y_margin)) => (
                Tensor::cat(&[x, x_margin], 0),
                Tensor::cat(&[y, y_margin], 0),
            ),
            None => (x, y),
        };
        let step = self.critic_opt.begin_step();
        let critics = Trained {
            mlp: self.critics.mlp(),
            opt: &self.critic_opt,
            slots: &self.critic_slots,
        };
        let (loss, q_sum) = self.backend.fit_critics(critics, &step, &x, &y);
        self.counters.critic_steps += 1;
        CriticStats {
            loss,
            q_mean: q_sum / self.critics.members() as f64,
            target_mean,
        }
    }

    /// The intervention margin's critic inputs and targets for `batch`'s intervened rows
    /// ([`rule::margin_targets`]), the actor's own execution frames valued beside the
    /// operator's; `None` when the margin is off or no row was intervened.
    fn margin_rows(&self, batch: &Batch, y: &Tensor) -> Option<(Tensor, Tensor)> {
        if self.rule.margin == 0.0 {
            return None;
        }
        let rows = batch.intervened.view([-1]).gt(0.5).nonzero().view([-1]);
        if rows.numel() == 0 {
            return None;
        }
        let pick = |t: &Tensor| t.index_select(0, &rows);
        let (z, state, reference) = (pick(&batch.z), pick(&batch.state), pick(&batch.reference));
        let (committed, operator) = (pick(&batch.committed), pick(&batch.executed));
        let n = self.rule.n;
        let actor = tch::no_grad(|| {
            self.backend
                .target_chunk(&self.actor, &z, &state, &reference)
                .narrow(1, n, n)
        });
        let targets = rule::margin_targets(
            &pick(y),
            &actor,
            &operator,
            self.rule.margin,
            self.rule.bound,
        );
        let x = self.critics.input(CriticArgs {
            z: &z,
            state: &state,
            committed: &committed,
            executed: &actor,
            reference: &reference,
        });
        Some((x, targets))
    }

    /// One gradient step of the actor on Eq. 5 (Algorithm 1, line 30) with the
    /// configuration's weights: [`Learner::actor_step_with`] of [`Rule::actor`].
    pub fn actor_step(&mut self, batch: &Batch) -> ActorStats {
        let weights = self.rule.actor;
        self.actor_step_with(batch, &weights)
    }

    /// One gradient step of the actor on [`rule::actor_loss`] with `weights`: the chunk
    /// `a = π_θ(z, s, ā)`, the value term of the frozen critics ([`Learner::value_term`]),
    /// the loss, and one Adam step of the actor on its gradient.
    pub fn actor_step_with(&mut self, batch: &Batch, weights: &ActorWeights) -> ActorStats {
        let _threads = self.backend.step_threads();
        let n = self.rule.n;
        let pass = self.backend.actor_forward(&self.actor, batch);
        let value = self.value_term(batch, &pass.chunk, weights.q_normalised);
        let loss = rule::actor_loss(batch, &pass.chunk, value, n, weights);
        let step = self.actor_opt.begin_step();
        let actor = Trained {
            mlp: self.actor.mlp(),
            opt: &self.actor_opt,
            slots: &self.actor_slots,
        };
        self.backend.actor_backward(pass, &loss.total, actor, &step);
        self.counters.actor_steps += 1;
        loss.stats(weights)
    }

    /// The value term of Eq. 5 for the actor's `chunk`, gathered critic by critic by the
    /// backend: the critics stay fixed (views of their weights that take no gradient), and
    /// `−Q` being the mean of one term per critic, its gradient with respect to the valued
    /// frames is summed over critics in member order (split over [`Learner::threads`]),
    /// each critic's forward and backward while its activations are in cache; only the
    /// valued columns of the critics' first layer get an input gradient. With the
    /// truncation the valued frames are `a[n,2n)`; under the `no-truncation` ablation
    /// ([`CommittedInput::ActorUntruncated`](super::CommittedInput::ActorUntruncated)) the whole `a[0,2n)`
    /// ([`rule::first_valued_frame`]). `with_abs`: also measure `mean |Q|`.
    fn value_term(&self, batch: &Batch, chunk: &Tensor, with_abs: bool) -> ValueTerm {
        let n = self.rule.n;
        let first = rule::first_valued_frame(self.critics.committed_input(), n);
        // The actor's frames the critics value, and the input columns before them.
        let (frames, fixed) = if first == 0 {
            (
                chunk.shallow_clone(),
                Tensor::cat(&[&batch.z, &batch.state], 1),
            )
        } else {
            (
                chunk.narrow(1, first, n),
                self.critics.leading_input(
                    &batch.z,
                    &batch.state,
                    &batch.committed,
                    &batch.reference,
                ),
            )
        };
        // As the critics take them; an affine map of the frames, so the value gradient
        // gathered for them enters the actor's backward through it.
        let valued = self.critics.actions(&frames, &batch.reference, first);
        let members = self.critics.members();
        let beta = self.rule.actor.lower_bound;
        let results = self.backend.value_gradients(
            self.critics.mlp(),
            &fixed,
            &valued.detach(),
            (with_abs, beta > 0.0),
        );
        // Summed in member order, whatever thread computed each.
        let (gradient_sum, q_sum, abs_sum) = tch::no_grad(|| {
            let mut gradient_sum = valued.zeros_like();
            let mut q_sum = Tensor::zeros([], (Kind::Float, self.device));
            let mut abs_sum = Tensor::zeros([], (Kind::Float, self.device));
            if beta > 0.0 {
                // The guarded term: each member's per-sample gradients weighted by its
                // share of the lower bound's.
                let q: Vec<Tensor> = results
                    .iter()
                    .filter_map(|r| r.q.as_ref())
                    .map(Tensor::shallow_clone)
                    .collect();
                let values = Tensor::stack(&q, 0);
                let member_weights = rule::lower_bound_member_weights(&values, beta);
                let rows = [valued.size()[0]]
                    .into_iter()
                    .chain(std::iter::repeat_n(1, valued.dim() - 1))
                    .collect::<Vec<i64>>();
                for (i, r) in (0i64..).zip(&results) {
                    gradient_sum += &r.gradient * member_weights.get(i).view(rows.as_slice());
                }
                q_sum +=
                    rule::ensemble_lower_bound(&values, beta).mean(Kind::Float) * members as f64;
            } else {
                for r in &results {
                    gradient_sum += &r.gradient;
                    q_sum += &r.q_mean;
                }
            }
            if with_abs {
                for r in &results {
                    abs_sum += &r.abs_mean;
                }
            }
            (gradient_sum, q_sum, abs_sum)
        });
        ValueTerm::Gathered(GatheredValue {
            valued,
            gradient_sum,
            q_sum,
            abs_sum,
            members,
        })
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

    /// The critics' initial fit on the seed episodes: `critic_prefit_iterations` critic
    /// steps on batches drawn by `sample`, each followed by the soft target update (the
    /// actor has not moved, so its target stays where it is). Run once, before the first
    /// [`Learner::train_on_episode`].
    pub fn prefit_critics<F>(&mut self, mut sample: F) -> Result<()>
    where
        F: FnMut(&mut LearnerRng, usize) -> Result<Batch>,
    {
        for _ in 0..self.config.critic_prefit_iterations {
            let batch = sample(&mut self.rng, self.config.batch_size)?;
            self.critic_step(&batch);
            self.soft_update_targets();
        }
        Ok(())
    }

    /// Critic iterations an appended episode of `transitions` trainable transitions is
    /// owed: `G`, or `G × transitions` when `G` counts transitions.
    pub fn iterations_for(&self, transitions: usize) -> u64 {
        let g = u64::from(self.config.critic_iterations_per_episode);
        match self.config.critic_iterations_per {
            UpdateUnit::Episode => g,
            UpdateUnit::Transition => g.saturating_mul(transitions as u64),
        }
    }

    /// Algorithm 1's process 2 for one appended episode of `transitions` trainable
    /// transitions: [`Learner::iterations_for`] critic iterations, each on a batch drawn
    /// by `sample` (the actor and target updates every `D`-th, as [`Learner::iterate`]).
    pub fn train_on_episode<F>(
        &mut self,
        transitions: usize,
        mut sample: F,
    ) -> Result<Vec<IterationStats>>
    where
        F: FnMut(&mut LearnerRng, usize) -> Result<Batch>,
    {
        let iterations = self.iterations_for(transitions);
        let mut stats = Vec::with_capacity(usize::try_from(iterations).unwrap_or(0).min(1 << 16));
        for _ in 0..iterations {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::LearnerConfig;
    use crate::learner::backend::Executor;
    use crate::learner::config::{CommittedInput, CriticActions, MAX_PREFIT_ITERATIONS};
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
            &Learner::new(
                tiny_config().validate().expect("valid config"),
                tiny_shapes(),
                Device::Cpu,
            )
            .expect("learner"),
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
            let again = Learner::new(
                tiny_config().validate().expect("valid config"),
                tiny_shapes(),
                Device::Cpu,
            )
            .expect("learner");
            assert_eq!(fingerprints(&again), alone);
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        noise.join().expect("noise thread");
        let other = LearnerConfig {
            seed: tiny_config().seed + 1,
            ..tiny_config()
        };
        let other = Learner::new(
            other.validate().expect("valid config"),
            tiny_shapes(),
            Device::Cpu,
        )
        .expect("learner");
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
            .train_on_episode(4, |rng, b| {
                Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu))
            })
            .expect("training");
        assert_eq!(stats.len(), 5);
        assert_eq!(l.counters().episodes, 1);
        assert!(!l.ready_to_train(49) && l.ready_to_train(50));
    }

    #[test]
    fn the_initial_fit_steps_the_critics_and_their_targets_and_leaves_the_actor() {
        let config = LearnerConfig {
            critic_prefit_iterations: 7,
            ..tiny_config()
        }
        .validate()
        .expect("valid");
        let mut l = Learner::new(config, tiny_shapes(), Device::Cpu).expect("learner");
        let shapes = tiny_shapes();
        let flat = |vs: &nn::VarStore| {
            Tensor::cat(
                &vs.trainable_variables()
                    .iter()
                    .map(|t| t.flatten(0, -1))
                    .collect::<Vec<_>>(),
                0,
            )
        };
        let [actor, _, critics, critic_targets] = l.var_stores();
        let before = (flat(actor), flat(critics), flat(critic_targets));
        l.prefit_critics(|rng, b| Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu)))
            .expect("initial fit");
        assert_eq!(l.counters().critic_steps, 7);
        assert_eq!(l.counters().actor_steps, 0);
        let [actor, _, critics, critic_targets] = l.var_stores();
        assert!(flat(actor).equal(&before.0), "the actor moved");
        assert!(!flat(critics).equal(&before.1), "the critics did not move");
        assert!(
            !flat(critic_targets).equal(&before.2),
            "the critic targets did not follow"
        );
        assert!(
            LearnerConfig {
                critic_prefit_iterations: MAX_PREFIT_ITERATIONS + 1,
                ..tiny_config()
            }
            .validate()
            .is_err()
        );
    }

    #[test]
    fn counted_per_transition_g_runs_for_each_appended_transition() {
        let config = LearnerConfig {
            critic_iterations_per: UpdateUnit::Transition,
            critic_iterations_per_episode: 2,
            actor_delay: 3,
            ..tiny_config()
        }
        .validate()
        .expect("valid");
        let mut l = Learner::new(config, tiny_shapes(), Device::Cpu).expect("learner");
        let shapes = tiny_shapes();
        let stats = l
            .train_on_episode(4, |rng, b| {
                Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu))
            })
            .expect("training");
        // 2 per transition × 4 transitions; the actor every 3rd iteration.
        assert_eq!(stats.len(), 8);
        assert_eq!(l.counters().critic_steps, 8);
        assert_eq!(l.counters().actor_steps, 2);
        assert_eq!(l.iterations_for(0), 0);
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
        let mut l = Learner::new(
            config.validate().expect("valid config"),
            tiny_shapes(),
            Device::Cpu,
        )
        .expect("learner");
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
        let mut l = Learner::new(
            config.validate().expect("valid config"),
            shapes.clone(),
            Device::Cpu,
        )
        .expect("learner");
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
        perturbed_learner_on(config, rows, Device::Cpu)
    }

    /// [`perturbed_learner_on_rows`] on `device`: the same weights and the same batch on
    /// any device, as every draw is made on the CPU from seeded streams.
    fn perturbed_learner_on(
        config: LearnerConfig,
        rows: usize,
        device: Device,
    ) -> (Learner, Batch) {
        // 128 units: the 128 × 128 weight rows are updated row by row as each member's
        // backward ends, the smaller tensors staged (see `Slot`); both paths are checked.
        let config = LearnerConfig {
            hidden_width: 128,
            ..config
        };
        assert_eq!(128 * 128, Slot::ROW_UPDATE_MIN);
        let mut l = Learner::new(
            config.validate().expect("valid config"),
            tiny_shapes(),
            device,
        )
        .expect("learner");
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
                        t.copy_(&(noise * 0.5 + 0.5).to_device(device));
                    } else if name.starts_with("actor.out") {
                        t *= 300.0;
                    }
                }
            }
        });
        let batch = Batch::synthetic(&tiny_shapes(), rows, l.rng_mut(), device);
        (l, batch)
    }

    /// `--device cuda` runs the same rule: from the same weights, one critic step and then
    /// one actor step on a CUDA learner (libtorch's operations and autograd) see the CPU
    /// learner's gradients (its by-hand passes) on the same batch, and report the same
    /// losses. It needs a CUDA device: `cargo xtask test` runs it where one is present and
    /// reports its step as skipped elsewhere.
    #[test]
    #[ignore = "needs a CUDA device; cargo xtask test runs it where one is present"]
    fn the_cuda_steps_equal_the_cpu_steps_where_a_gpu_is_present() {
        assert!(
            tch::Cuda::is_available(),
            "libtorch sees no CUDA device: the CUDA steps cannot be checked here"
        );
        let (mut cpu, cpu_batch) = perturbed_learner_on(tiny_config(), 8, Device::Cpu);
        let (mut gpu, gpu_batch) = perturbed_learner_on(tiny_config(), 8, Device::Cuda(0));
        assert_eq!(cpu.backend_mut().executor(), Executor::ByHand);
        assert_eq!(gpu.backend_mut().executor(), Executor::Autograd);
        let on_cpu = |opt: &Adam| -> Vec<(String, Tensor)> {
            first_step_gradients(opt)
                .into_iter()
                .map(|(name, t)| (name, t.to_device(Device::Cpu)))
                .collect()
        };
        let close = |a: f64, b: f64, what: &str| {
            assert!(
                (a - b).abs() <= 1e-4 * a.abs().max(1.0),
                "{what}: cpu {a}, cuda {b}"
            );
        };
        let (c, g) = (cpu.critic_step(&cpu_batch), gpu.critic_step(&gpu_batch));
        assert_close(
            &on_cpu(&gpu.critic_opt),
            &on_cpu(&cpu.critic_opt),
            "critic gradient on cuda",
        );
        close(c.loss, g.loss, "critic loss");
        close(c.target_mean, g.target_mean, "target mean");
        let (c, g) = (cpu.actor_step(&cpu_batch), gpu.actor_step(&gpu_batch));
        assert_close(
            &on_cpu(&gpu.actor_opt),
            &on_cpu(&cpu.actor_opt),
            "actor gradient on cuda",
        );
        for (a, b, what) in [
            (c.loss, g.loss, "actor loss"),
            (c.q, g.q, "value term"),
            (c.bc, g.bc, "bc term"),
        ] {
            close(a, b, what);
        }
    }

    /// Each way of computing the critics' and the actor's passes, and the rows of the
    /// batch it is checked on: by hand, on an even batch and on an odd one (the actor's
    /// rows split in unequal parts), and through autograd (as on a GPU).
    const PASSES: [(Executor, usize); 3] = [
        (Executor::ByHand, 8),
        (Executor::ByHand, 7),
        (Executor::Autograd, 8),
    ];

    #[test]
    fn critic_step_gradients_equal_autograd_through_the_batched_ensemble() {
        critic_step_matches_autograd(tiny_config());
    }

    /// The ablations of what the critics see of `[0, n)`: each step still equals its
    /// literal form, and each changes the steps.
    #[test]
    fn the_committed_input_ablations_keep_the_steps_exact_and_change_them() {
        for committed_input in [CommittedInput::Omitted, CommittedInput::ActorUntruncated] {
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
            committed_input: CommittedInput::Omitted,
            ..tiny_config()
        };
        let l = Learner::new(
            none.clone().validate().expect("valid config"),
            shapes.clone(),
            Device::Cpu,
        )
        .expect("learner");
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
        for committed_input in [CommittedInput::Recorded, CommittedInput::ActorUntruncated] {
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
            let q = rule::q_values(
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
        assert_eq!(value_grad_on_committed(CommittedInput::Recorded), 0.0);
        assert!(value_grad_on_committed(CommittedInput::ActorUntruncated) > 0.0);
    }

    /// Two equal perturbed learners and a batch of `rows` rows: the one to check, running
    /// its passes by `pass`, and the one to write the step out plainly with.
    fn fast_and_plain(
        config: LearnerConfig,
        pass: Executor,
        rows: usize,
    ) -> (Learner, Learner, Batch) {
        let (mut fast, batch) = perturbed_learner_on_rows(config.clone(), rows);
        fast.backend_mut().set_executor(pass);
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
        pass: Executor,
        rows: usize,
    ) {
        // The rule through autograd: the whole ensemble batched, the target subset
        // gathered from every target critic's output, one backward of the summed loss.
        let (subset, noise) = plain.draw_target_randomness(&batch);
        let y = tch::no_grad(|| {
            rule::td_target(
                &batch,
                plain.rule(),
                &noise,
                || {
                    plain.actor_target.forward(
                        &batch.next_z,
                        &batch.next_state,
                        &batch.next_reference,
                    )
                },
                |args| plain.critic_targets.forward(args).index_select(0, &subset),
            )
        });
        plain.critic_opt.zero_grad();
        let q = plain.critics.forward(batch.critic_args());
        let loss = rule::critic_loss(&q, &y);
        let stats = critic_step_is_the_gradient_of(
            &mut fast,
            &plain,
            &batch,
            &loss,
            &format!("critic gradient, {pass:?} on {rows} rows"),
        );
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

    /// `fast`'s critic step on `batch`, held to `plain`'s autograd of `loss` (its critics'
    /// gradients zeroed before `loss` was built): the gradient the step's Adam saw, and the
    /// loss it reports. Returns the step's statistics.
    fn critic_step_is_the_gradient_of(
        fast: &mut Learner,
        plain: &Learner,
        batch: &Batch,
        loss: &Tensor,
        what: &str,
    ) -> CriticStats {
        loss.backward();
        let want = grads_of(&plain.critic_vs);
        let stats = fast.critic_step(batch);
        assert_close(&first_step_gradients(&fast.critic_opt), &want, what);
        assert!((stats.loss - loss.double_value(&[])).abs() < 1e-4 * stats.loss.abs().max(1.0));
        stats
    }

    /// The intervention margin: each intervened row adds a row for the actor's own
    /// frames valued at the margin's target, and every executor's step is that loss's
    /// gradient through autograd. A batch with no intervened row steps as without it.
    #[test]
    fn the_intervention_margin_adds_the_actors_rows_and_keeps_the_steps_exact() {
        let config = LearnerConfig {
            intervention_margin: 0.8,
            ..tiny_config()
        };
        for (pass, rows) in PASSES {
            let (mut fast, mut plain, mut batch) = fast_and_plain(config.clone(), pass, rows);
            let marks: Vec<f32> = (0..rows).map(|r| f32::from(u8::from(r % 3 == 0))).collect();
            batch.intervened = Tensor::from_slice(&marks).view([rows as i64, 1]);
            let (subset, noise) = plain.draw_target_randomness(&batch);
            let y = plain.td_target(&batch, &subset, &noise);
            let picked =
                Tensor::from_slice(&(0..rows as i64).filter(|r| r % 3 == 0).collect::<Vec<_>>());
            let pick = |t: &Tensor| t.index_select(0, &picked);
            let (z, state, committed, reference) = (
                pick(&batch.z),
                pick(&batch.state),
                pick(&batch.committed),
                pick(&batch.reference),
            );
            let n = plain.rule().n;
            let actor =
                tch::no_grad(|| plain.actor.forward(&z, &state, &reference).narrow(1, n, n));
            let y_margin =
                rule::margin_targets(&pick(&y), &actor, &pick(&batch.executed), 0.8, 0.05);
            plain.critic_opt.zero_grad();
            let q = plain.critics.forward(batch.critic_args());
            let q_margin = plain.critics.forward(CriticArgs {
                z: &z,
                state: &state,
                committed: &committed,
                executed: &actor,
                reference: &reference,
            });
            let loss = rule::critic_loss(
                &Tensor::cat(&[q, q_margin], 1),
                &Tensor::cat(&[&y, &y_margin], 0),
            );
            critic_step_is_the_gradient_of(
                &mut fast,
                &plain,
                &batch,
                &loss,
                &format!("critic gradient with the margin, {pass:?} on {rows} rows"),
            );
            // The margin's targets sit below the operator's wherever the actor differs.
            assert!((&pick(&y) - &y_margin).min().double_value(&[]) > 0.0);
        }
        // No intervened row: the margin adds nothing.
        let (mut with, mut batch) = perturbed_learner_with(config);
        let (mut without, _) = perturbed_learner_with(tiny_config());
        batch.intervened = Tensor::zeros([batch.size(), 1], (Kind::Float, Device::Cpu));
        assert_eq!(with.critic_step(&batch), without.critic_step(&batch));
        batch.intervened = Tensor::ones([batch.size(), 1], (Kind::Float, Device::Cpu));
        assert_ne!(with.critic_step(&batch), without.critic_step(&batch));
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
        let weights = with.rule().actor;
        let frames_dims = 2 * with.shapes.region_frames * with.shapes.trainable_dims.len();
        assert!((weights.bc * frames_dims as f64 - config.w_bc).abs() < 1e-12);
    }

    #[test]
    fn actor_step_with_the_ensemble_lower_bound_equals_autograd() {
        let config = LearnerConfig {
            value_lower_bound: 1.5,
            w_q: 4.0,
            ..tiny_config()
        };
        actor_step_matches_autograd(config.clone());
        // The guard changes the step: the critics of a perturbed learner disagree.
        let (mut with, batch) = perturbed_learner_with(config);
        let (mut without, _) = perturbed_learner_with(LearnerConfig {
            w_q: 4.0,
            ..tiny_config()
        });
        let (a, b) = (with.actor_step(&batch), without.actor_step(&batch));
        assert!(
            a.q < b.q,
            "the lower bound is below the mean: {a:?} vs {b:?}"
        );
    }

    fn actor_step_matches_autograd(config: LearnerConfig) {
        for (pass, rows) in PASSES {
            let (fast, plain, batch) = fast_and_plain(config.clone(), pass, rows);
            let weights = fast.rule().actor;
            actor_step_matches_autograd_by(fast, plain, batch, &weights, pass, rows);
        }
    }

    /// The actor gradient of `fast`'s training step with `weights` and of the rule's
    /// [`rule::actor_loss`] with the same weights through autograd on `plain`.
    fn actor_step_matches_autograd_by(
        mut fast: Learner,
        mut plain: Learner,
        batch: Batch,
        weights: &ActorWeights,
        pass: Executor,
        rows: usize,
    ) -> Vec<(String, Tensor)> {
        // Eq. 5 through autograd: the batched actor and critics, critics frozen, one
        // backward.
        plain.critic_vs.freeze();
        plain.actor_opt.zero_grad();
        let chunk = plain
            .actor
            .forward(&batch.z, &batch.state, &batch.reference);
        let n = plain.rule().n;
        let value = ValueTerm::through_critics(&plain.critics, &batch, &chunk, n);
        let loss = rule::actor_loss(&batch, &chunk, value, n, weights);
        loss.total.backward();
        let want = grads_of(&plain.actor_vs);
        let critics_before = weight_fingerprint(&fast.critic_vs);

        let stats = fast.actor_step_with(&batch, weights);
        let got = first_step_gradients(&fast.actor_opt);
        assert_close(
            &got,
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
        got
    }

    /// The swap test: a loss weight changed through the rule's public [`ActorWeights`]
    /// changes the update training computes, on every executor, and the changed update is
    /// still the rule's.
    #[test]
    fn changing_a_loss_weight_in_the_rule_changes_the_training_update() {
        for (pass, rows) in PASSES {
            let (fast, plain, batch) = fast_and_plain(tiny_config(), pass, rows);
            let configured = fast.rule().actor;
            let as_configured =
                actor_step_matches_autograd_by(fast, plain, batch, &configured, pass, rows);
            for swapped in [
                ActorWeights {
                    bc: configured.bc * 3.0,
                    ..configured
                },
                ActorWeights {
                    smooth: 0.0,
                    ..configured
                },
                ActorWeights {
                    q: 0.0,
                    ..configured
                },
                ActorWeights {
                    smoothness_of: crate::learner::SmoothnessOf::Residual,
                    ..configured
                },
            ] {
                let (fast, plain, batch) = fast_and_plain(tiny_config(), pass, rows);
                let changed =
                    actor_step_matches_autograd_by(fast, plain, batch, &swapped, pass, rows);
                let moved = as_configured
                    .iter()
                    .zip(&changed)
                    .map(|((_, a), (_, b))| (a - b).abs().max().double_value(&[]))
                    .fold(0.0, f64::max);
                assert!(
                    moved > 1e-6,
                    "{pass:?}: {swapped:?} left the gradient as it was"
                );
            }
        }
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
                l.train_on_episode(4, |rng, b| {
                    Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu))
                })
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
            let mut l = Learner::new(
                config.validate().expect("valid config"),
                tiny_shapes(),
                Device::Cpu,
            )
            .expect("learner");
            l.set_threads(threads);
            assert_eq!(l.threads(), threads);
            let shapes = tiny_shapes();
            let mut stats = Vec::new();
            for _ in 0..2 {
                stats.extend(
                    l.train_on_episode(4, |rng, b| {
                        Ok(Batch::synthetic(&shapes, b, rng, Device::Cpu))
                    })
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
