//! A robot host's durable outbox: every finished episode is a file here until the learner
//! acknowledges it, so nothing a host finished is lost while its disk survives.
//!
//! * `<seq>.episode`: the episode's [`EpisodeMessage`] body, then its SHA-256 (a damaged
//!   file is found before it is sent). Written to a temporary name, synced, renamed and the
//!   folder synced: a `kill -9` leaves the whole file or none.
//! * `next`: the next sequence number, written (the same way) after the episode file, so a
//!   sequence number is never given twice, even once its file is acknowledged and gone.
//! * `refused/`: episodes the learner refused for good, kept for a person to look at.
//! * `ledger`: one line per finished episode, `<seq> <sha256 of its body>`, appended after
//!   its file is in place (and completed from the files when the outbox opens): what the
//!   host finished, to compare with what the learner stored.

use super::wire::{EpisodeMessage, decode, encode, hex, sha256};
use std::fs;
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

/// An outbox error.
#[derive(Debug, thiserror::Error)]
pub enum OutboxError {
    /// A file operation failed.
    #[error("outbox {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file that is not what the outbox wrote.
    #[error("outbox file {path} is damaged: {reason}")]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

type Result<T> = std::result::Result<T, OutboxError>;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> OutboxError + '_ {
    move |source| OutboxError::Io {
        path: path.to_owned(),
        source,
    }
}

/// An episode waiting for its acknowledgement: its sequence number and body.
pub type Pending = (u64, Vec<u8>);

/// The outbox in one folder.
#[derive(Debug)]
pub struct Outbox {
    dir: PathBuf,
    next: u64,
}

impl Outbox {
    /// Opens (or creates) the outbox in `dir`, after a crash too: leftover temporary files
    /// are removed.
    pub fn open(dir: &Path) -> Result<Self> {
        fs::create_dir_all(dir.join("refused")).map_err(io(dir))?;
        let mut next = 1;
        for entry in fs::read_dir(dir).map_err(io(dir))? {
            let entry = entry.map_err(io(dir))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(".tmp-") {
                let _ = fs::remove_file(entry.path());
            } else if let Some(seq) = seq_of(&name) {
                next = next.max(seq + 1);
            }
        }
        let outbox_ledger = read_ledger(dir)?;
        let mut missing = Vec::new();
        for entry in fs::read_dir(dir).map_err(io(dir))? {
            let entry = entry.map_err(io(dir))?;
            if let Some(seq) = seq_of(&entry.file_name().to_string_lossy())
                && !outbox_ledger.iter().any(|(s, _)| *s == seq)
            {
                missing.push(seq);
            }
        }
        missing.sort_unstable();
        let next_file = dir.join("next");
        if next_file.exists() {
            let text = fs::read_to_string(&next_file).map_err(io(&next_file))?;
            let stored: u64 = text.trim().parse().map_err(|_| OutboxError::Damaged {
                path: next_file.clone(),
                reason: format!("{text:?} is not a sequence number"),
            })?;
            next = next.max(stored);
        }
        let outbox = Self {
            dir: dir.to_owned(),
            next,
        };
        // A crash between an episode's file and its ledger line: the line now.
        for seq in missing {
            if let Ok(body) = outbox.read(seq) {
                outbox.append_ledger(seq, &sha256(&body))?;
            }
        }
        Ok(outbox)
    }

    /// Every episode this host finished, by sequence number, with the SHA-256 of its body
    /// (the content hash the learner stores).
    pub fn ledger(&self) -> Result<Vec<(u64, [u8; 32])>> {
        read_ledger(&self.dir)
    }

    fn append_ledger(&self, seq: u64, hash: &[u8; 32]) -> Result<()> {
        let path = self.dir.join("ledger");
        let mut file = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        // After a torn last line (a crash inside an append), a line of its own.
        let len = file.metadata().map_err(io(&path))?.len();
        let torn = len > 0 && {
            let mut last = [0u8; 1];
            let mut reader = fs::File::open(&path).map_err(io(&path))?;
            reader
                .seek(std::io::SeekFrom::Start(len - 1))
                .and_then(|_| reader.read_exact(&mut last))
                .map_err(io(&path))?;
            last[0] != b'\n'
        };
        let line = format!("{}{seq} {}\n", if torn { "\n" } else { "" }, hex(hash));
        file.write_all(line.as_bytes()).map_err(io(&path))?;
        file.sync_all().map_err(io(&path))
    }

    /// The sequence number the next episode gets.
    pub fn next_seq(&self) -> u64 {
        self.next
    }

