//! The trained actor in the loop: a copy of its network for the rollout ([`PolicyNet`],
//! loaded from the learner's published [`ActorSnapshot`]s) as the seam's
//! [`host_core::Actor`] ([`NetActor`]).
//!
//! Per decision it reads `z`, `s` and the base chunk `ā[0,2n)` and returns a bounded
//! residual on the trainable dims; the loop adds only `[n, 2n)` (the committed region
//! `[0, n)` was issued by the previous chunk). The transitions an episode's log yields
//! come from the controller's execution reports (`crate::learner::transition`), never
//! from what this actor proposed.

use crate::exploration::Exploration;
use crate::learner::config::LearnerConfig;
use crate::learner::nets::{Actor, sorted_variables};
use crate::learner::{Learner, LearnerError, Result, Shapes};
use host_core::{ActorError, DecisionInput, ResidualChunk};
use protocol::s1::{REGION_FRAMES, TRAINABLE, TRAINABLE_DIMS};
use std::rc::Rc;
use tch::{Device, Tensor, nn};

type Action = host_core::Action;

/// The actor's weights as plain values, so they can cross threads (and, serialised, a
/// fleet's network) and be loaded into the rollout's own copy of the network.
/// [`PolicyNet::load`] checks every variable's name, shape, length and values.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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
    z_dim: usize,
    state_dim: usize,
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
            z_dim: shapes.z_dim,
            state_dim: shapes.state_dim,
        }
    }

    /// A network holding `learner`'s current actor.
    pub fn of_learner(learner: &Learner) -> Result<Self> {
        let mut net = Self::new(learner.shapes(), learner.config());
        net.load(&ActorSnapshot::of(
            learner.var_stores()[0],
            learner.counters().actor_steps,
        )?)?;
        Ok(net)
    }

    /// Actor steps of the loaded weights.
    pub fn actor_steps(&self) -> u64 {
        self.actor_steps
    }

    /// Copies `snapshot`'s weights in; every variable must match by name, shape and length
    /// and hold finite values. Everything is checked before anything is copied: a refused
    /// snapshot leaves the network as it was.
    pub fn load(&mut self, snapshot: &ActorSnapshot) -> Result<()> {
        let mut vars = self.vs.variables();
        if vars.len() != snapshot.vars.len() {
            return Err(LearnerError::Shape {
                what: "actor snapshot variables".to_owned(),
                expected: vars.len(),
                actual: snapshot.vars.len(),
            });
        }
        for (name, size, values) in &snapshot.vars {
            let t = vars.get(name).ok_or_else(|| {
                LearnerError::Record(format!("actor snapshot has unknown variable {name}"))
            })?;
            if t.size() != *size || t.numel() != values.len() {
                return Err(LearnerError::Shape {
                    what: format!("actor variable {name}"),
                    expected: t.numel(),
                    actual: values.len(),
                });
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(LearnerError::Record(format!(
                    "actor snapshot variable {name}[{i}] is {}",
                    values[i]
                )));
            }
        }
        tch::no_grad(|| {
            for (name, size, values) in &snapshot.vars {
                if let Some(t) = vars.get_mut(name) {
                    t.copy_(&Tensor::from_slice(values).reshape(size.as_slice()));
                }
            }
        });
        self.actor_steps = snapshot.actor_steps;
        Ok(())
    }

    /// The residual for one decision: `π(z, s, ā) − ā` on the trainable dims of `[0, 2n)`.
    pub fn residual(
        &self,
        z: &[f32],
        state: &[f32],
        reference: &[Action],
    ) -> Result<ResidualChunk> {
        let span = 2 * REGION_FRAMES;
        for (what, expected, actual) in [
            ("RL token", self.z_dim, z.len()),
            ("state", self.state_dim, state.len()),
        ] {
            if expected != actual {
                return Err(LearnerError::Shape {
                    what: what.to_owned(),
                    expected,
                    actual,
                });
            }
        }
        if reference.len() < span {
            return Err(LearnerError::Shape {
                what: "reference chunk frames".to_owned(),
                expected: span,
                actual: reference.len(),
            });
        }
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
        let values = Vec::<f32>::try_from(chunk.reshape([-1]))?;
        if values.len() != picked.len() {
            return Err(LearnerError::Shape {
                what: "actor output".to_owned(),
                expected: picked.len(),
                actual: values.len(),
            });
        }
        let mut out = ResidualChunk::ZERO;
        for (i, row) in out.0.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                let k = i * TRAINABLE + j;
                *x = values[k] - picked[k];
            }
        }
        Ok(out)
    }
}

