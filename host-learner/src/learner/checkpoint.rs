//! Checkpoints: every network (online and target), both optimisers' moments, the counters
//! and the random stream, in one file written atomically.
//!
//! The file is libtorch's named-tensor archive (`Tensor::save_multi`), so PyTorch can read
//! it too; the non-tensor state is a JSON document stored as a `uint8` tensor named
//! `meta`. It is written to a temporary file in the same folder, synced, and renamed over
//! the old checkpoint, so a crash leaves either the old or the new checkpoint, never half
//! of one.
//!
//! **Integrity.** Every tensor is checked to be finite before a checkpoint is written (a
//! learner whose weights went NaN is refused with [`LearnerError::NonFinite`] instead of
//! overwriting good weights) and again when one is loaded. [`Learner::save_checkpoint`]
//! reads the file back and returns its SHA-256; a run records it in its manifest
//! (`checkpoint/run.json`) and [`Learner::load_checkpoint_verified`] checks it before
//! parsing. Every file also carries a checksum of its own (format 2), so a bare learner
//! file (no manifest, such as `serve --learn`'s `learner.pt`) proves its contents too: the
//! `digest` entry is the SHA-256 of the metadata document and of every tensor (name, kind,
//! shape and bytes, in name order), recomputed on load before anything is allocated for
//! the learner. Loading then checks the structure (every tensor present with the
//! configured shape), the metadata's sizes against the memory ceilings, and the finiteness
//! of every tensor. A file written before the checksum (format 1) loads only with the
//! SHA-256 its run's manifest records.

use super::config::{LearnerConfig, Shapes};
use super::error::{LearnerError, Result, first_line};
use super::nets::sorted_variables;
use super::rng::{LearnerRng, RngState};
use super::update::{Counters, Learner};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::{Cursor, Write};
use std::path::Path;
use tch::{Device, Tensor};

