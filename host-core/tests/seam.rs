//! Whole episodes through the seam's traits alone: the scripted environment and policy,
//! actors and operators written here.

use host_core::scripted::{SCRIPTED_ERROR, ScriptedEnvironment};
use host_core::{
    Actor, ActorError, DecisionInput, Environment, EpisodePhase, LogError, NoOperator, Operator,
    ResidualChunk, ZeroActor,
};
use protocol::s1::{REGION_FRAMES, TRAINABLE_DIMS};
use protocol::{Intervention, Outcome, S1Chunk};

/// Corrects the scripted policy's systematic error on dim 0.
struct Corrector;

impl Actor for Corrector {
    fn residual(&mut self, _input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        let mut r = ResidualChunk::ZERO;
        assert_eq!(TRAINABLE_DIMS[0], 0);
        for row in r.0.iter_mut().skip(REGION_FRAMES) {
            row[0] = SCRIPTED_ERROR;
        }
        Ok(r)
    }
}

/// Fails on every decision.
struct Broken;

impl Actor for Broken {
    fn residual(&mut self, _input: &DecisionInput<'_>) -> Result<ResidualChunk, ActorError> {
        Err(ActorError("weights unreadable".into()))
    }
}

/// Teleoperates every chunk from frame `n` on to a fixed pose; counts the phases it saw.
#[derive(Default)]
struct Teleop {
    phases: Vec<EpisodePhase>,
}

impl Operator for Teleop {
    fn begin(&mut self, episode: &host_core::EpisodeInfo) {
        self.phases.push(episode.phase);
    }

    fn intervene(&mut self, _input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        for f in chunk.frames.iter_mut().skip(REGION_FRAMES) {
            f.0[0] = -1.0;
        }
        Intervention::Absolute
    }
}

#[test]
fn an_actor_that_corrects_the_systematic_error_turns_failures_into_successes() {
    let mut env = ScriptedEnvironment::default();
    let info = env.training_episode(7, 1);
    let base = env
        .run_episode(&info, &mut ZeroActor, &mut NoOperator)
        .expect("base episode");
    let corrected = env
        .run_episode(&info, &mut Corrector, &mut NoOperator)
        .expect("corrected episode");
    assert_eq!(base.outcome, Outcome::Failure);
    assert_eq!(corrected.outcome, Outcome::Success);
    for log in [&base, &corrected] {
        log.check().expect("a well-formed log");
        assert_eq!(log.decisions.len() as u32, ScriptedEnvironment::DECISIONS);
        // The log keeps the base chunk beside what was sent.
        for d in &log.decisions {
            assert_eq!(d.reference.frames[..REGION_FRAMES], d.request.committed[..]);
            assert_eq!(d.intervention, Intervention::None);
        }
        // Window k − 1 is what request k committed.
        for r in &log.reports {
            let next = &log.decisions[r.seq as usize + 1];
            assert_eq!(r.issued, next.request.committed);
        }
    }
    let d = &corrected.decisions[2];
    let added = d.chunk.frames[REGION_FRAMES].0[0] - d.reference.frames[REGION_FRAMES].0[0];
    assert!((added - SCRIPTED_ERROR).abs() < 1e-6, "{added}");
    assert!(d.residual.is_some());
}

#[test]
fn an_intervening_operator_sets_the_flag_and_its_actions_are_issued() {
    let mut env = ScriptedEnvironment::default();
    let mut operator = Teleop::default();
    let mut info = env.training_episode(3, 2);
    info.phase = EpisodePhase::Seed;
    let log = env
        .run_episode(&info, &mut ZeroActor, &mut operator)
        .expect("episode");
    assert_eq!(operator.phases, [EpisodePhase::Seed]);
    assert_eq!(log.interventions(), log.decisions.len());
    assert!(
        log.reports
            .iter()
            .all(|r| r.issued.iter().all(|a| a.0[0] == -1.0))
    );
}

#[test]
fn a_failing_actor_leaves_the_chunk_uncorrected_and_the_log_refuses_learning() {
    let mut env = ScriptedEnvironment::default();
    let info = env.training_episode(1, 1);
    let log = env
        .run_episode(&info, &mut Broken, &mut NoOperator)
        .expect("the episode still runs");
    assert!(log.decisions.iter().all(|d| d.chunk == d.reference));
    assert!(matches!(log.check(), Err(LogError::Actor { seq: 0, .. })));
}

#[test]
fn an_unknown_configuration_is_a_typed_error() {
    let mut env = ScriptedEnvironment::default();
    let mut info = env.training_episode(1, 1);
    info.configuration = 99;
    assert_eq!(
        env.run_episode(&info, &mut ZeroActor, &mut NoOperator),
        Err(host_core::EnvError::UnknownConfiguration(99))
    );
}

#[test]
fn a_log_with_a_missing_decision_is_learnable_but_one_out_of_order_is_not() {
    let mut env = ScriptedEnvironment::default();
    let info = env.training_episode(2, 1);
    let mut log = env
        .run_episode(&info, &mut ZeroActor, &mut NoOperator)
        .expect("episode");
    // A decision whose inference gave no chunk is simply absent.
    log.decisions.remove(3);
    log.check().expect("a gap is allowed");
    log.decisions.swap(1, 2);
    assert!(matches!(
        log.check(),
        Err(LogError::DecisionOrder { index: 2, seq: 1 })
    ));
}
