//! `smoothrl record`: chosen episodes of a run played again from its checkpoint, each
//! written as a recording for the Rerun viewer ([`crate::record`]).

use crate::cli::{AblationArg, RunConfig, SimulatedEpisodes, load_run_config, run_checkpoint};
use crate::record::play::{EpisodeSet, play};
use crate::run::load_checkpoint;
use anyhow::Context;
use clap::Args;
use hil_sim::host_core::{NoOperator, Operator};
use host_learner::learner::LearnerConfig;
use std::path::PathBuf;

/// `smoothrl record`.
#[derive(Debug, Args)]
pub struct RecordArgs {
    /// A run folder (its `checkpoint/`).
    #[arg(long)]
    pub run: PathBuf,
    /// Episodes to record, comma-separated, numbered from 1: training episodes (the seed
    /// episodes included), or with `--evaluation` episodes of the evaluation set.
    #[arg(long, value_delimiter = ',', required = true)]
    pub episodes: Vec<u32>,
    /// Record episodes of the run's evaluation set (the checkpoint's actor, no noise, no
    /// operator) instead of training episodes.
    #[arg(long)]
    pub evaluation: bool,
    /// The run's configuration file, for its `[operator]` and `[simulator]` settings
    /// (the learner's own keys come from the checkpoint) [default: the defaults].
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The run's ablation, for the conditions it changes (`no-operator`, `sync`).
    #[arg(long, value_enum, default_value = "default")]
    pub ablation: AblationArg,
    /// Folder for the `.rrd` files (a recording of the same episode there is replaced)
    /// [default: <run>/recordings].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `smoothrl record`: plays each chosen episode again with the checkpoint's actor, values
/// its chunks with the checkpoint's critics and writes `<out>/<set>-episode-<i>.rrd`.
pub fn record(args: &RecordArgs) -> anyhow::Result<()> {
    if !cfg!(feature = "rerun") {
        return Err(without_rerun());
    }
    tch::set_num_threads(1);
    let (ckpt, state, kind) = run_checkpoint(&args.run)?;
    let RunConfig { mut episodes, .. } = match &args.config {
        Some(path) => load_run_config(path)?,
        None => RunConfig::default(),
    };
    // Only the conditions of the ablation matter here: the learner is the checkpoint's.
    args.ablation
        .0
        .apply(&mut LearnerConfig::default(), &mut episodes);
    episodes.operator.validate()?;
    let SimulatedEpisodes {
        operator,
        simulator,
    } = episodes;
    let learner = load_checkpoint(&ckpt, tch::Device::Cpu)?.learner;
    let mut env = simulator.environment(kind);
    let set = if args.evaluation {
        EpisodeSet::Evaluation
    } else {
        EpisodeSet::Training
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| args.run.join("recordings"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    println!(
        "smoothrl record: {} seed {}, checkpoint after {} episodes, {} episodes {:?} -> {}",
        state.task,
        state.seed,
        state.trained_through,
        set.name(),
        args.episodes,
        out.display()
    );
    for &index in &args.episodes {
        // A fresh operator for each: an episode's recording does not depend on which
        // others were asked for.
        let mut sim_operator = operator.operator(kind);
        let watching: &mut dyn Operator = match sim_operator.as_mut() {
            Some(op) => op,
            None => &mut NoOperator,
        };
        let played = play(&learner, &mut env, watching, state.seed, set, index)?;
        let title = format!(
            "{} seed {}, {} episode {index}, checkpoint after {} episodes",
            state.task,
            state.seed,
            set.name(),
            state.trained_through
        );
        let recording = played.recording(title)?;
        let path = out.join(format!("{}-episode-{index:04}.rrd", set.name()));
        write(&recording, &path)?;
        let intervened = recording
            .chunks
            .iter()
            .filter(|c| c.intervention != hil_sim::protocol::Intervention::None)
            .count();
        println!(
            "{}: {:?}, {} frames, {} chunks ({intervened} intervened)",
            path.display(),
            recording.outcome,
            recording.end_frame,
            recording.chunks.len(),
        );
    }
    println!(
        "open them with the Rerun viewer: `rerun {}/*.rrd`",
        out.display()
    );
    Ok(())
}

#[cfg(feature = "rerun")]
fn write(
    recording: &crate::record::EpisodeRecording,
    path: &std::path::Path,
) -> anyhow::Result<()> {
    Ok(crate::record::rrd::write_rrd(recording, path)?)
}

#[cfg(not(feature = "rerun"))]
fn write(_: &crate::record::EpisodeRecording, _: &std::path::Path) -> anyhow::Result<()> {
    Err(without_rerun())
}

/// What `record` says in a build without the `rerun` feature.
fn without_rerun() -> anyhow::Error {
    anyhow::anyhow!(
        "this smoothrl was built without Rerun recordings; build it with \
         `cargo build --release -p smoothrl --features rerun` (Rust 1.95 or newer; the \
         Rerun SDK adds a few hundred crates to the build)"
    )
}
