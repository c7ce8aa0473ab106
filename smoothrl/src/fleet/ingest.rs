//! The learner's side of delivery: a message from a host becomes a replay episode at most
//! once, or a verdict that says why not. No network here: the learner's Zenoh subscriber
//! hands each message in, and the verdict goes back in an acknowledgement.
//!
//! Order of checks: the tag (nothing unauthenticated is parsed), the body, the host named
//! in it against the topic's, the task and configuration against the learner's, every
//! transition, and then the origin: an id stored already with the same content hash is a
//! duplicate (acknowledged again, stored once), with another hash a refusal. The episode
//! and its origin are written in one transaction ([`ReplayStore::finish_episode_from`]).

use super::wire::{self, EpisodeMessage, Topics, Verdict, WireError};
use crate::run::TrainingEpisode;
use host_learner::learner::{
    ActorVersion, EpisodeId, EpisodeMeta, LearnerError, Origin, ReplayStore,
};
use protocol::auth::Key;
use std::collections::HashMap;

/// A message that cannot be acknowledged at all.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// Not on one of this fleet's episode topics.
    #[error("a message on {0}, not a host's episode topic")]
    Topic(String),
    /// Its tag, length or body is wrong.
    #[error("from {host}: {cause}")]
    Wire {
        /// The host the topic names.
        host: String,
        /// Why.
        cause: WireError,
    },
    /// The replay store failed (the episode is not stored; the host sends it again).
    #[error("storing an episode: {0}")]
    Store(#[from] LearnerError),
}

/// What became of one message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ingested {
    /// The host it came from.
    pub host: String,
    /// Its sequence number.
    pub seq: u64,
    /// The verdict the host is told.
    pub verdict: Verdict,
    /// The replay row of a newly stored episode (to train on).
    pub stored: Option<EpisodeId>,
    /// How a newly stored episode went (for a progress display).
    pub went: Option<TrainingEpisode>,
}

/// The ingest side of a fleet learner: its replay writer and what it checks against.
#[derive(Debug)]
pub struct Ingest {
    replay: ReplayStore,
    topics: Topics,
    key: Key,
    task: String,
    config: [u8; 32],
    /// The 1-based ingest index of every stored episode.
    index: HashMap<EpisodeId, u64>,
}

impl Ingest {
    /// Ingests into `replay` (a fleet store, [`ReplayStore::open_fleet`]) the episodes of
    /// `task` run with configuration hash `config`, authenticated by `key`.
    pub fn new(
        replay: ReplayStore,
        topics: Topics,
        key: Key,
        task: &str,
        config: [u8; 32],
    ) -> Result<Self, IngestError> {
        let index = replay
            .episodes()?
            .iter()
            .enumerate()
            .map(|(i, e)| (e.id, i as u64 + 1))
            .collect();
        Ok(Self {
            replay,
            topics,
            key,
            task: task.to_owned(),
            config,
            index,
        })
    }

    /// Episodes stored so far.
    pub fn stored(&self) -> u64 {
        self.index.len() as u64
    }

    /// The replay store.
    pub fn replay(&self) -> &ReplayStore {
        &self.replay
    }

