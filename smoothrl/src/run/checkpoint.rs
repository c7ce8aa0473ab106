//! Checkpoint and resume: `<out>/checkpoint/` holds `run.json` (the run's state, written
//! last and atomically) and the learner file it names with its SHA-256. A run writes one
//! at every evaluation point; `--resume` continues from it (or, where the process died
//! before its first checkpoint, from the replay alone with the run's fresh learner).

use super::folder::{checkpoint_dir, replay_path, write_atomically};
use super::{EvalPoint, RunError, RunOptions, RunResult};
use host_learner::learner::{Counters, Learner, LearnerError, Shapes};
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::Device;

/// The checkpoint's run state (`checkpoint/run.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Layout version.
    pub format: u32,
    /// Task name.
    pub task: String,
    /// Run seed.
    pub seed: u64,
    /// Episodes the trainer had consumed (the replay's first ones).
    pub trained_through: u32,
    /// The learner file in the checkpoint folder.
    pub learner_file: String,
    /// SHA-256 of the learner file (lowercase hex), checked when it is loaded. Manifests
    /// written before it was recorded lack it; their learner file is checked for
    /// structure and finiteness only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learner_sha256: Option<String>,
    /// The trainer's counters (also inside the learner file).
    pub counters: Counters,
    /// Evaluation points done so far.
    pub evaluations: Vec<EvalPoint>,
    /// Whether the run's updates are inline.
    pub sync_updates: bool,
}

/// Layout version of `run.json`.
pub(crate) const RUN_STATE_FORMAT: u32 = 1;

