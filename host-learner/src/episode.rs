//! One simulated episode with the current actor in the loop, and the transitions it yields.
//!
//! [`run_episode`] is the one seam between the learner and the simulator's loop: every
//! training, seed and evaluation episode goes through it, so moving from the reference
//! scheduler to the full stack (executor, CAN, motor nodes) is the one `use` line below.
//!
//! The actor enters the loop as a [`Residual`] ([`ActorResidual`]): per decision it reads
//! `z`, `s` and the base chunk `ā[0,2n)` and returns a bounded residual on the trainable
//! dims; the loop adds only `[n, 2n)` (the committed region `[0, n)` was issued by the
//! previous chunk). The residual also logs each decision's reference `ā`, which the episode
//! record does not keep (its chunks are the corrected ones) and the transitions need.
//!
//! Transitions come from the record's [`protocol::ExecReport`]s, i.e. what the controller
//! issued, never from the chunks the host sent; windows reported late, as a fallback or
//! rejected are marked excluded by the [`TransitionBuilder`].

use crate::learner::config::{InterventionChoice, LearnerConfig};
use crate::learner::nets::{Actor, sorted_variables};
use crate::learner::{
    Decision, LearnerError, LearnerRng, Result, Shapes, Transition, TransitionBuilder, WindowReport,
};
use hil_sim::base_policy::TOKEN_DIMS;
use hil_sim::layout::{Action, BUDGET, TRAINABLE, TRAINABLE_DIMS};
use hil_sim::operator::{InterventionMode, Operator};
use hil_sim::reference_loop::{DecisionContext, EpisodeRecord, ExecutionMode};
use hil_sim::residual::{Residual, ResidualChunk};
use hil_sim::tasks::{TaskConfig, TaskKind};
use protocol::{Outcome, S1ExecReport};
use std::cell::RefCell;
use std::rc::Rc;
use tch::{Device, Tensor, nn};

// The loop every episode runs in: the full stack (firmware-core executor, CAN frames, motor
// nodes, plant), so the learner trains on the timing it is deployed with.
// `hil_sim::reference_loop::ReferenceLoop` has the same builder API and record.
use hil_sim::sim_loop::SimLoop as EpisodeLoop;

/// The S1 shapes the learner runs on in the simulator (`z` is the RL token).
pub fn sim_shapes() -> Shapes {
    Shapes::s1(TOKEN_DIMS)
}

/// Runs one asynchronous episode of `config` from `seed`; `residual` is the actor in the
/// loop (none: the base policy alone, as at the paper's zero evaluation point).
pub fn run_episode(
    config: TaskConfig,
    seed: u64,
    residual: Option<Box<dyn Residual>>,
    operator: Option<Operator>,
) -> EpisodeRecord {
    let mut episode = EpisodeLoop::new(config, seed, ExecutionMode::Asynchronous);
    if let Some(r) = residual {
        episode = episode.with_residual(r);
    }
    if let Some(op) = operator {
        episode = episode.with_operator(op);
    }
    episode.run()
}

/// The intervention mode `choice` gives on `task` (`None`: no operator).
pub fn intervention_mode(choice: InterventionChoice, task: TaskKind) -> Option<InterventionMode> {
    match choice {
        InterventionChoice::Auto => Some(match task {
            TaskKind::Toss => InterventionMode::Residual,
            TaskKind::PenCap | TaskKind::BoxOpen => InterventionMode::Absolute,
        }),
        InterventionChoice::Residual => Some(InterventionMode::Residual),
        InterventionChoice::Absolute => Some(InterventionMode::Absolute),
        InterventionChoice::None => None,
    }
}

/// The actor's weights as plain values, so they can cross threads and be loaded into the
/// rollout's own copy of the network.
#[derive(Debug, Clone, PartialEq)]
pub struct ActorSnapshot {
    /// Actor steps the weights have seen (0: the initial actor).
    pub actor_steps: u64,
    vars: Vec<(String, Vec<i64>, Vec<f32>)>,
}

impl ActorSnapshot {
    /// Copies the online actor of `vs` (the learner's first var store).
    pub fn of(vs: &nn::VarStore, actor_steps: u64) -> Result<Self> {
        let mut vars = Vec::new();
        for (name, t) in sorted_variables(vs) {
            let t = t.to_device(Device::Cpu).detach();
            let values = Vec::<f32>::try_from(t.reshape([-1]))?;
            vars.push((name, t.size(), values));
        }
        Ok(Self { actor_steps, vars })
    }
}

/// The rollout's copy of the actor, on the CPU (one decision at a time).
#[derive(Debug)]
pub struct PolicyNet {
    vs: nn::VarStore,
    actor: Actor,
    actor_steps: u64,
}

impl PolicyNet {
    /// A network of the learner's architecture; load weights with [`PolicyNet::load`].
    pub fn new(shapes: &Shapes, config: &LearnerConfig) -> Self {
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = Actor::new(&(vs.root() / "actor"), shapes, config);
        Self {
            vs,
            actor,
            actor_steps: 0,
        }
    }