/// Version of the checkpoint layout: 2 carries [`DIGEST`].
const FORMAT: u32 = 2;
/// The layout before [`DIGEST`]: loaded only with a manifest's SHA-256.
const FORMAT_WITHOUT_DIGEST: u32 = 1;
const META: &str = "meta";
/// The entry holding [`content_digest`] (`uint8 [32]`).
const DIGEST: &str = "digest";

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

    /// Writes the checkpoint to `path` atomically (the temporary file is read back and
    /// checked before it replaces the old one) and returns the SHA-256
    /// (lowercase hex) of what is on disk. Refused with [`LearnerError::NonFinite`],
    /// before anything is written, if any weight or optimiser moment is NaN or infinite.
    pub fn save_checkpoint(&self, path: &Path) -> Result<String> {
        for (name, t) in self.state_tensors() {
            check_finite(&t, || format!("`{name}` of the learner about to be saved"))?;
        }
        let meta = Meta {
            format: FORMAT,
            config: self.config().to_config(),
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
        let digest = content_digest(&json, named.iter().map(|(n, t)| (n.as_str(), t)))?;
        named.push((META.to_owned(), Tensor::from_slice(&json)));
        named.push((DIGEST.to_owned(), Tensor::from_slice(&digest)));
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
        let expected = sha256_hex(&bytes);
        // The old file is replaced only by a new one read back whole from the disk.
        let written = (|| {
            let mut file = std::fs::File::create(&tmp)?;
            file.write_all(&bytes)?;
            file.sync_all()?;
            std::fs::read(&tmp)
        })();
        let actual = match written {
            Ok(back) => sha256_hex(&back),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                return Err(io(e));
            }
        };
        if actual != expected {
            let _ = std::fs::remove_file(&tmp);
            return Err(LearnerError::Checksum {
                path: tmp,
                expected,
                actual,
            });
        }
        if let Err(e) = std::fs::rename(&tmp, path) {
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
        Ok(expected)
    }

    /// A learner on `device` in exactly the state [`Learner::save_checkpoint`] wrote.
    /// Without a recorded checksum to compare, the file's structure, sizes and the
    /// finiteness of every tensor are what is checked.
    pub fn load_checkpoint(path: &Path, device: Device) -> Result<Self> {
        Self::load_checkpoint_verified(path, device, None)
    }

    /// [`Learner::load_checkpoint`], first checking the file's SHA-256 against `sha256`
    /// (lowercase hex, as [`Learner::save_checkpoint`] returned it) where one is given.
    pub fn load_checkpoint_verified(
        path: &Path,
        device: Device,
        sha256: Option<&str>,
    ) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| LearnerError::Io {
            path: path.to_owned(),
            source,
        })?;
        if let Some(expected) = sha256 {
            let actual = sha256_hex(&bytes);
            if !actual.eq_ignore_ascii_case(expected) {
                return Err(LearnerError::Checksum {
                    path: path.to_owned(),
                    expected: expected.to_owned(),
                    actual,
                });
            }
        }
        let tensors: HashMap<String, Tensor> = Tensor::load_multi_from_stream(Cursor::new(bytes))
            .map_err(|e| error(path, first_line(&e.to_string())))?
            .into_iter()
            .collect();
        let meta = tensors
            .get(META)
            .ok_or_else(|| error(path, "no `meta` entry"))?;
        let json =
            Vec::<u8>::try_from(meta).map_err(|e| error(path, first_line(&e.to_string())))?;
        let meta: Meta = serde_json::from_slice(&json).map_err(|e| error(path, e.to_string()))?;
        match (meta.format, tensors.get(DIGEST)) {
            (FORMAT, Some(stored)) => {
                let stored = Vec::<u8>::try_from(stored)
                    .map_err(|e| error(path, first_line(&e.to_string())))?;
                let entries = tensors
                    .iter()
                    .filter(|(n, _)| n.as_str() != META && n.as_str() != DIGEST)
                    .map(|(n, t)| (n.as_str(), t));
                if stored != content_digest(&json, entries)? {
                    return Err(error(
                        path,
                        "its contents do not match the checksum it carries",
                    ));
                }
            }
            (FORMAT, None) => {
                return Err(error(
                    path,
                    format!("format {FORMAT} without its `{DIGEST}` entry"),
                ));
            }
            (FORMAT_WITHOUT_DIGEST, _) if sha256.is_some() => {}
            (FORMAT_WITHOUT_DIGEST, _) => {
                return Err(error(
                    path,
                    "written without a checksum of its own (format 1): load it through its \
                     run's checkpoint folder, whose run.json records one",
                ));
            }
            (other, _) => {
                return Err(error(
                    path,
                    format!("format {other} (this build reads {FORMAT})"),
                ));
            }
        }
        // The sizes come from the file: checked against their ceilings and the memory
        // budget (by `Learner::new`) before anything is allocated for them.
        let mut learner = meta
            .config
            .validate()
            .and_then(|config| Learner::new(config, meta.shapes, device))
            .map_err(|e| match e {
                LearnerError::InvalidConfig { .. } | LearnerError::Shape { .. } => {
                    error(path, format!("its metadata: {e}"))
                }
                e => e,
            })?;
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
                check_finite(src, || format!("`{name}` of checkpoint {}", path.display()))?;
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