    /// Takes in `message`, received on `topic`; `learner` is the learner's actor now (the
    /// episode's policy lag is measured against it).
    pub fn receive(
        &mut self,
        topic: &str,
        message: &[u8],
        learner: ActorVersion,
    ) -> Result<Ingested, IngestError> {
        let host = self
            .topics
            .host_of(topic)
            .ok_or_else(|| IngestError::Topic(topic.to_owned()))?
            .to_owned();
        let wire = |cause| IngestError::Wire {
            host: host.clone(),
            cause,
        };
        let body = wire::open(&self.key, topic, message).map_err(wire)?;
        let content = wire::sha256(body);
        let episode: EpisodeMessage = wire::decode(body).map_err(wire)?;
        let refused = |seq, reason: String| Ingested {
            host: host.clone(),
            seq,
            verdict: Verdict::Refused { reason },
            stored: None,
            went: None,
        };
        if episode.host != host {
            return Ok(refused(
                episode.seq,
                format!("it names host {:?} on {host}'s topic", episode.host),
            ));
        }
        if episode.seq == 0 {
            return Ok(refused(0, "sequence numbers start at 1".into()));
        }
        if let Some((id, stored)) = self.replay.origin_of(&host, episode.seq)? {
            let index = self.index.get(&id).copied().unwrap_or(0);
            return Ok(if stored == content {
                Ingested {
                    host,
                    seq: episode.seq,
                    verdict: Verdict::Duplicate { index },
                    stored: None,
                    went: None,
                }
            } else {
                refused(
                    episode.seq,
                    format!("a different episode {} is stored already", episode.seq),
                )
            });
        }
        if episode.task != self.task {
            return Ok(refused(
                episode.seq,
                format!("task {}, the learner's is {}", episode.task, self.task),
            ));
        }
        if episode.config != self.config {
            return Ok(refused(
                episode.seq,
                "its learner configuration differs from the learner's".into(),
            ));
        }
        if episode.transitions.len() > wire::MAX_TRANSITIONS {
            return Ok(refused(
                episode.seq,
                format!("{} transitions", episode.transitions.len()),
            ));
        }
        let shapes = self.replay.shapes().clone();
        if let Some(e) = episode
            .transitions
            .iter()
            .find_map(|t| t.check(&shapes).err())
        {
            return Ok(refused(episode.seq, e.to_string()));
        }
        let id = self.replay.begin_episode(&EpisodeMeta {
            task: episode.task.clone(),
            configuration: episode.configuration,
            seed: episode.seed,
        })?;
        self.replay.finish_episode_from(
            id,
            episode.outcome,
            episode.interventions,
            &episode.transitions,
            &Origin {
                host: host.clone(),
                seq: episode.seq,
                content,
                snapshot: episode.snapshot,
                learner,
            },
        )?;
        let index = self.stored() + 1;
        self.index.insert(id, index);
        Ok(Ingested {
            host,
            seq: episode.seq,
            verdict: Verdict::Stored { index },
            stored: Some(id),
            went: Some(TrainingEpisode {
                success: episode.outcome == protocol::messages::Outcome::Success,
                intervened: episode.interventions > 0,
            }),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::wire::{encode, seal};
    use host_core::scripted::ScriptedEnvironment;
    use host_core::{Environment, NoOperator};
    use host_learner::learner::transition::transitions_from_log;
    use host_learner::learner::{Shapes, Transition};
    use host_learner::net_actor::NetActor;
    use protocol::messages::Outcome;

    const KEY: Key = Key::from_bytes([9; 32]);

    fn shapes() -> Shapes {
        Shapes::s1(ScriptedEnvironment::default().token_dims())
    }

    fn transitions(seed: u32) -> Vec<Transition> {
        let mut env = ScriptedEnvironment::default();
        let info = env.training_episode(5, seed);
        let log = env
            .run_episode(&info, &mut NetActor::new(None, None), &mut NoOperator)
            .expect("episode");
        transitions_from_log(&log, &shapes(), 0.99)
            .expect("transitions")
            .0
    }

    fn message(host: &str, seq: u64) -> EpisodeMessage {
        EpisodeMessage {
            host: host.into(),
            seq,
            snapshot: ActorVersion {
                generation: 1,
                actor_steps: seq,
            },
            config: [1; 32],
            task: "scripted".into(),
            configuration: seq as u32,
            seed: seq,
            outcome: Outcome::Failure,
            interventions: 0,
            transitions: transitions(seq as u32),
        }
    }

    fn ingest(dir: &std::path::Path) -> Ingest {
        let replay =
            ReplayStore::open_fleet(&dir.join("replay.sqlite"), &shapes()).expect("replay");
        Ingest::new(
            replay,
            Topics::new("lab").expect("fleet"),
            KEY,
            "scripted",
            [1; 32],
        )
        .expect("ingest")
    }

    fn send(ingest: &mut Ingest, key: &Key, m: &EpisodeMessage) -> Result<Ingested, IngestError> {
        let topic = Topics::new("lab").expect("fleet").episode(&m.host);
        ingest.receive(
            &topic,
            &seal(key, &topic, &encode(m)),
            ActorVersion::default(),
        )
    }

    #[test]
    fn duplicated_and_reordered_deliveries_store_each_episode_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut ingest = ingest(dir.path());
        // Out of order, each twice, two hosts interleaved.
        let order = [
            ("a", 3),
            ("b", 1),
            ("a", 1),
            ("a", 3),
            ("b", 1),
            ("a", 2),
            ("a", 1),
        ];
        let mut verdicts = Vec::new();
        for (host, seq) in order {
            let got = send(&mut ingest, &KEY, &message(host, seq)).expect("ingested");
            assert_eq!((got.host.as_str(), got.seq), (host, seq));
            verdicts.push(got.verdict);
        }
        use Verdict::{Duplicate, Stored};
        assert_eq!(
            verdicts,
            [
                Stored { index: 1 },
                Stored { index: 2 },
                Stored { index: 3 },
                Duplicate { index: 1 },
                Duplicate { index: 2 },
                Stored { index: 4 },
                Duplicate { index: 3 },
            ]
        );
        assert_eq!(ingest.replay().complete_episodes().expect("count"), 4);
        // After a restart the duplicates are still known.
        drop(ingest);
        let mut again = super::tests::ingest(dir.path());
        let got = send(&mut again, &KEY, &message("a", 2)).expect("ingested");
        assert_eq!(got.verdict, Duplicate { index: 4 });
        let origins = again.replay().origins().expect("origins");
        let keys: Vec<(&str, u64)> = origins
            .iter()
            .map(|(_, o)| (o.host.as_str(), o.seq))
            .collect();
        assert_eq!(keys, [("a", 3), ("b", 1), ("a", 1), ("a", 2)]);
        let stored = again
            .replay()
            .episode_transitions(origins[3].0)
            .expect("rows");
        assert_eq!(stored, message("a", 2).transitions);
    }

    #[test]
    fn a_wrong_key_a_changed_episode_and_bad_content_store_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut ingest = ingest(dir.path());
        let err = send(&mut ingest, &Key::from_bytes([8; 32]), &message("a", 1)).expect_err("key");
        assert!(
            matches!(
                err,
                IngestError::Wire {
                    cause: WireError::Unauthenticated,
                    ..
                }
            ),
            "{err}"
        );
        send(&mut ingest, &KEY, &message("a", 1)).expect("stored");
        // Another episode under a stored id.
        let mut changed = message("a", 1);
        changed.outcome = Outcome::Success;
        let got = send(&mut ingest, &KEY, &changed).expect("answered");
        assert!(
            matches!(&got.verdict, Verdict::Refused { reason } if reason.contains("different"))
        );
        // Another configuration, a NaN, another host's name on this topic.
        let mut other = message("a", 2);
        other.config = [2; 32];
        let mut nan = message("a", 3);
        nan.transitions[0].reward = f32::NAN;
        let mut named = message("a", 4);
        let topic = Topics::new("lab").expect("fleet").episode("b");
        named.host = "a".into();
        let got = ingest
            .receive(
                &topic,
                &seal(&KEY, &topic, &encode(&named)),
                ActorVersion::default(),
            )
            .expect("answered");
        assert!(matches!(got.verdict, Verdict::Refused { .. }), "{got:?}");
        for m in [other, nan] {
            let got = send(&mut ingest, &KEY, &m).expect("answered");
            assert!(matches!(got.verdict, Verdict::Refused { .. }), "{got:?}");
            assert_eq!(got.stored, None);
        }
        assert_eq!(ingest.replay().complete_episodes().expect("count"), 1);
    }
}
