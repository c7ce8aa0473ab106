//! A run's folder: where its replay store, checkpoint and report live, how files in it are
//! written (atomically), and what a killed process left behind.
//!
//! ```text
//! <out>/replay.sqlite     every episode's transitions (durable; a kill loses at most one)
//! <out>/checkpoint/       run.json and the learner file it names (super::checkpoint)
//! <out>/report.json       the evaluation points, also report.csv and learning_curve.png
//! <out>/.lock             held by the one process using the folder, its pid inside
//! ```

use super::{RunError, RunResult};
use host_learner::learner::{EpisodeId, ReplayStore, Shapes};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// `<out>/checkpoint`.
pub fn checkpoint_dir(out: &Path) -> PathBuf {
    out.join("checkpoint")
}

/// `<out>/replay.sqlite`.
pub fn replay_path(out: &Path) -> PathBuf {
    out.join("replay.sqlite")
}

/// Creates the run folder and checks, before any work, that it is writable.
pub(crate) fn prepare_out(out: &Path) -> RunResult<()> {
    std::fs::create_dir_all(out).map_err(|source| RunError::OutDir {
        path: out.to_owned(),
        source,
    })?;
    write_atomically(&out.join(".writable"), b"")?;
    let _ = std::fs::remove_file(out.join(".writable"));
    Ok(())
}

/// The run folder's advisory lock, held until dropped: one process per folder, so that a
/// second one cannot append to the same replay or remove the first one's temporary files.
#[derive(Debug)]
pub struct FolderLock {
    _file: std::fs::File,
}

/// Takes `<out>/.lock` (an exclusive advisory lock: `flock` on Unix, released by the
/// kernel when the process ends, a `kill -9` included) and writes this process's pid
/// into it. Held by another process: [`RunError::FolderInUse`] with the pid it wrote.
pub fn lock_folder(out: &Path) -> RunResult<FolderLock> {
    let path = out.join(".lock");
    let io = |source| RunError::OutDir {
        path: path.clone(),
        source,
    };
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            // The holder writes its pid right after it locks; a short, bounded read.
            let mut text = String::new();
            let _ = (&mut file).take(32).read_to_string(&mut text);
            return Err(RunError::FolderInUse {
                path: out.to_owned(),
                pid: text.trim().parse().ok(),
            });
        }
        Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
    }
    file.set_len(0).map_err(io)?;
    file.write_all(format!("{}\n", std::process::id()).as_bytes())
        .map_err(io)?;
    file.sync_all().map_err(io)?;
    Ok(FolderLock { _file: file })
}

/// Writes `bytes` to `path` through a temporary file that is synced and renamed over it.
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> RunResult<()> {
    let io = |source| RunError::OutDir {
        path: path.to_owned(),
        source,
    };
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    let mut file = std::fs::File::create(&tmp).map_err(io)?;
    file.write_all(bytes).map_err(io)?;
    file.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    if let Some(dir) = path.parent()
        && let Ok(d) = std::fs::File::open(dir)
    {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Removes temporary files a killed process left in `dir` (`*.tmp-PID` of a process that
/// is no longer running, `*.partial` of the report), so a resumed run starts clean.
pub(crate) fn remove_orphan_temps(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let orphan = match name.rsplit_once(".tmp-") {
            Some((_, pid)) if !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()) => {
                pid != std::process::id().to_string() && !Path::new("/proc").join(pid).exists()
            }
            _ => name.ends_with(".partial"),
        };
        if orphan && entry.file_type().is_ok_and(|t| t.is_file()) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// The replay store and the episodes it already holds, which must cover what the
/// checkpoint was trained through.
pub(crate) fn open_replay(
    file: &Path,
    shapes: &Shapes,
    trained_through: u32,
    ckpt: &Path,
) -> RunResult<(ReplayStore, Vec<EpisodeId>)> {
    let replay = ReplayStore::open(file, shapes)?;
    let stored = stored_covering(&replay, trained_through, ckpt)?;
    Ok((replay, stored))
}

/// The episodes `replay` holds, which must cover what the checkpoint in `ckpt` was trained
/// through.
pub(crate) fn stored_covering(
    replay: &ReplayStore,
    trained_through: u32,
    ckpt: &Path,
) -> RunResult<Vec<EpisodeId>> {
    let stored: Vec<EpisodeId> = replay.episodes()?.into_iter().map(|e| e.id).collect();
    if (stored.len() as u64) < u64::from(trained_through) {
        return Err(RunError::Checkpoint {
            path: ckpt.to_owned(),
            reason: format!(
                "trained through {trained_through} episodes, the replay holds only {}",
                stored.len()
            ),
        });
    }
    Ok(stored)
}
