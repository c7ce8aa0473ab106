//! The person at the robot as an [`Operator`]: a [`Mapper`] driven by an [`InputSource`].

use crate::Action;
use crate::config::OperatorConfig;
use crate::event::InputEvent;
use crate::mapping::{Command, Effect, Mapper};
use crate::source::{Flow, InputSource, Moment};
use crate::teleop::{TeleopSource, VelocityTarget};
use host_core::{DecisionInput, EpisodeInfo, Operator};
use protocol::s1::{REGION_FRAMES, TRAINABLE_DIMS};
use protocol::{Intervention, Outcome, S1Chunk};
use std::io::Write;
use std::time::Duration;

/// Applies the person's `command` to `chunk` (the policy's, corrected by the actor) from
/// its execution region on (frames `[n, H)`), and says what kind of intervention it was.
///
/// A residual is added to the trainable dims of every frame from `n` on; an absolute
/// command replaces those frames with `teleop`'s targets.
pub fn apply_command(
    command: &Command,
    input: &DecisionInput<'_>,
    chunk: &mut S1Chunk,
    teleop: &mut dyn TeleopSource,
) -> Intervention {
    match command {
        Command::None => Intervention::None,
        Command::Residual(r) => {
            for frame in chunk.frames.iter_mut().skip(REGION_FRAMES) {
                for (x, &d) in r.iter().zip(TRAINABLE_DIMS.iter()) {
                    frame.0[d] += x;
                }
            }
            Intervention::Residual
        }
        Command::Absolute(velocity) => {
            let frames: &mut [Action] = &mut chunk.frames[REGION_FRAMES..];
            teleop.targets(input, velocity, frames);
            Intervention::Absolute
        }
    }
}

/// What a person did in the session so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct HumanCounters {
    /// Chunks with a residual intervention.
    pub residual_chunks: u64,
    /// Chunks with an absolute intervention.
    pub absolute_chunks: u64,
    /// Episodes the person labelled (success, failure or abort).
    pub labelled: u64,
}

/// A person at the robot, through a keyboard, a gamepad or a script.
///
/// Before each episode it prompts for the scene's reset and waits for the ready key
/// ([`Operator::ready`]); during the episode it takes the source's events at every chunk
/// request and every confirmed frame (a script's frame is the last frame the controller
/// confirmed issued), intervenes as the [`Mapper`] says, and ends the
/// episode with the person's label. What it does is said on stdout, each line starting
/// with `operator:`.
pub struct HumanOperator {
    mapper: Mapper,
    source: Box<dyn InputSource>,
    teleop: Box<dyn TeleopSource>,
    episode: u32,
    /// The last frame of the episode confirmed issued (the script's clock).
    confirmed: u32,
    events: Vec<InputEvent>,
    counters: HumanCounters,
    /// How often the reset prompt looks for the ready key.
    pub prompt_poll: Duration,
}

impl HumanOperator {
    /// A person with `config`'s mapping, inputs from `source`, absolute interventions from
    /// [`VelocityTarget`].
    pub fn new(config: OperatorConfig, source: Box<dyn InputSource>) -> Self {
        Self::with_teleop(config, source, Box::new(VelocityTarget))
    }

    /// As [`Self::new`], absolute interventions from `teleop`.
    pub fn with_teleop(
        config: OperatorConfig,
        source: Box<dyn InputSource>,
        teleop: Box<dyn TeleopSource>,
    ) -> Self {
        Self {
            mapper: Mapper::new(config),
            source,
            teleop,
            episode: 0,
            confirmed: 0,
            events: Vec::new(),
            counters: HumanCounters::default(),
            prompt_poll: Duration::from_millis(20),
        }
    }

    /// The mapping's state.
    pub fn mapper(&self) -> &Mapper {
        &self.mapper
    }

    /// What the person did so far.
    pub fn counters(&self) -> HumanCounters {
        self.counters
    }

    /// What the teleoperation source did, one line, if it keeps count.
    pub fn teleop_report(&self) -> Option<String> {
        self.teleop.report()
    }

    /// Takes the events that came in by `at` and says what they changed.
    fn pump(&mut self, at: Moment) -> Flow {
        self.events.clear();
        let flow = self.source.poll(at, &mut self.events);
        let episode = self.episode;
        for event in &self.events {
            let line = match self.mapper.feed(event) {
                Effect::Nothing | Effect::Ready => None,
                Effect::Outcome(o) => Some(format!("episode {episode} marked {o:?}")),
                Effect::Intervening(true) => Some(format!(
                    "intervention started (absolute: {})",
                    self.teleop.describe()
                )),
                Effect::Intervening(false) => Some("intervention stopped".to_owned()),
                Effect::DeadMan(true) => Some("dead-man held: the gamepad intervenes".to_owned()),
                Effect::DeadMan(false) => Some("dead-man released".to_owned()),
                Effect::Quit => {
                    Some("quit: the session stops (an episode in progress ends aborted)".to_owned())
                }
                Effect::GamepadLost => {
                    Some("the gamepad went away: its intervention stopped".to_owned())
                }
            };
            if let Some(line) = line {
                say(&line);
            }
        }
        flow
    }
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "operator: {line}");
    let _ = out.flush();
}

impl Operator for HumanOperator {
    fn ready(&mut self, next: &EpisodeInfo) -> bool {
        if self.mapper.quit() {
            return false;
        }
        let keys = &self.mapper.config().keys;
        say(&format!(
            "reset the scene for episode {}, then press [{}] ([{}] quits)",
            next.episode, keys.ready, keys.quit
        ));
        // A ready key from before the prompt does not count.
        self.mapper.take_ready();
        self.episode = next.episode;
        loop {
            let flow = self.pump(Moment::Reset {
                episode: next.episode,
            });
            if self.mapper.quit() {
                return false;
            }
            if self.mapper.take_ready() {
                return true;
            }
            if flow == Flow::Settled {
                say(&format!(
                    "no more input before episode {}: stopping the session",
                    next.episode
                ));
                return false;
            }
            std::thread::sleep(self.prompt_poll);
        }
    }

    fn begin(&mut self, episode: &EpisodeInfo) {
        self.episode = episode.episode;
        self.confirmed = 0;
        self.mapper.begin_episode();
        say(&format!("episode {} running", episode.episode));
    }

    fn intervene(&mut self, input: &DecisionInput<'_>, chunk: &mut S1Chunk) -> Intervention {
        // The request's frames are not issued yet: the clock stays at the last confirmed.
        self.pump(Moment::Frame {
            episode: self.episode,
            frame: self.confirmed,
        });
        let command = self.mapper.command();
        let flag = apply_command(&command, input, chunk, self.teleop.as_mut());
        match flag {
            Intervention::Residual => self.counters.residual_chunks += 1,
            Intervention::Absolute => self.counters.absolute_chunks += 1,
            Intervention::None => {}
        }
        chunk.intervention = flag;
        flag
    }

    fn watch(&mut self, first: u32, issued: &[Action]) -> Option<Outcome> {
        let last = first.saturating_add((issued.len() as u32).saturating_sub(1));
        self.confirmed = self.confirmed.max(last);
        self.pump(Moment::Frame {
            episode: self.episode,
            frame: self.confirmed,
        });
        let outcome = self.mapper.take_outcome();
        if outcome.is_some() {
            self.counters.labelled += 1;
        }
        outcome
    }
}
