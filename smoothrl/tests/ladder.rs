//! The ladder's first check: on the one-decision contextual task (`hil_sim::contextual`)
//! the learner, with no operator and no BC, finds the context-dependent best correction
//! from the sparse reward alone, through its critic's action gradient.

use hil_sim::contextual::{self, ContextualEnvironment};
use hil_sim::host_core::NoOperator;
use host_learner::net_actor::PolicyNet;
use smoothrl::ladder::{self, contextual_config};
use smoothrl::run::{self, Quiet, RunOptions, load_checkpoint};

/// Episodes the check allows, seed episodes included.
const EPISODES: u32 = 200;

#[test]
fn the_unchanged_learner_finds_the_contextual_tasks_best_correction_from_the_reward_alone() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = contextual_config();
    assert_eq!(
        (config.w_bc, config.w_q),
        (0.0, 1.0),
        "the value term alone"
    );
    let options = RunOptions {
        episodes: EPISODES,
        eval_at: vec![EPISODES],
        config: config.validate().expect("valid"),
        device: tch::Device::Cpu,
        out: dir.path().to_owned(),
        resume: false,
        sync_updates: true,
        wait_tick: run::WAIT_TICK,
    };
    let summary = run::train(
        &options,
        &mut ContextualEnvironment::new(),
        &mut NoOperator,
        &mut Quiet,
    )
    .expect("run");
    let loaded =
        load_checkpoint(&run::checkpoint_dir(dir.path()), tch::Device::Cpu).expect("checkpoint");
    let net = PolicyNet::of_learner(&loaded.learner).expect("actor");
    let base = contextual::mean_base_success();
    let tuned = ladder::mean_success(&net).expect("actor");
    let corrections: Vec<(f32, f32)> = contextual::EVALUATION_CONTEXTS
        .iter()
        .map(|&c| (c, ladder::correction(&net, c).expect("actor")))
        .collect();
    // The base's mean chance over the evaluation contexts is 0.40, the optimum's 1. Over
    // run seeds 0..5 this configuration reaches 0.65 to 0.94 at 200 episodes (the seed
    // here is 0: 0.93); `docs/learning-rule.md`, "The ladder of checks".
    let report = summary
        .report
        .critic
        .last()
        .map_or_else(String::new, |d| d.critic.summary());
    assert!(
        tuned >= base + 0.2,
        "mean p(success) {tuned:.3} (base {base:.3}); corrections {corrections:?}; {report}"
    );
    // The correction has the optimum's sign nearly everywhere: the actor read the context.
    let right = corrections.iter().filter(|(c, a)| a * c > 0.0).count();
    assert!(
        right >= 7,
        "{right} of 8 signs right: {corrections:?}; {report}"
    );
}