    /// Makes `episode` (whose `seq` must be [`Outbox::next_seq`]) durable; returns its body.
    pub fn push(&mut self, episode: &EpisodeMessage) -> Result<Vec<u8>> {
        if episode.seq != self.next {
            return Err(OutboxError::Damaged {
                path: self.dir.clone(),
                reason: format!("episode {} pushed, {} is next", episode.seq, self.next),
            });
        }
        let body = encode(episode);
        let mut file = body.clone();
        file.extend_from_slice(&sha256(&body));
        self.write_atomically(&self.file(episode.seq), &file)?;
        self.append_ledger(episode.seq, &sha256(&body))?;
        self.next += 1;
        self.write_atomically(&self.dir.join("next"), self.next.to_string().as_bytes())?;
        Ok(body)
    }

    /// Every episode not yet acknowledged, by sequence number: its body, checked against
    /// its SHA-256 and decoded. A damaged file is moved to `refused/` and reported in the
    /// second list.
    pub fn pending(&self) -> Result<(Vec<Pending>, Vec<OutboxError>)> {
        let mut seqs = Vec::new();
        for entry in fs::read_dir(&self.dir).map_err(io(&self.dir))? {
            let entry = entry.map_err(io(&self.dir))?;
            if let Some(seq) = seq_of(&entry.file_name().to_string_lossy()) {
                seqs.push(seq);
            }
        }
        seqs.sort_unstable();
        let mut good = Vec::new();
        let mut damaged = Vec::new();
        for seq in seqs {
            match self.read(seq) {
                Ok(body) => good.push((seq, body)),
                Err(e @ OutboxError::Damaged { .. }) => {
                    let _ = self.refuse(seq);
                    damaged.push(e);
                }
                Err(e) => return Err(e),
            }
        }
        Ok((good, damaged))
    }

    /// Episodes not yet acknowledged.
    pub fn len(&self) -> Result<usize> {
        let mut n = 0;
        for entry in fs::read_dir(&self.dir).map_err(io(&self.dir))? {
            let entry = entry.map_err(io(&self.dir))?;
            n += usize::from(seq_of(&entry.file_name().to_string_lossy()).is_some());
        }
        Ok(n)
    }

    /// Whether every episode is acknowledged.
    pub fn is_empty(&self) -> Result<bool> {
        Ok(self.len()? == 0)
    }

    /// The learner has `seq` durably: its file goes (a second time is nothing).
    pub fn acknowledged(&self, seq: u64) -> Result<()> {
        let file = self.file(seq);
        match fs::remove_file(&file) {
            Ok(()) => sync_dir(&self.dir),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(&file)(e)),
        }
    }

    /// The learner refused `seq` for good: its file moves to `refused/`.
    pub fn refuse(&self, seq: u64) -> Result<()> {
        let file = self.file(seq);
        let to = self.dir.join("refused").join(format!("{seq:012}.episode"));
        match fs::rename(&file, &to) {
            Ok(()) => sync_dir(&self.dir),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(&file)(e)),
        }
    }

    fn read(&self, seq: u64) -> Result<Vec<u8>> {
        let path = self.file(seq);
        let mut bytes = fs::read(&path).map_err(io(&path))?;
        let damaged = |reason: String| OutboxError::Damaged {
            path: path.clone(),
            reason,
        };
        let Some(split) = bytes.len().checked_sub(32) else {
            return Err(damaged(format!("{} bytes", bytes.len())));
        };
        let stored = bytes.split_off(split);
        if stored != sha256(&bytes) {
            return Err(damaged("its SHA-256 does not match".into()));
        }
        let episode: EpisodeMessage = decode(&bytes).map_err(|e| damaged(e.to_string()))?;
        if episode.seq != seq {
            return Err(damaged(format!("it holds episode {}", episode.seq)));
        }
        Ok(bytes)
    }

    fn file(&self, seq: u64) -> PathBuf {
        self.dir.join(format!("{seq:012}.episode"))
    }

    fn write_atomically(&self, path: &Path, bytes: &[u8]) -> Result<()> {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let tmp = self.dir.join(format!(".tmp-{name}"));
        let mut file = fs::File::create(&tmp).map_err(io(&tmp))?;
        file.write_all(bytes).map_err(io(&tmp))?;
        file.sync_all().map_err(io(&tmp))?;
        drop(file);
        fs::rename(&tmp, path).map_err(io(path))?;
        sync_dir(&self.dir)
    }
}

