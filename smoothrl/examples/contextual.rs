//! The unchanged learner on the one-decision contextual task (`hil_sim::contextual`): no
//! operator, no BC. Prints, per evaluation context, the actor's correction against the
//! known optimum and its chance of success, and the critic's diagnostics.
//!
//! `cargo run --release -p smoothrl --example contextual -- OUT EPISODES [CONFIG.toml]`

use hil_sim::contextual::{self, ContextualEnvironment};
use hil_sim::host_core::{Environment, NoOperator};
use host_learner::learner::LearnerConfig;
use host_learner::net_actor::PolicyNet;
use smoothrl::run::{self, Quiet, RunOptions, load_checkpoint};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = PathBuf::from(args.get(1).cloned().unwrap_or("runs/contextual".into()));
    let episodes: u32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(300);
    let config = match args.get(3) {
        Some(path) => LearnerConfig::from_toml_str(&std::fs::read_to_string(path)?)?,
        None => smoothrl::ladder::contextual_config(),
    };
    tch::set_num_threads(1);
    let mut env = ContextualEnvironment::new();
    let options = RunOptions {
        episodes,
        eval_at: vec![episodes],
        config: config.validate()?,
        device: tch::Device::Cpu,
        out: out.clone(),
        resume: false,
        sync_updates: true,
        wait_tick: run::WAIT_TICK,
    };
    let started = std::time::Instant::now();
    let summary = run::train(&options, &mut env, &mut NoOperator, &mut Quiet)?;
    println!(
        "trained {episodes} episodes in {:.0} s ({} critic iterations)",
        started.elapsed().as_secs_f64(),
        summary.counters.critic_steps
    );
    let loaded = load_checkpoint(&run::checkpoint_dir(&out), tch::Device::Cpu)?;
    let net = PolicyNet::of_learner(&loaded.learner)?;
    for c in contextual::EVALUATION_CONTEXTS {
        let correction = smoothrl::ladder::correction(&net, c)?;
        println!(
            "c {c:+.1}: correction {correction:+.4} (optimum {:+.4}), p(success) {:.2} (base {:.2})",
            contextual::optimum(c),
            contextual::success_probability(c, correction),
            contextual::success_probability(c, 0.0)
        );
    }
    println!(
        "mean p(success) {:.3} (base {:.3})",
        smoothrl::ladder::mean_success(&net)?,
        contextual::mean_base_success()
    );
    if let Some(critic) = summary.report.critic.last() {
        println!("{}", critic.critic.summary());
    }
    let _ = env.task();
    Ok(())
}
