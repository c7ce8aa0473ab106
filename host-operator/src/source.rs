//! Where input events come from: devices on their own threads (a channel), or a script.
//!
//! The operator asks its source for the events that came in by a [`Moment`] of the
//! session: a reset prompt before an episode, or an episode frame. A device's events are
//! whatever its thread sent so far, the moment does not matter; a script's are the ones
//! written for that moment or before, so a scripted session is the same on every run
//! whatever the machine's timing.
//!
//! # Script format
//!
//! One event per line; `#` starts a comment; lines in the order of their moments:
//!
//! ```text
//! # episode  when   event
//! 1          reset  key enter            # the scene of episode 1 is reset
//! 1          12     button LeftTrigger down
//! 1          12     axis LeftStickX 0.8
//! 1          30     button LeftTrigger up
//! 1          45     key s                # success, at episode frame 45
//! 2          reset  key enter
//! 2          20     key f                # failure
//! ```
//!
//! `when` is `reset` (the prompt before the episode) or an episode frame: the event is
//! given to the operator once the controller has confirmed that frame issued (a label at
//! frame 30 ends the episode on frame 30; a button at frame 12 acts on the chunks decided
//! after it). Events: `key NAME` (`s`, `enter`, `space`, `ctrl-c`, …),
//! `button NAME down|up`, `axis NAME VALUE`, `gamepad-lost`.

use crate::event::{InputEvent, Key, UnknownKey, UnknownName};
use std::sync::mpsc::{Receiver, TryRecvError};

/// A point of the session at which the operator takes the events that came in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Moment {
    /// The reset prompt before `episode`.
    Reset {
        /// The episode about to start.
        episode: u32,
    },
    /// Episode `episode` has reached `frame`.
    Frame {
        /// The episode.
        episode: u32,
        /// Its frame.
        frame: u32,
    },
}

impl Moment {
    /// Its place in a session: episode, then the reset before its frames, then frames.
    fn key(self) -> (u32, u32, u32) {
        match self {
            Self::Reset { episode } => (episode, 0, 0),
            Self::Frame { episode, frame } => (episode, 1, frame),
        }
    }
}

/// Whether more events may still come at the moment just asked about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// A device: more may come if one waits.
    Live,
    /// Nothing more comes until the session moves on (a script), or ever (a device whose
    /// thread ended).
    Settled,
}

/// A source of input events.
pub trait InputSource {
    /// Appends the events that came in by `at` to `out`.
    fn poll(&mut self, at: Moment, out: &mut Vec<InputEvent>) -> Flow;
}

/// Events from device threads, through a channel. The handles of the devices feeding it
/// are kept with it (dropping the source stops them and restores the terminal).
pub struct ChannelSource {
    events: Receiver<InputEvent>,
    _devices: Vec<Box<dyn Send>>,
}

impl ChannelSource {
    /// Events from `events`, fed by `devices` (kept alive as long as the source).
    pub fn new(events: Receiver<InputEvent>, devices: Vec<Box<dyn Send>>) -> Self {
        Self {
            events,
            _devices: devices,
        }
    }
}

impl InputSource for ChannelSource {
    fn poll(&mut self, _at: Moment, out: &mut Vec<InputEvent>) -> Flow {
        loop {
            match self.events.try_recv() {
                Ok(e) => out.push(e),
                Err(TryRecvError::Empty) => return Flow::Live,
                Err(TryRecvError::Disconnected) => return Flow::Settled,
            }
        }
    }
}

/// Why a script was refused (line numbers from 1).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScriptError {
    /// A line that is not `EPISODE WHEN EVENT…`.
    #[error("script line {line}: {why}")]
    Syntax {
        /// The line.
        line: usize,
        /// What is wrong.
        why: String,
    },
    /// An unknown key.
    #[error("script line {line}: {source}")]
    Key {
        /// The line.
        line: usize,
        /// The key.
        source: UnknownKey,
    },
    /// An unknown button or axis.
    #[error("script line {line}: {source}")]
    Name {
        /// The line.
        line: usize,
        /// The name.
        source: UnknownName,
    },
    /// A line whose moment comes before the previous line's.
    #[error("script line {line}: its moment comes before the previous line's")]
    OutOfOrder {
        /// The line.
        line: usize,
    },
}

/// Events written for moments of the session, for tests and automation.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptSource {
    events: Vec<(Moment, InputEvent)>,
    next: usize,
}