/// Writes `learner`'s file (verified, refused if not finite), then `run.json` naming
/// it with its SHA-256 (read back and compared), and only then drops older learner
/// files: a crash or an error at any point leaves the previous checkpoint loadable.
pub(crate) fn write(
    dir: &Path,
    learner: &Learner,
    trained_through: u32,
    mut state: RunState,
) -> RunResult<()> {
    std::fs::create_dir_all(dir).map_err(|source| RunError::OutDir {
        path: dir.to_owned(),
        source,
    })?;
    state.trained_through = trained_through;
    state.counters = learner.counters();
    state.learner_file = format!("learner-{:06}.pt", trained_through);
    let sha = learner
        .save_checkpoint(&dir.join(&state.learner_file))
        .map_err(|e| match e {
            LearnerError::NonFinite { .. } => RunError::Diverged {
                dir: dir.to_owned(),
                cause: Box::new(e),
            },
            e => RunError::Learner(e),
        })?;
    state.learner_sha256 = Some(sha);
    let json = serde_json::to_vec_pretty(&state)
        .map_err(|e| RunError::Trainer(format!("run state: {e}")))?;
    let manifest = dir.join("run.json");
    write_atomically(&manifest, &json)?;
    // Read back: the same bytes, naming the same learner file and checksum.
    let back = read_run_state(dir)?;
    let same_bytes = std::fs::read(&manifest).is_ok_and(|b| b == json);
    if !same_bytes
        || back.learner_file != state.learner_file
        || back.learner_sha256 != state.learner_sha256
    {
        return Err(RunError::Checkpoint {
            path: manifest,
            reason: "reads back other than it was written".into(),
        });
    }
    if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with("learner-") && name != state.learner_file {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    Ok(())
}

/// Reads `<dir>/run.json`.
pub fn read_run_state(dir: &Path) -> RunResult<RunState> {
    let path = dir.join("run.json");
    let text = std::fs::read(&path).map_err(|_| RunError::NoCheckpoint {
        path: dir.to_owned(),
    })?;
    let state: RunState = serde_json::from_slice(&text).map_err(|e| RunError::Checkpoint {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    if state.format != RUN_STATE_FORMAT {
        return Err(RunError::Checkpoint {
            path,
            reason: format!(
                "run state format {} is not {RUN_STATE_FORMAT}",
                state.format
            ),
        });
    }
    Ok(state)
}

/// A checkpoint as [`load_checkpoint`] found it.
#[derive(Debug)]
pub struct LoadedCheckpoint {
    /// The learner.
    pub learner: Learner,
    /// Episodes it was trained through (from the manifest; a bare file does not say).
    pub trained_through: Option<u32>,
    /// The run's task (from the manifest; a bare file does not say).
    pub task: Option<String>,
    /// The run's seed (from the manifest; a bare file does not say).
    pub seed: Option<u64>,
}

/// Loads the learner a checkpoint names: `path` is a checkpoint folder (with `run.json`,
/// whose recorded SHA-256 the learner file must match) or a bare learner file (checked
/// for structure and finiteness).
pub fn load_checkpoint(path: &Path, device: Device) -> RunResult<LoadedCheckpoint> {
    let missing = || RunError::MissingCheckpoint {
        path: path.to_owned(),
    };
    if path.is_dir() {
        let state = read_run_state(path).map_err(|e| match e {
            RunError::NoCheckpoint { .. } => missing(),
            e => e,
        })?;
        let learner = load_named_learner(path, &state, device)?;
        Ok(LoadedCheckpoint {
            learner,
            trained_through: Some(state.trained_through),
            task: Some(state.task),
            seed: Some(state.seed),
        })
    } else if path.is_file() {
        Ok(LoadedCheckpoint {
            learner: Learner::load_checkpoint(path, device)?,
            trained_through: None,
            task: None,
            seed: None,
        })
    } else {
        Err(missing())
    }
}

/// [`load_checkpoint`]'s learner with the episodes it was trained through (if known).
pub fn load_learner(path: &Path, device: Device) -> RunResult<(Learner, Option<u32>)> {
    let loaded = load_checkpoint(path, device)?;
    Ok((loaded.learner, loaded.trained_through))
}

/// The learner file `state` names in `dir`, checked against its recorded SHA-256.
fn load_named_learner(dir: &Path, state: &RunState, device: Device) -> RunResult<Learner> {
    let name = Path::new(&state.learner_file);
    // The manifest names a file of its own folder, nothing else.
    if name.components().count() != 1 || name.file_name().is_none() {
        return Err(RunError::Checkpoint {
            path: dir.join("run.json"),
            reason: format!("learner file {:?} is not a file name", state.learner_file),
        });
    }
    let learner = Learner::load_checkpoint_verified(
        &dir.join(name),
        device,
        state.learner_sha256.as_deref(),
    )?;
    Ok(learner)
}

/// The learner of a fresh run, or the checkpoint's with its run state on `--resume`.
pub(crate) fn open_learner(
    options: &RunOptions,
    task: &str,
    shapes: &Shapes,
) -> RunResult<(Learner, Option<RunState>)> {
    let ckpt = checkpoint_dir(&options.out);
    let manifest = ckpt.join("run.json").exists();
    let replay = replay_path(&options.out).exists();
    let fresh = || -> RunResult<Learner> {
        Ok(Learner::new(
            options.config.clone(),
            shapes.clone(),
            options.device,
        )?)
    };
    if options.resume && !manifest {
        if replay {
            // Stopped before its first checkpoint: the learner it started with is the
            // fresh one of this seed and configuration, which catches up on the replay's
            // episodes as the resumed run goes.
            return Ok((fresh()?, None));
        }
        return Err(RunError::NoCheckpoint { path: ckpt });
    }
    if options.resume {
        let state = read_run_state(&ckpt).map_err(|e| unresumable(&ckpt, e))?;
        if state.task != task || state.seed != options.seed() {
            return Err(RunError::Checkpoint {
                path: ckpt,
                reason: format!(
                    "it belongs to task {} seed {}, not task {task} seed {}",
                    state.task,
                    state.seed,
                    options.seed()
                ),
            });
        }
        let learner =
            load_named_learner(&ckpt, &state, options.device).map_err(|e| unresumable(&ckpt, e))?;
        if learner.counters() != state.counters {
            return Err(RunError::Checkpoint {
                path: ckpt,
                reason: "learner file and run.json disagree".into(),
            });
        }
        Ok((learner, Some(state)))
    } else {
        // A checkpoint folder without a manifest and without a replay is what a crash in
        // the very first write can leave (orphan files only): not a run.
        if replay || manifest {
            return Err(RunError::RunExists {
                path: options.out.clone(),
            });
        }
        Ok((fresh()?, None))
    }
}

/// A checkpoint that cannot be resumed from, with how to recover.
fn unresumable(ckpt: &Path, cause: RunError) -> RunError {
    match cause {
        RunError::NoCheckpoint { .. } => cause,
        cause => RunError::Unresumable {
            path: ckpt.to_owned(),
            cause: Box::new(cause),
        },
    }
}