    /// Actor steps of the loaded weights.
    pub fn actor_steps(&self) -> u64 {
        self.actor_steps
    }

    /// Copies `snapshot`'s weights in; every variable must match by name and shape.
    pub fn load(&mut self, snapshot: &ActorSnapshot) -> Result<()> {
        let mut vars = self.vs.variables();
        if vars.len() != snapshot.vars.len() {
            return Err(LearnerError::Shape {
                what: "actor snapshot variables".to_owned(),
                expected: vars.len(),
                actual: snapshot.vars.len(),
            });
        }
        tch::no_grad(|| -> Result<()> {
            for (name, size, values) in &snapshot.vars {
                let t = vars.get_mut(name).ok_or_else(|| {
                    LearnerError::Record(format!("actor snapshot has unknown variable {name}"))
                })?;
                if t.size() != *size {
                    return Err(LearnerError::Shape {
                        what: format!("actor variable {name}"),
                        expected: t.numel(),
                        actual: values.len(),
                    });
                }
                t.copy_(&Tensor::from_slice(values).reshape(size.as_slice()));
            }
            Ok(())
        })?;
        self.actor_steps = snapshot.actor_steps;
        Ok(())
    }

    /// The residual for one decision: `π(z, s, ā) − ā` on the trainable dims of `[0, 2n)`.
    pub fn residual(&self, z: &[f32], state: &[f32], reference: &[Action]) -> ResidualChunk {
        let span = 2 * BUDGET;
        let picked: Vec<f32> = reference[..span]
            .iter()
            .flat_map(|a| TRAINABLE_DIMS.iter().map(move |&d| a.0[d]))
            .collect();
        let chunk = tch::no_grad(|| {
            self.actor.forward(
                &Tensor::from_slice(z).reshape([1, -1]),
                &Tensor::from_slice(state).reshape([1, -1]),
                &Tensor::from_slice(&picked).reshape([1, span as i64, TRAINABLE as i64]),
            )
        });
        let values = Vec::<f32>::try_from(chunk.reshape([-1])).unwrap_or_default();
        let mut out = ResidualChunk::ZERO;
        if values.len() == picked.len() {
            for (i, row) in out.0.iter_mut().enumerate() {
                for (j, x) in row.iter_mut().enumerate() {
                    let k = i * TRAINABLE + j;
                    *x = values[k] - picked[k];
                }
            }
        }
        out
    }
}

/// The reference chunks `ā[0,2n)` an episode's decisions saw, in decision order.
pub type ReferenceLog = Rc<RefCell<Vec<Vec<Action>>>>;

/// The actor as the loop's [`Residual`]: zero for base-only (seed) episodes, optional
/// Gaussian exploration noise for training episodes, and a log of the references.
pub struct ActorResidual {
    net: Option<Rc<PolicyNet>>,
    noise: Option<(LearnerRng, f32)>,
    references: ReferenceLog,
}

impl ActorResidual {
    /// `net` in the loop (`None`: a zero residual, the base policy's own chunks); `noise`
    /// adds `N(0, std²)` per entry (clamped to the bound by the loop).
    pub fn new(net: Option<Rc<PolicyNet>>, noise: Option<(LearnerRng, f32)>) -> Self {
        Self {
            net,
            noise,
            references: Rc::default(),
        }
    }

    /// The shared log of references this residual will fill.
    pub fn references(&self) -> ReferenceLog {
        Rc::clone(&self.references)
    }
}

impl Residual for ActorResidual {
    fn residual(&mut self, ctx: &DecisionContext<'_>) -> ResidualChunk {
        let reference = ctx.reference.frames[..2 * BUDGET].to_vec();
        let mut out = match &self.net {
            Some(net) => net.residual(&ctx.token.0, &ctx.request.state.0, &reference),
            None => ResidualChunk::ZERO,
        };
        self.references.borrow_mut().push(reference);
        if let Some((rng, std)) = self.noise.as_mut() {
            let mut eps = [0.0f32; 2 * BUDGET * TRAINABLE];
            rng.fill_normal(&mut eps);
            for (x, e) in out.0.iter_mut().flatten().zip(eps) {
                *x += *std * e;
            }
        }
        out.clamped()
    }
}

/// Reward of an episode's last frame: the sparse success label.
pub fn terminal_reward(outcome: Outcome) -> f64 {
    if outcome == Outcome::Success {
        1.0
    } else {
        0.0
    }
}