impl ScriptSource {
    /// Parses a script (the format in the module's documentation).
    pub fn parse(text: &str) -> Result<Self, ScriptError> {
        let mut events: Vec<(Moment, InputEvent)> = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let body = raw.split('#').next().unwrap_or("");
            let words: Vec<&str> = body.split_whitespace().collect();
            if words.is_empty() {
                continue;
            }
            let syntax = |why: &str| ScriptError::Syntax {
                line,
                why: why.to_owned(),
            };
            let [episode, when, kind, rest @ ..] = words.as_slice() else {
                return Err(syntax("expected `EPISODE WHEN EVENT…`"));
            };
            let episode: u32 = episode
                .parse()
                .map_err(|_| syntax("the episode is not a number"))?;
            let moment = match *when {
                "reset" => Moment::Reset { episode },
                frame => Moment::Frame {
                    episode,
                    frame: frame
                        .parse()
                        .map_err(|_| syntax("WHEN is neither `reset` nor a frame number"))?,
                },
            };
            let name = |e| ScriptError::Name { line, source: e };
            let event = match (*kind, rest) {
                ("key", [key]) => InputEvent::Key(
                    key.parse::<Key>()
                        .map_err(|e| ScriptError::Key { line, source: e })?,
                ),
                ("button", [button, state]) => InputEvent::Button {
                    button: button.parse().map_err(name)?,
                    pressed: match *state {
                        "down" => true,
                        "up" => false,
                        _ => return Err(syntax("a button is `down` or `up`")),
                    },
                },
                ("axis", [axis, value]) => InputEvent::Axis {
                    axis: axis.parse().map_err(name)?,
                    value: value
                        .parse()
                        .map_err(|_| syntax("the axis value is not a number"))?,
                },
                ("gamepad-lost", []) => InputEvent::GamepadLost,
                _ => {
                    return Err(syntax(
                        "events: `key NAME`, `button NAME down|up`, `axis NAME VALUE`, \
                         `gamepad-lost`",
                    ));
                }
            };
            if events.last().is_some_and(|(m, _)| m.key() > moment.key()) {
                return Err(ScriptError::OutOfOrder { line });
            }
            events.push((moment, event));
        }
        Ok(Self { events, next: 0 })
    }

    /// Events not given yet.
    pub fn remaining(&self) -> usize {
        self.events.len() - self.next
    }
}

impl InputSource for ScriptSource {
    fn poll(&mut self, at: Moment, out: &mut Vec<InputEvent>) -> Flow {
        while let Some((m, e)) = self.events.get(self.next) {
            if m.key() > at.key() {
                break;
            }
            out.push(*e);
            self.next += 1;
        }
        Flow::Settled
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::event::{Axis, Button};

    #[test]
    fn a_script_gives_each_event_at_its_moment_once() {
        let mut s = ScriptSource::parse(
            "# a comment\n1 reset key enter\n1 12 button LeftTrigger down # held\n\
             1 12 axis LeftStickX -0.5\n1 30 key s\n2 reset key enter\n2 5 gamepad-lost\n",
        )
        .expect("script");
        let mut out = Vec::new();
        assert_eq!(
            s.poll(Moment::Reset { episode: 1 }, &mut out),
            Flow::Settled
        );
        assert_eq!(out, [InputEvent::Key(Key::Enter)]);
        out.clear();
        s.poll(
            Moment::Frame {
                episode: 1,
                frame: 11,
            },
            &mut out,
        );
        assert!(out.is_empty());
        s.poll(
            Moment::Frame {
                episode: 1,
                frame: 40,
            },
            &mut out,
        );
        assert_eq!(
            out,
            [
                InputEvent::Button {
                    button: Button::LeftTrigger,
                    pressed: true
                },
                InputEvent::Axis {
                    axis: Axis::LeftStickX,
                    value: -0.5
                },
                InputEvent::Key(Key::Char('s')),
            ]
        );
        out.clear();
        s.poll(
            Moment::Frame {
                episode: 1,
                frame: 41,
            },
            &mut out,
        );
        assert!(out.is_empty(), "given once");
        // Episode 2's reset comes after every frame of episode 1.
        s.poll(Moment::Reset { episode: 2 }, &mut out);
        assert_eq!(out, [InputEvent::Key(Key::Enter)]);
        assert_eq!(s.remaining(), 1);
    }

    #[test]
    fn bad_scripts_are_typed_errors_with_their_line() {
        for (text, needle) in [
            ("1 reset\n", "line 1: expected"),
            ("x reset key s\n", "episode is not a number"),
            ("1 soon key s\n", "neither `reset`"),
            ("1 3 key ss\n", "unknown key"),
            ("\n1 3 button Big down\n", "line 2: unknown gamepad button"),
            ("1 3 button South pressed\n", "`down` or `up`"),
            ("1 3 axis LeftStickX lots\n", "not a number"),
            ("1 3 wiggle\n", "events:"),
            ("1 9 key s\n1 3 key f\n", "line 2: its moment comes before"),
            ("2 reset key enter\n1 3 key f\n", "line 2: its moment"),
        ] {
            let e = ScriptSource::parse(text).expect_err(text);
            assert!(e.to_string().contains(needle), "{text}: {e}");
        }
    }
}