/// The actor as the seam's [`host_core::Actor`]: the network (none: a zero residual, the
/// base policy's own chunks) plus optional exploration noise ([`Exploration`]).
pub struct NetActor {
    net: Option<Rc<PolicyNet>>,
    noise: Option<Exploration>,
}

impl NetActor {
    /// `net` in the loop (`None`: a zero residual); `noise` is added to the residual of
    /// each episode frame the chunk covers (the loop clamps the sum to the bound).
    pub fn new(net: Option<Rc<PolicyNet>>, noise: Option<Exploration>) -> Self {
        Self { net, noise }
    }
}

impl host_core::Actor for NetActor {
    fn residual(
        &mut self,
        input: &DecisionInput<'_>,
    ) -> std::result::Result<ResidualChunk, ActorError> {
        let reference = &input.reference.frames[..2 * REGION_FRAMES];
        let mut out = match &self.net {
            Some(net) => net
                .residual(input.token, &input.request.state.0, reference)
                .map_err(|e| ActorError(e.to_string()))?,
            None => ResidualChunk::ZERO,
        };
        if let Some(noise) = self.noise.as_mut() {
            let first = input.request.frame as usize;
            for (i, row) in out.0.iter_mut().enumerate() {
                for (x, e) in row.iter_mut().zip(noise.at(first + i)) {
                    *x += e;
                }
            }
        }
        Ok(out.clamped())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::transition::transitions_from_log;
    use host_core::EpisodeLog;
    use host_core::scripted::ScriptedEnvironment;
    use host_core::{Environment, NoOperator};

    fn shapes() -> Shapes {
        Shapes::s1(ScriptedEnvironment::default().token_dims())
    }

    fn episode(actor: &mut dyn host_core::Actor) -> EpisodeLog {
        let mut env = ScriptedEnvironment::default();
        let info = env.training_episode(11, 4);
        env.run_episode(&info, actor, &mut NoOperator)
            .expect("episode")
    }

    #[test]
    fn a_snapshot_of_the_wrong_length_or_with_a_nan_is_refused_and_the_net_kept() {
        let config = LearnerConfig {
            hidden_layers: 1,
            hidden_width: 8,
            ..LearnerConfig::default()
        };
        let mut net = PolicyNet::new(&shapes(), &config);
        let good = ActorSnapshot::of(&net.vs, 5).expect("snapshot");
        let mut short = good.clone();
        short.vars[0].2.pop();
        let err = net.load(&short).expect_err("short");
        assert!(matches!(err, LearnerError::Shape { .. }), "{err}");
        // A changed first variable and a NaN in the last: the first must not be copied.
        let mut poisoned = good.clone();
        poisoned.vars[0].2[0] += 1.0;
        poisoned.vars.last_mut().expect("variables").2[0] = f32::NAN;
        let err = net.load(&poisoned).expect_err("NaN");
        assert!(err.to_string().contains("NaN"), "{err}");
        assert_eq!(net.actor_steps(), 0, "nothing was applied");
        let now = ActorSnapshot::of(&net.vs, 5).expect("snapshot");
        assert_eq!(now, good, "the weights are as they were");
        net.load(&good).expect("the good one loads");
        assert_eq!(net.actor_steps(), 5);
    }

    #[test]
    fn transitions_take_executed_actions_from_the_exec_reports() {
        let mut log = episode(&mut NetActor::new(None, None));
        // Mark what the controller reports it issued for window 3; the transitions must
        // show the mark (as decision 3's `a[n,2n)` and decision 4's `ã[0,n)`), whatever
        // the chunks said.
        let marked = log
            .reports
            .iter_mut()
            .find(|r| r.seq == 3)
            .expect("report 3");
        for a in marked.issued.iter_mut() {
            a.0[0] = 123.0;
        }
        let (transitions, interventions) =
            transitions_from_log(&log, &shapes(), 0.99).expect("build");
        assert_eq!(interventions, 0);
        let d = protocol::s1::ACTION_DIMS;
        let t3 = transitions.iter().find(|t| t.seq == 3).expect("t3");
        let t4 = transitions.iter().find(|t| t.seq == 4).expect("t4");
        assert!(t3.executed.chunks(d).all(|a| a[0] == 123.0));
        assert!(t4.committed.chunks(d).all(|a| a[0] == 123.0));
        assert!(
            log.decisions[3]
                .chunk
                .frames
                .iter()
                .all(|a| a.0[0] != 123.0)
        );
        // The reference is the base chunk the actor saw, from the log.
        assert_eq!(t3.reference[0], log.decisions[3].reference.frames[0].0[0]);
        assert!(transitions.iter().all(|t| !t.excluded));
        assert!(
            transitions.iter().any(|t| t.done),
            "the episode end is terminal"
        );
    }

    #[test]
    fn a_decision_without_a_chunk_leaves_a_gap_not_an_error() {
        let mut log = episode(&mut NetActor::new(None, None));
        // Inference 3 gave no chunk: no decision 3, and the controller fell back onto
        // chunk 2's tail for window 3.
        log.decisions.remove(3);
        if let Some(r) = log.reports.iter_mut().find(|r| r.seq == 3) {
            r.flags.late = true;
            r.flags.fallback = true;
        }
        let (transitions, _) = transitions_from_log(&log, &shapes(), 0.99).expect("build");
        assert!(transitions.iter().all(|t| t.seq != 3));
        assert!(transitions.iter().any(|t| t.seq == 5 && !t.excluded));
    }

    #[test]
    fn windows_reported_off_schedule_are_excluded() {
        let mut log = episode(&mut NetActor::new(None, None));
        if let Some(r) = log.reports.iter_mut().find(|r| r.seq == 5) {
            r.flags.late = true;
        }
        let (transitions, _) = transitions_from_log(&log, &shapes(), 0.99).expect("build");
        let excluded: Vec<u32> = transitions
            .iter()
            .filter(|t| t.excluded)
            .map(|t| t.seq)
            .collect();
        assert_eq!(excluded, [5, 6]);
    }

    #[test]
    fn a_fresh_actor_barely_changes_the_base_chunk_and_a_wrong_token_is_an_error() {
        let shapes = shapes();
        let net = Rc::new(PolicyNet::new(&shapes, &LearnerConfig::default()));
        let log = episode(&mut NetActor::new(Some(Rc::clone(&net)), None));
        log.check().expect("the actor ran");
        let d = &log.decisions[0];
        let r = net
            .residual(&d.token, &d.request.state.0, &d.reference.frames)
            .expect("residual");
        assert!(r.0.iter().flatten().all(|x| x.abs() < 0.01));
        // A token of the wrong width is refused, not turned into a zero residual.
        assert!(
            net.residual(&[0.0; 3], &d.request.state.0, &d.reference.frames)
                .is_err()
        );
        let broken = episode(&mut NetActor::new(
            Some(Rc::new(PolicyNet::new(
                &Shapes::s1(7),
                &LearnerConfig::default(),
            ))),
            None,
        ));
        assert!(broken.check().is_err());
        assert!(transitions_from_log(&broken, &shapes, 0.99).is_err());
    }
}