/// Builds an episode's transitions from its requests, tokens, the logged references and the
/// controller's execution reports. Returns them with the number of intervened chunks.
pub fn transitions_from_record(
    record: &EpisodeRecord,
    references: &[Vec<Action>],
    shapes: &Shapes,
    gamma: f64,
) -> Result<(Vec<Transition>, u32)> {
    let decisions = record.requests.len();
    if record.tokens.len() != decisions
        || record.decisions.len() != decisions
        || references.len() != decisions
    {
        return Err(LearnerError::Record(format!(
            "episode record has {decisions} requests, {} tokens, {} decisions and {} references",
            record.tokens.len(),
            record.decisions.len(),
            references.len()
        )));
    }
    let per_decision = record
        .requests
        .iter()
        .zip(&record.tokens)
        .zip(&record.decisions)
        .zip(references)
        .map(|(((request, token), decision), reference)| {
            Decision::from_request(request, &token.0, reference, decision.intervention)
        })
        .collect();
    let end_frame = record.frames.last().map_or(0, |f| f.action_frame);
    episode_transitions(
        per_decision,
        &record.reports,
        end_frame,
        record.outcome,
        shapes,
        gamma,
    )
}

/// Builds an episode's transitions from its decisions (in order) and the controller's
/// execution reports (in order), for an episode that ended after frame `end_frame − 1`
/// with `outcome`. Returns them with the number of intervened chunks.
pub fn episode_transitions(
    decisions: Vec<Decision>,
    reports: &[S1ExecReport],
    end_frame: u32,
    outcome: Outcome,
    shapes: &Shapes,
    gamma: f64,
) -> Result<(Vec<Transition>, u32)> {
    let mut builder = TransitionBuilder::new(shapes.clone(), gamma)?;
    let mut out = Vec::new();
    let mut reports = reports.iter().peekable();
    for decision in decisions {
        let seq = decision.seq;
        out.extend(builder.push_decision(decision)?);
        // Window k−1 is reported right after request k; keep that order.
        while let Some(report) = reports.next_if(|r| r.seq < seq) {
            out.extend(builder.push_report(WindowReport::from_exec(report))?);
        }
    }
    for report in reports {
        out.extend(builder.push_report(WindowReport::from_exec(report))?);
    }
    let interventions = builder.interventions();
    out.extend(builder.finish(end_frame, terminal_reward(outcome))?);
    Ok((out, interventions))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode() -> (EpisodeRecord, Vec<Vec<Action>>) {
        let residual = ActorResidual::new(None, None);
        let log = residual.references();
        let config = TaskConfig {
            kind: TaskKind::Toss,
            index: 4,
        };
        let record = run_episode(config, 11, Some(Box::new(residual)), None);
        let references = log.borrow().clone();
        (record, references)
    }

    #[test]
    fn the_simulator_and_the_learner_agree_on_the_trainable_dims() {
        assert_eq!(
            sim_shapes().trainable_dims,
            TRAINABLE_DIMS.to_vec(),
            "learner and simulator"
        );
    }

    #[test]
    fn transitions_take_executed_actions_from_the_exec_reports() {
        let (mut record, references) = episode();
        assert_eq!(references.len(), record.requests.len());
        // Mark what the controller reports it issued for window 3; the transitions must
        // show the mark (as decision 3's `a[n,2n)` and decision 4's `ã[0,n)`), whatever
        // the chunks said.
        let marked = record
            .reports
            .iter_mut()
            .find(|r| r.seq == 3)
            .expect("report 3");
        for a in marked.issued.iter_mut() {
            a.0[0] = 123.0;
        }
        let (transitions, interventions) =
            transitions_from_record(&record, &references, &sim_shapes(), 0.99).expect("build");
        assert_eq!(interventions, 0);
        let d = hil_sim::layout::ACTION_DIMS;
        let t3 = transitions.iter().find(|t| t.seq == 3).expect("t3");
        let t4 = transitions.iter().find(|t| t.seq == 4).expect("t4");
        assert!(t3.executed.chunks(d).all(|a| a[0] == 123.0));
        assert!(t4.committed.chunks(d).all(|a| a[0] == 123.0));
        assert!(record.chunks[3].frames.iter().all(|a| a.0[0] != 123.0));
        // The reference is the base chunk the residual saw.
        assert_eq!(t3.reference[0], references[3][0].0[0]);
        assert!(transitions.iter().all(|t| !t.excluded));
        assert!(
            transitions.iter().any(|t| t.done),
            "the episode end is terminal"
        );
    }

    #[test]
    fn windows_reported_off_schedule_are_excluded() {
        let (mut record, references) = episode();
        if let Some(r) = record.reports.iter_mut().find(|r| r.seq == 5) {
            r.flags.late = true;
        }
        let (transitions, _) =
            transitions_from_record(&record, &references, &sim_shapes(), 0.99).expect("build");
        let excluded: Vec<u32> = transitions
            .iter()
            .filter(|t| t.excluded)
            .map(|t| t.seq)
            .collect();
        assert_eq!(excluded, [5, 6]);
    }

    #[test]
    fn a_fresh_actor_barely_changes_the_base_chunk() {
        let shapes = sim_shapes();
        let net = PolicyNet::new(&shapes, &LearnerConfig::default());
        let (record, references) = episode();
        let r = net.residual(
            &record.tokens[0].0,
            &record.requests[0].state.0,
            &references[0],
        );
        assert!(r.0.iter().flatten().all(|x| x.abs() < 0.01));
    }
}
