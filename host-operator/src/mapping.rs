//! The one mapping from input events to what the person means: the state every device
//! and script drives.
//!
//! [`Mapper::feed`] takes one [`InputEvent`] and says what it changed ([`Effect`]);
//! [`Mapper::command`] is what the person does to the next chunk ([`Command`]), and
//! [`Mapper::take_outcome`] the episode's label once one was given. Axis values are
//! untrusted: a non-finite value is ignored (and counted), the rest clamped to `[-1, 1]`.

use crate::config::{GamepadMode, OperatorConfig};
use crate::event::{AXES, Axis, InputEvent, Key};
use protocol::Outcome;
use protocol::s1::{ACTION_DIMS, TRAINABLE, TRAINABLE_DIMS};

/// What the person does to the next chunk.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// Nothing: the policy's chunk goes as it is.
    None,
    /// Add this residual to the chunk's trainable dims (order of `TRAINABLE_DIMS`), each
    /// already clamped to the mapping's bound.
    Residual([f32; TRAINABLE]),
    /// Replace the chunk with an absolute target that moves at this velocity per action
    /// dim (units per second; all zero: hold the robot where it is).
    Absolute([f32; ACTION_DIMS]),
}

/// What one event changed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Effect {
    /// Nothing the person needs to be told of (an axis moved, an unmapped key).
    Nothing,
    /// The episode is labelled (the first label of an episode counts; later ones are
    /// ignored).
    Outcome(Outcome),
    /// The keyboard's intervention started (`true`) or stopped.
    Intervening(bool),
    /// The dead-man button was pressed (`true`) or released.
    DeadMan(bool),
    /// The scene is reset: the next episode may start.
    Ready,
    /// Stop the session (the episode in progress, if any, is aborted).
    Quit,
    /// The gamepad went away: its intervention stopped.
    GamepadLost,
}

/// The person's state, driven by events.
#[derive(Debug, Clone)]
pub struct Mapper {
    config: OperatorConfig,
    axes: [f32; AXES],
    dead_man: bool,
    intervening: bool,
    outcome: Option<Outcome>,
    taken: bool,
    ready: bool,
    quit: bool,
    ignored: u64,
}

impl Mapper {
    /// A mapper for a checked `config` ([`OperatorConfig::validate`]).
    pub fn new(config: OperatorConfig) -> Self {
        Self {
            config,
            axes: [0.0; AXES],
            dead_man: false,
            intervening: false,
            outcome: None,
            taken: false,
            ready: false,
            quit: false,
            ignored: 0,
        }
    }

    /// The mapping.
    pub fn config(&self) -> &OperatorConfig {
        &self.config
    }

    /// A new episode starts: no label yet, no keyboard intervention, not ready. The
    /// gamepad's state (held buttons, stick positions) carries over: it is where the
    /// person's hands are.
    pub fn begin_episode(&mut self) {
        self.outcome = None;
        self.taken = false;
        self.intervening = false;
        self.ready = false;
    }

    /// Takes one event.
    pub fn feed(&mut self, event: &InputEvent) -> Effect {
        match *event {
            InputEvent::Key(key) => self.key(key),
            InputEvent::Button { button, pressed } => {
                if button == self.config.gamepad.dead_man && pressed != self.dead_man {
                    self.dead_man = pressed;
                    Effect::DeadMan(pressed)
                } else {
                    Effect::Nothing
                }
            }
            InputEvent::Axis { axis, value } => {
                if value.is_finite() {
                    self.axes[axis.index()] = value.clamp(-1.0, 1.0);
                } else {
                    self.ignored = self.ignored.saturating_add(1);
                }
                Effect::Nothing
            }
            InputEvent::GamepadLost => {
                self.axes = [0.0; AXES];
                let was = self.dead_man;
                self.dead_man = false;
                if was {
                    Effect::GamepadLost
                } else {
                    Effect::Nothing
                }
            }
        }
    }

    fn key(&mut self, key: Key) -> Effect {
        let k = &self.config.keys;
        if key == k.quit || key == Key::Interrupt {
            self.quit = true;
            self.label(Outcome::Aborted);
            Effect::Quit
        } else if key == k.success {
            self.label(Outcome::Success)
        } else if key == k.failure {
            self.label(Outcome::Failure)
        } else if key == k.abort {
            self.label(Outcome::Aborted)
        } else if key == k.intervene {
            self.intervening = !self.intervening;
            Effect::Intervening(self.intervening)
        } else if key == k.ready {
            self.ready = true;
            Effect::Ready
        } else {
            Effect::Nothing
        }
    }

    fn label(&mut self, outcome: Outcome) -> Effect {
        if self.outcome.is_some() {
            return Effect::Nothing;
        }
        self.outcome = Some(outcome);
        Effect::Outcome(outcome)
    }

    /// The episode's label, once (`None`: not labelled, or already taken).
    /// A taken label stays: later keys of the same episode change nothing.
    pub fn take_outcome(&mut self) -> Option<Outcome> {
        if self.taken {
            return None;
        }
        self.taken = self.outcome.is_some();
        self.outcome
    }

    /// Whether the ready key came since the last call (it is consumed).
    pub fn take_ready(&mut self) -> bool {
        core::mem::take(&mut self.ready)
    }

    /// Whether the person asked to stop the session.
    pub fn quit(&self) -> bool {
        self.quit
    }

    /// Axis values refused as non-finite so far.
    pub fn ignored(&self) -> u64 {
        self.ignored
    }

    /// Whether the dead-man button is held.
    pub fn dead_man(&self) -> bool {
        self.dead_man
    }

    /// An axis after the dead zone: 0 at or below it, rescaled above it so that full
    /// deflection is still ±1.
    pub fn shaped(&self, axis: Axis) -> f32 {
        let v = self.axes[axis.index()];
        let dz = self.config.gamepad.dead_zone;
        if v.abs() <= dz {
            0.0
        } else {
            v.signum() * (v.abs() - dz) / (1.0 - dz)
        }
    }

    /// The sticks per action dim: the sum of `scale × shaped(axis)` over the axes mapped
    /// onto it (unmapped dims 0).
    fn deflection(&self) -> [f32; ACTION_DIMS] {
        let mut out = [0.0f32; ACTION_DIMS];
        for a in &self.config.gamepad.axes {
            if let Some(x) = out.get_mut(a.dim) {
                *x += a.scale * self.shaped(a.axis);
            }
        }
        out
    }

    /// What the person does to the next chunk: with the dead-man button held, the
    /// gamepad's residual or absolute command; else, while the keyboard's intervention is
    /// on, an absolute hold; else nothing.
    pub fn command(&self) -> Command {
        let g = &self.config.gamepad;
        if self.dead_man {
            let deflection = self.deflection();
            return match g.mode {
                GamepadMode::Residual => {
                    let mut r = [0.0f32; TRAINABLE];
                    for (x, &d) in r.iter_mut().zip(TRAINABLE_DIMS.iter()) {
                        *x = (g.gain * deflection[d]).clamp(-g.bound, g.bound);
                    }
                    Command::Residual(r)
                }
                GamepadMode::Absolute => {
                    let mut v = [0.0f32; ACTION_DIMS];
                    for (x, d) in v.iter_mut().zip(deflection) {
                        *x = (g.speed * d).clamp(-g.speed, g.speed);
                    }
                    Command::Absolute(v)
                }
            };
        }
        if self.intervening {
            Command::Absolute([0.0; ACTION_DIMS])
        } else {
            Command::None
        }
    }
}