/// The SHA-256 of a checkpoint's metadata document `json` and its `tensors` (each one's
/// name, kind, shape and bytes, in name order): what the [`DIGEST`] entry holds.
fn content_digest<'t>(
    json: &[u8],
    tensors: impl Iterator<Item = (&'t str, &'t Tensor)>,
) -> Result<[u8; 32]> {
    let mut sorted: Vec<(&str, &Tensor)> = tensors.collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut h = Sha256::new();
    h.update(b"smoothrl checkpoint 2\0");
    h.update((json.len() as u64).to_le_bytes());
    h.update(json);
    let mut bytes = Vec::new();
    for (name, t) in sorted {
        let t = t.f_to_device(Device::Cpu)?.f_contiguous()?;
        let kind = t.f_kind()?;
        let numel = t.numel();
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update(format!("{kind:?}").as_bytes());
        let size = t.size();
        h.update((size.len() as u64).to_le_bytes());
        for d in size {
            h.update(d.to_le_bytes());
        }
        bytes.clear();
        bytes.resize(numel * kind.elt_size_in_bytes(), 0);
        t.f_copy_data_u8(&mut bytes, numel)?;
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    Ok(h.finalize().into())
}

/// The SHA-256 of `bytes` in lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// [`LearnerError::NonFinite`] (naming `what`) if any element of `t` is NaN or infinite.
fn check_finite(t: &Tensor, what: impl FnOnce() -> String) -> Result<()> {
    if !t.is_floating_point() || t.numel() == 0 {
        return Ok(());
    }
    let finite = t.f_isfinite()?.f_all()?.f_int64_value(&[])? != 0;
    if finite {
        return Ok(());
    }
    let bad = t.f_isfinite()?.f_logical_not()?;
    let value = t.f_masked_select(&bad)?.f_double_value(&[0])? as f32;
    Err(LearnerError::NonFinite {
        what: what(),
        value,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::batch::Batch;
    use crate::learner::test_support::{tiny_learner, tiny_shapes};

    /// Recomputes the `digest` entry of an archive edited by a test, so that the checks
    /// behind the checksum are what the test meets (a crafted file with a valid checksum).
    fn reseal(tensors: &mut [(String, Tensor)]) {
        let json = tensors
            .iter()
            .find(|(n, _)| n == META)
            .map(|(_, t)| Vec::<u8>::try_from(t).expect("bytes"))
            .expect("meta");
        let digest = content_digest(
            &json,
            tensors
                .iter()
                .filter(|(n, _)| n != META && n != DIGEST)
                .map(|(n, t)| (n.as_str(), t)),
        )
        .expect("digest");
        let entry = tensors
            .iter_mut()
            .find(|(n, _)| n == DIGEST)
            .expect("digest entry");
        entry.1 = Tensor::from_slice(&digest);
    }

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
    fn non_finite_weights_are_never_saved_and_never_loaded() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.ckpt");
        let learner = tiny_learner();
        let good_sha = learner.save_checkpoint(&path).expect("save");
        let good = std::fs::read(&path).expect("read");
        assert_eq!(sha256_hex(&good), good_sha);

        // Weights gone NaN: refused before anything is written; the good file stays.
        let (name, mut t) = learner
            .state_tensors()
            .into_iter()
            .find(|(n, _)| n.starts_with("critic/"))
            .expect("a critic tensor");
        let kept = t.copy();
        tch::no_grad(|| {
            let _ = t.fill_(f64::NAN);
        });
        let err = learner.save_checkpoint(&path).expect_err("NaN weights");
        assert!(
            matches!(err, LearnerError::NonFinite { ref what, .. } if what.contains(&name)),
            "{err}"
        );
        assert_eq!(std::fs::read(&path).expect("read"), good, "untouched");
        tch::no_grad(|| t.copy_(&kept));

        // A file whose archive holds an infinite tensor is refused on load.
        let mut tensors = Tensor::load_multi(&path).expect("archive");
        let victim = tensors
            .iter_mut()
            .find(|(n, _)| n.starts_with("actor/"))
            .expect("an actor tensor");
        victim.1 = victim.1.fill(f64::INFINITY);
        reseal(&mut tensors);
        let poisoned = dir.path().join("poisoned.ckpt");
        Tensor::save_multi(&tensors, &poisoned).expect("save archive");
        let err = Learner::load_checkpoint(&poisoned, Device::Cpu).expect_err("inf weights");
        assert!(matches!(err, LearnerError::NonFinite { .. }), "{err}");
    }

    #[test]
    fn sizes_in_a_checkpoint_are_checked_before_anything_is_allocated() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.ckpt");
        tiny_learner().save_checkpoint(&path).expect("save");
        let tensors = Tensor::load_multi(&path).expect("archive");
        for (key, value) in [
            ("critics", 100_000u64),
            ("hidden_layers", 100_000_000),
            ("hidden_width", 1 << 62),
        ] {
            let mut tensors: Vec<(String, Tensor)> =
                tensors.iter().map(|(n, t)| (n.clone(), t.copy())).collect();
            let meta = tensors
                .iter_mut()
                .find(|(n, _)| n == META)
                .expect("meta entry");
            let json = Vec::<u8>::try_from(&meta.1).expect("bytes");
            let mut doc: serde_json::Value = serde_json::from_slice(&json).expect("json");
            doc["config"][key] = value.into();
            meta.1 = Tensor::from_slice(&serde_json::to_vec(&doc).expect("json"));
            reseal(&mut tensors);
            let edited = dir.path().join(format!("{key}.ckpt"));
            Tensor::save_multi(&tensors, &edited).expect("save archive");
            let err = Learner::load_checkpoint(&edited, Device::Cpu).expect_err(key);
            assert!(
                matches!(err, LearnerError::Checkpoint { ref reason, .. } if reason.contains(key)),
                "{key}: {err}"
            );
        }
    }

    #[test]
    fn a_recorded_checksum_catches_a_flipped_bit() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.ckpt");
        let sha = tiny_learner().save_checkpoint(&path).expect("save");
        Learner::load_checkpoint_verified(&path, Device::Cpu, Some(&sha)).expect("verified");
        let mut bytes = std::fs::read(&path).expect("read");
        let middle = bytes.len() / 2;
        bytes[middle] ^= 0x10;
        std::fs::write(&path, &bytes).expect("write");
        let err = Learner::load_checkpoint_verified(&path, Device::Cpu, Some(&sha))
            .expect_err("flipped bit");
        assert!(matches!(err, LearnerError::Checksum { .. }), "{err}");
    }

    #[test]
    fn a_bare_learner_file_proves_its_contents_every_flip_found_or_harmless() {
        use rand::{Rng, SeedableRng};
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.pt");
        let mut learner = tiny_learner();
        let shapes = tiny_shapes();
        for _ in 0..3 {
            let batch = Batch::synthetic(&shapes, 8, learner.rng_mut(), Device::Cpu);
            learner.iterate(&batch);
        }
        learner.save_checkpoint(&path).expect("save");
        let original = std::fs::read(&path).expect("read");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (mut detected, mut harmless) = (0, 0);
        for trial in 0..40 {
            let mut bytes = original.clone();
            let len = rng.gen_range(1..=16usize);
            let at = rng.gen_range(0..bytes.len() - len);
            for b in &mut bytes[at..at + len] {
                *b ^= rng.gen_range(1..=255u8);
            }
            let file = dir.path().join(format!("flip-{trial}.pt"));
            std::fs::write(&file, &bytes).expect("write");
            match Learner::load_checkpoint(&file, Device::Cpu) {
                Err(_) => detected += 1,
                Ok(back) => {
                    // Padding and other bytes the archive does not read: the same state.
                    same_state(&learner, &back);
                    harmless += 1;
                }
            }
            std::fs::remove_file(&file).expect("remove");
        }
        eprintln!(
            "{} bytes: {detected} flips detected, {harmless} changed nothing loaded",
            original.len()
        );
        assert!(detected > 20, "{detected} of 40");
    }

    #[test]
    fn a_file_without_its_own_checksum_loads_only_with_a_recorded_one() {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("learner.pt");
        tiny_learner().save_checkpoint(&path).expect("save");
        // The layout before the checksum: format 1, no `digest` entry.
        let mut tensors: Vec<(String, Tensor)> = Tensor::load_multi(&path)
            .expect("archive")
            .into_iter()
            .filter(|(n, _)| n != DIGEST)
            .collect();
        let meta = tensors
            .iter_mut()
            .find(|(n, _)| n == META)
            .expect("meta entry");
        let mut doc: serde_json::Value =
            serde_json::from_slice(&Vec::<u8>::try_from(&meta.1).expect("bytes")).expect("json");
        doc["format"] = 1.into();
        meta.1 = Tensor::from_slice(&serde_json::to_vec(&doc).expect("json"));
        let old = dir.path().join("old.pt");
        Tensor::save_multi(&tensors, &old).expect("save archive");
        let err = Learner::load_checkpoint(&old, Device::Cpu).expect_err("no checksum");
        assert!(err.to_string().contains("without a checksum"), "{err}");
        let sha = sha256_hex(&std::fs::read(&old).expect("read"));
        Learner::load_checkpoint_verified(&old, Device::Cpu, Some(&sha)).expect("with run.json's");
        // Format 2 without its entry is refused, with or without a recorded checksum.
        doc["format"] = 2.into();
        let meta = tensors
            .iter_mut()
            .find(|(n, _)| n == META)
            .expect("meta entry");
        meta.1 = Tensor::from_slice(&serde_json::to_vec(&doc).expect("json"));
        Tensor::save_multi(&tensors, &old).expect("save archive");
        let sha = sha256_hex(&std::fs::read(&old).expect("read"));
        let err = Learner::load_checkpoint_verified(&old, Device::Cpu, Some(&sha))
            .expect_err("no digest");
        assert!(err.to_string().contains("without its `digest`"), "{err}");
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