/// The ledger's entries; a torn last line (a crash inside the append) is left out.
fn read_ledger(dir: &Path) -> Result<Vec<(u64, [u8; 32])>> {
    let path = dir.join("ledger");
    let text = match fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(&path)(e)),
    };
    let mut out: Vec<(u64, [u8; 32])> = Vec::new();
    for line in text.lines() {
        let parsed = line.split_once(' ').and_then(|(seq, h)| {
            let seq: u64 = seq.parse().ok()?;
            if h.len() != 64 {
                return None;
            }
            let mut hash = [0u8; 32];
            for (i, b) in hash.iter_mut().enumerate() {
                *b = u8::from_str_radix(h.get(2 * i..2 * i + 2)?, 16).ok()?;
            }
            Some((seq, hash))
        });
        if let Some(entry) = parsed
            && !out.iter().any(|(s, _)| *s == entry.0)
        {
            out.push(entry);
        }
    }
    out.sort_unstable_by_key(|e| e.0);
    Ok(out)
}

/// The sequence number of an outbox file name (`<seq>.episode`).
fn seq_of(name: &str) -> Option<u64> {
    name.strip_suffix(".episode")?.parse().ok()
}

fn sync_dir(dir: &Path) -> Result<()> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(dir))
}

#[cfg(test)]
mod tests {
    use super::*;
    use host_learner::learner::ActorVersion;
    use protocol::messages::Outcome;

    fn episode(seq: u64) -> EpisodeMessage {
        EpisodeMessage {
            host: "arm".into(),
            seq,
            snapshot: ActorVersion::default(),
            config: [0; 32],
            task: "toss".into(),
            configuration: 1,
            seed: 9,
            outcome: Outcome::Success,
            interventions: 0,
            transitions: Vec::new(),
        }
    }

    #[test]
    fn episodes_stay_until_acknowledged_and_numbers_are_never_reused() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut outbox = Outbox::open(dir.path()).expect("open");
        for seq in 1..=3 {
            outbox.push(&episode(seq)).expect("push");
        }
        assert!(outbox.push(&episode(7)).is_err(), "out of sequence");
        outbox.acknowledged(2).expect("ack");
        outbox.acknowledged(2).expect("a second ack is nothing");
        outbox.acknowledged(3).expect("ack");
        // Reopened (as after a kill -9), with a leftover temporary file.
        std::fs::write(dir.path().join(".tmp-000000000004.episode"), b"half").expect("tmp");
        let outbox = Outbox::open(dir.path()).expect("reopen");
        assert_eq!(
            outbox.next_seq(),
            4,
            "3 was acknowledged and gone, yet not reused"
        );
        let (pending, damaged) = outbox.pending().expect("pending");
        assert!(damaged.is_empty());
        assert_eq!(pending.len(), 1);
        assert_eq!(pending[0].0, 1);
        let decoded: EpisodeMessage = decode(&pending[0].1).expect("decodes");
        assert_eq!(decoded, episode(1));
        assert!(!dir.path().join(".tmp-000000000004.episode").exists());
        // The ledger still lists every finished episode, acknowledged or not.
        let ledger = outbox.ledger().expect("ledger");
        assert_eq!(ledger.iter().map(|e| e.0).collect::<Vec<_>>(), [1, 2, 3]);
        assert_eq!(ledger[0].1, sha256(&pending[0].1));
    }

    #[test]
    fn a_crash_before_the_ledger_line_is_mended_when_the_outbox_opens() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut outbox = Outbox::open(dir.path()).expect("open");
        outbox.push(&episode(1)).expect("push");
        outbox.push(&episode(2)).expect("push");
        // The second line lost (and a torn one in its place).
        let ledger = dir.path().join("ledger");
        let text = std::fs::read_to_string(&ledger).expect("ledger");
        let first = text.lines().next().expect("a line");
        std::fs::write(&ledger, format!("{first}\n2 ab")).expect("write");
        let outbox = Outbox::open(dir.path()).expect("reopen");
        let entries = outbox.ledger().expect("ledger");
        assert_eq!(entries.iter().map(|e| e.0).collect::<Vec<_>>(), [1, 2]);
    }

    #[test]
    fn a_damaged_file_is_set_aside_and_the_rest_still_sent() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut outbox = Outbox::open(dir.path()).expect("open");
        outbox.push(&episode(1)).expect("push");
        outbox.push(&episode(2)).expect("push");
        let file = dir.path().join("000000000001.episode");
        let mut bytes = std::fs::read(&file).expect("read");
        bytes[3] ^= 0x10;
        std::fs::write(&file, &bytes).expect("write");
        let (pending, damaged) = outbox.pending().expect("pending");
        assert_eq!(pending.iter().map(|p| p.0).collect::<Vec<_>>(), [2]);
        assert_eq!(damaged.len(), 1);
        assert!(damaged[0].to_string().contains("SHA-256"), "{}", damaged[0]);
        assert!(dir.path().join("refused/000000000001.episode").exists());
        assert_eq!(outbox.len().expect("len"), 1);
    }
}
