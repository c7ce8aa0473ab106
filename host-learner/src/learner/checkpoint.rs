//! Checkpoints: every network (online and target), both optimisers' moments, the counters
//! and the random stream, in one file written atomically.
//!
//! The file is libtorch's named-tensor archive (`Tensor::save_multi`), so PyTorch can read
//! it too; the non-tensor state is a JSON document stored as a `uint8` tensor named
//! `meta`. It is written to a temporary file in the same folder, synced, and renamed over
//! the old checkpoint, so a crash leaves either the old or the new checkpoint, never half
//! of one.

use super::config::{LearnerConfig, Shapes};
use super::error::{LearnerError, Result};
use super::nets::sorted_variables;
use super::rng::{LearnerRng, RngState};
use super::update::{Counters, Learner};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::{Cursor, Write};
use std::path::Path;
use tch::{Device, Tensor};

/// Version of the checkpoint layout.
const FORMAT: u32 = 1;
const META: &str = "meta";

#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    format: u32,
    config: LearnerConfig,
    shapes: Shapes,
    counters: Counters,
    rng: RngState,
    actor_adam_steps: u64,
    critic_adam_steps: u64,
}

fn error(path: &Path, reason: impl Into<String>) -> LearnerError {
    LearnerError::Checkpoint {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

impl Learner {
    /// Named tensors of the whole learning state (shallow: they share storage with the
    /// learner, so copying into them restores it).
    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        let stores = [
            ("actor", &self.actor_vs),
            ("actor_target", &self.actor_target_vs),
            ("critic", &self.critic_vs),
            ("critic_target", &self.critic_target_vs),
        ];
        for (prefix, vs) in stores {
            for (name, t) in sorted_variables(vs) {
                out.push((format!("{prefix}/{name}"), t));
            }
        }
        for (prefix, opt) in [
            ("adam_actor", &self.actor_opt),
            ("adam_critic", &self.critic_opt),
        ] {
            for (name, t) in opt.state() {
                out.push((format!("{prefix}/{name}"), t));
            }
        }
        out
    }

    /// Writes the checkpoint to `path` atomically.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        let meta = Meta {
            format: FORMAT,
            config: self.config().clone(),
            shapes: self.shapes().clone(),
            counters: self.counters,
            rng: self.rng.state(),
            actor_adam_steps: self.actor_opt.steps(),
            critic_adam_steps: self.critic_opt.steps(),
        };
        let json = serde_json::to_vec(&meta).map_err(|e| error(path, e.to_string()))?;
        let mut named: Vec<(String, Tensor)> = self
            .state_tensors()
            .into_iter()
            .map(|(name, t)| (name, t.to_device(Device::Cpu)))
            .collect();
        named.push((META.to_owned(), Tensor::from_slice(&json)));
        let mut bytes = Vec::new();
        Tensor::save_multi_to_stream(&named, &mut bytes)?;

        let io = |source| LearnerError::Io {
            path: path.to_owned(),
            source,
        };
        let name = path
            .file_name()
            .ok_or_else(|| error(path, "the path names no file"))?
            .to_string_lossy();
        let tmp = path.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
        let written = (|| {
            let mut file = std::fs::File::create(&tmp)?;
            file.write_all(&bytes)?;
            file.sync_all()?;
            std::fs::rename(&tmp, path)
        })();
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(io(e));
        }
        // The rename is durable once the folder's entry is; not every platform lets a
        // folder be synced, and the data itself is already on disk.
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
            && let Ok(d) = std::fs::File::open(dir)
        {
            let _ = d.sync_all();
        }
        Ok(())
    }

    /// A learner on `device` in exactly the state [`Learner::save_checkpoint`] wrote.
    pub fn load_checkpoint(path: &Path, device: Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| LearnerError::Io {
            path: path.to_owned(),
            source,
        })?;
        let tensors: HashMap<String, Tensor> = Tensor::load_multi_from_stream(Cursor::new(bytes))
            .map_err(|e| error(path, e.to_string()))?
            .into_iter()
            .collect();
        let meta = tensors
            .get(META)
            .ok_or_else(|| error(path, "no `meta` entry"))?;
        let json = Vec::<u8>::try_from(meta).map_err(|e| error(path, e.to_string()))?;
        let meta: Meta = serde_json::from_slice(&json).map_err(|e| error(path, e.to_string()))?;
        if meta.format != FORMAT {
            return Err(error(
                path,
                format!("format {} (this build reads {FORMAT})", meta.format),
            ));
        }
        let mut learner = Learner::new(meta.config, meta.shapes, device)?;
        let targets = learner.state_tensors();
        tch::no_grad(|| -> Result<()> {
            for (name, mut dst) in targets {
                let src = tensors
                    .get(&name)
                    .ok_or_else(|| error(path, format!("missing tensor `{name}`")))?;
                if src.size() != dst.size() {
                    return Err(error(
                        path,
                        format!("`{name}` is {:?}, expected {:?}", src.size(), dst.size()),
                    ));
                }
                dst.copy_(src);
            }
            Ok(())
        })?;
        learner.counters = meta.counters;
        learner.rng =
            LearnerRng::from_state(&meta.rng).ok_or_else(|| error(path, "malformed RNG state"))?;
        learner.actor_opt.set_steps(meta.actor_adam_steps);
        learner.critic_opt.set_steps(meta.critic_adam_steps);
        Ok(learner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::batch::Batch;
    use crate::learner::test_support::{tiny_learner, tiny_shapes};

    fn same_state(a: &Learner, b: &Learner) {
        let (sa, sb) = (a.state_tensors(), b.state_tensors());
        assert_eq!(sa.len(), sb.len());
        for ((na, ta), (nb, tb)) in sa.iter().zip(&sb) {
            assert_eq!(na, nb);
            assert!(ta.equal(tb), "{na} differs");
        }
        assert_eq!(a.counters(), b.counters());
        assert_eq!(a.rng.state(), b.rng.state());
        assert_eq!(a.actor_opt.steps(), b.actor_opt.steps());
        assert_eq!(a.critic_opt.steps(), b.critic_opt.steps());
    }

    #[test]
    fn a_checkpoint_restores_the_exact_state_and_training_goes_on_identically() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.ckpt");
        let shapes = tiny_shapes();
        let mut a = tiny_learner();
        for _ in 0..7 {
            let batch = Batch::synthetic(&shapes, 8, a.rng_mut(), Device::Cpu);
            a.iterate(&batch);
        }
        a.save_checkpoint(&path).expect("save");
        let mut b = Learner::load_checkpoint(&path, Device::Cpu).expect("load");
        same_state(&a, &b);
        assert_eq!(b.counters().critic_steps, 7);
        assert_eq!(b.counters().actor_steps, 1);
        // Adam's moments and the random stream came back too: the next steps agree exactly.
        for _ in 0..3 {
            let batch_a = Batch::synthetic(&shapes, 8, a.rng_mut(), Device::Cpu);
            let batch_b = Batch::synthetic(&shapes, 8, b.rng_mut(), Device::Cpu);
            assert_eq!(a.iterate(&batch_a), b.iterate(&batch_b));
        }
        same_state(&a, &b);
        // Saving over an existing checkpoint leaves no temporary file behind.
        a.save_checkpoint(&path).expect("save again");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("list")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, ["learner.ckpt"]);
    }

    #[test]
    fn bad_checkpoints_are_errors() {
        let dir = tempfile::tempdir().expect("temp dir");
        let missing = Learner::load_checkpoint(&dir.path().join("none"), Device::Cpu);
        assert!(matches!(missing, Err(LearnerError::Io { .. })));
        let garbage = dir.path().join("garbage.ckpt");
        std::fs::write(&garbage, b"not a checkpoint").expect("write");
        assert!(Learner::load_checkpoint(&garbage, Device::Cpu).is_err());
        // Tensors without the meta entry.
        let bare = dir.path().join("bare.ckpt");
        Tensor::save_multi(&[("x", &Tensor::from_slice(&[1f32]))], &bare).expect("save");
        let err = Learner::load_checkpoint(&bare, Device::Cpu).expect_err("no meta");
        assert!(err.to_string().contains("meta"), "{err}");
    }
}
