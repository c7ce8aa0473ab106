//! Why a run could not start or finish: one error type, each variant saying what to do.

use host_core::EnvError;
use host_learner::learner::LearnerError;
use std::path::PathBuf;

/// Why a run could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// An evaluation point lies beyond the run's episodes.
    #[error("--eval-at {eval} is beyond --episodes {episodes}")]
    EvalBeyondEpisodes {
        /// The evaluation point.
        eval: u32,
        /// Episodes of the run.
        episodes: u32,
    },
    /// `--episodes` is 0 or the evaluation points are not positive.
    #[error("invalid run: {0}")]
    InvalidRun(String),
    /// The output folder cannot be created or written.
    #[error("output folder {}: {source}", path.display())]
    OutDir {
        /// The folder.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// Another process holds the run folder's lock (`<out>/.lock`).
    #[error(
        "{} is in use by another process ({}); wait for it to end or choose another --out",
        path.display(),
        match pid { Some(pid) => format!("pid {pid}"), None => "its pid not yet written".to_owned() }
    )]
    FolderInUse {
        /// The run folder.
        path: PathBuf,
        /// The holder's process id, as it wrote it into the lock file.
        pid: Option<u32>,
    },
    /// `--resume` without a checkpoint (or replay) to resume from.
    #[error(
        "--resume: no checkpoint at {} (nothing to resume); run without --resume to start the run",
        path.display()
    )]
    NoCheckpoint {
        /// Where the checkpoint was looked for.
        path: PathBuf,
    },
    /// A fresh run into a folder that already holds one.
    #[error(
        "{} already holds a run (replay or checkpoint); pass --resume to continue it or choose another --out",
        path.display()
    )]
    RunExists {
        /// The output folder.
        path: PathBuf,
    },
    /// The checkpoint belongs to another run or is inconsistent with the replay.
    #[error("checkpoint {}: {reason}", path.display())]
    Checkpoint {
        /// The checkpoint folder or file.
        path: PathBuf,
        /// What does not fit.
        reason: String,
    },
    /// The learner's weights stopped being finite; the checkpoint written before is kept.
    #[error(
        "the learner diverged ({cause}); nothing was saved over the last good checkpoint in {}: \
         `--resume` continues from it (lower learning rates may be needed)",
        dir.display()
    )]
    Diverged {
        /// The checkpoint folder, still holding the last good checkpoint.
        dir: PathBuf,
        /// Which tensor was not finite.
        cause: Box<LearnerError>,
    },
    /// `--resume` found a checkpoint it cannot use (damaged, checksum mismatch, not
    /// finite).
    #[error(
        "cannot resume from {}: {cause}; restore that folder from a copy, or start a fresh run \
         with another --out",
        path.display()
    )]
    Unresumable {
        /// The checkpoint folder.
        path: PathBuf,
        /// What is wrong with it.
        cause: Box<RunError>,
    },
    /// A training episode produced a non-finite value (the actor's output, or the
    /// environment's); the episode was not stored.
    #[error(
        "episode {index} was refused: {cause}; nothing of it was stored and the last good \
         checkpoint in {} is kept: `--resume` continues from it (if the actor diverged, lower \
         learning rates may be needed)",
        dir.display()
    )]
    PoisonedEpisode {
        /// The episode (1-based).
        index: u32,
        /// The checkpoint folder.
        dir: PathBuf,
        /// The value that was not finite.
        cause: Box<LearnerError>,
    },
    /// A checkpoint to load (`eval`, `serve`) is not there.
    #[error(
        "no checkpoint at {} (expected a checkpoint folder holding run.json, or a learner file)",
        path.display()
    )]
    MissingCheckpoint {
        /// The path given.
        path: PathBuf,
    },
    /// The learner failed (configuration, replay, libtorch, checkpoint file).
    #[error(transparent)]
    Learner(#[from] LearnerError),
    /// The training thread stopped.
    #[error("training process failed: {0}")]
    Trainer(String),
    /// Writing the report failed.
    #[error("writing the report: {0:#}")]
    Report(anyhow::Error),
    /// The environment could not run an episode.
    #[error(transparent)]
    Environment(#[from] EnvError),
}

/// Shorthand for run results.
pub type RunResult<T> = std::result::Result<T, RunError>;
