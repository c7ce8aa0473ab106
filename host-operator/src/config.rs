//! The mapping from keys, buttons and axes onto what the person means (a TOML file).
//!
//! Every key is optional; the defaults:
//!
//! ```toml
//! [keys]
//! success = "s"        # the episode succeeded: it ends, reward 1
//! failure = "f"        # the episode failed: it ends, reward 0
//! intervene = "i"      # start / stop an absolute intervention from the keyboard
//! abort = "a"          # abort the episode (ends it as aborted)
//! ready = "enter"      # the scene is reset: start the next episode
//! quit = "q"           # abort the episode in progress and stop the session
//!
//! [gamepad]
//! mode = "residual"    # or "absolute"
//! dead_man = "LeftTrigger"  # held: the sticks intervene; released: no intervention
//! dead_zone = 0.1      # |axis| at or below it counts as 0
//! gain = 0.05          # residual mode: the residual at full deflection
//! bound = 0.05         # residual mode: |residual| per dim clamped to it
//! speed = 0.25         # absolute mode: target velocity at full deflection, per second
//! axes = [             # each axis onto an S1 action dim (a trainable one), with a scale
//!   { axis = "LeftStickX", dim = 0 },  { axis = "LeftStickY", dim = 1 },
//!   { axis = "RightStickX", dim = 9 }, { axis = "RightStickY", dim = 10 },
//!   { axis = "DPadY", dim = 2 },       { axis = "DPadY", dim = 11 },
//! ]
//! ```
//!
//! Ctrl-C always quits, whatever the map says.

use crate::event::{Axis, Button, Key};
use protocol::s1::{RESIDUAL_BOUND, TRAINABLE_DIMS};
use serde::Deserialize;
use std::collections::HashSet;

/// The whole mapping.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorConfig {
    /// The keyboard's keys.
    pub keys: KeyMap,
    /// The gamepad's sticks and dead-man button.
    pub gamepad: GamepadMap,
}

/// Which key means what.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KeyMap {
    /// The episode succeeded (reward 1; it ends).
    pub success: Key,
    /// The episode failed (reward 0; it ends).
    pub failure: Key,
    /// Starts, and stops, an absolute intervention that holds the robot where it is.
    pub intervene: Key,
    /// Aborts the episode.
    pub abort: Key,
    /// The scene is reset: the next episode may start.
    pub ready: Key,
    /// Aborts the episode in progress and stops the session.
    pub quit: Key,
}

impl Default for KeyMap {
    fn default() -> Self {
        Self {
            success: Key::Char('s'),
            failure: Key::Char('f'),
            intervene: Key::Char('i'),
            abort: Key::Char('a'),
            ready: Key::Enter,
            quit: Key::Char('q'),
        }
    }
}

/// How the sticks intervene.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum GamepadMode {
    /// The sticks' deflection is a residual added to the policy's chunk (gain, bound).
    #[default]
    Residual,
    /// The sticks are velocity commands integrated into an absolute target that replaces
    /// the chunk ([`crate::teleop::VelocityTarget`]).
    Absolute,
}

/// One axis onto one action dim.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisMap {
    /// The gamepad axis.
    pub axis: Axis,
    /// The S1 action dim it moves (one of `protocol::s1::TRAINABLE_DIMS`).
    pub dim: usize,
    /// Multiplies the axis (`-1`: inverted).
    #[serde(default = "one")]
    pub scale: f32,
}

fn one() -> f32 {
    1.0
}

/// The gamepad's mapping.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GamepadMap {
    /// Residual or absolute intervention.
    pub mode: GamepadMode,
    /// The button that must be held for the sticks to intervene.
    pub dead_man: Button,
    /// |axis| at or below it counts as 0; above it the axis is rescaled so that full
    /// deflection is still 1. In `[0, 1)`.
    pub dead_zone: f32,
    /// Residual mode: the residual at full deflection (scale 1).
    pub gain: f32,
    /// Residual mode: every dim's residual is clamped to `[-bound, bound]`.
    pub bound: f32,
    /// Absolute mode: the target's velocity at full deflection, per second.
    pub speed: f32,
    /// The axes and the dims they move.
    pub axes: Vec<AxisMap>,
}

impl Default for GamepadMap {
    fn default() -> Self {
        let map = |axis, dim| AxisMap {
            axis,
            dim,
            scale: 1.0,
        };
        Self {
            mode: GamepadMode::Residual,
            dead_man: Button::LeftTrigger,
            dead_zone: 0.1,
            gain: RESIDUAL_BOUND,
            bound: RESIDUAL_BOUND,
            speed: 0.25,
            axes: vec![
                map(Axis::LeftStickX, 0),
                map(Axis::LeftStickY, 1),
                map(Axis::RightStickX, 9),
                map(Axis::RightStickY, 10),
                map(Axis::DPadY, 2),
                map(Axis::DPadY, 11),
            ],
        }
    }
}

/// Why a mapping file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// Not TOML, an unknown key, a wrong type, an unknown key, button or axis name.
    #[error("operator mapping: {0}")]
    Parse(#[from] toml::de::Error),
    /// One key has two meanings.
    #[error("operator mapping: key `{0}` is mapped twice")]
    DuplicateKey(Key),
    /// An axis onto a dim the residual may not change.
    #[error("operator mapping: axis {axis} onto dim {dim}, not a trainable dim {TRAINABLE_DIMS:?}")]
    NotTrainable {
        /// The axis.
        axis: Axis,
        /// The dim asked for.
        dim: usize,
    },
    /// A number out of its range.
    #[error("operator mapping: `{name}` = {value}: {why}")]
    OutOfRange {
        /// The key.
        name: &'static str,
        /// Its value.
        value: f32,
        /// The range.
        why: &'static str,
    },
}

/// Largest gain, bound and speed accepted (a mapping beyond it is a typo, not a choice).
pub const MAX_MAGNITUDE: f32 = 10.0;

impl OperatorConfig {
    /// Parses and checks a mapping file's text.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text)?;
        config.validate()?;
        Ok(config)
    }

    /// Checks the mapping: distinct keys, trainable dims, numbers in range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let k = &self.keys;
        let mut seen = HashSet::new();
        for key in [k.success, k.failure, k.intervene, k.abort, k.ready, k.quit] {
            if key == Key::Interrupt || !seen.insert(key) {
                return Err(ConfigError::DuplicateKey(key));
            }
        }
        let g = &self.gamepad;
        let check = |name, value: f32, ok: bool, why| {
            if ok {
                Ok(())
            } else {
                Err(ConfigError::OutOfRange { name, value, why })
            }
        };
        check(
            "dead_zone",
            g.dead_zone,
            (0.0..1.0).contains(&g.dead_zone),
            "must be in [0, 1)",
        )?;
        for (name, value) in [("gain", g.gain), ("bound", g.bound), ("speed", g.speed)] {
            check(
                name,
                value,
                (0.0..=MAX_MAGNITUDE).contains(&value),
                "must be in [0, 10]",
            )?;
        }
        for a in &g.axes {
            if !TRAINABLE_DIMS.contains(&a.dim) {
                return Err(ConfigError::NotTrainable {
                    axis: a.axis,
                    dim: a.dim,
                });
            }
            check(
                "scale",
                a.scale,
                a.scale.is_finite() && a.scale.abs() <= MAX_MAGNITUDE,
                "must be finite, |scale| <= 10",
            )?;
        }
        Ok(())
    }

    /// The key map, one line per key, as printed at the start of a session.
    pub fn key_help(&self) -> String {
        let k = &self.keys;
        format!(
            "operator keys: [{}] success  [{}] failure  [{}] start/stop intervention (hold \
             pose)  [{}] abort episode  [{}] scene reset, start episode  [{}] or [ctrl-c] quit",
            k.success, k.failure, k.intervene, k.abort, k.ready, k.quit
        )
    }

    /// The gamepad map in one line.
    pub fn gamepad_help(&self) -> String {
        let g = &self.gamepad;
        let axes: Vec<String> = g
            .axes
            .iter()
            .map(|a| format!("{}->dim {} (x{})", a.axis, a.dim, a.scale))
            .collect();
        match g.mode {
            GamepadMode::Residual => format!(
                "operator gamepad: hold {} to intervene (residual: gain {}, bound {}, dead zone \
                 {}); {}",
                g.dead_man,
                g.gain,
                g.bound,
                g.dead_zone,
                axes.join(", ")
            ),
            GamepadMode::Absolute => format!(
                "operator gamepad: hold {} to intervene (absolute: speed {}/s, dead zone {}); {}",
                g.dead_man,
                g.speed,
                g.dead_zone,
                axes.join(", ")
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_an_empty_file_gives_them() {
        let config = OperatorConfig::from_toml_str("").expect("empty");
        assert_eq!(config, OperatorConfig::default());
    }

    #[test]
    fn a_file_overrides_keys_and_axes() {
        let config = OperatorConfig::from_toml_str(
            "[keys]\nsuccess = \"y\"\n[gamepad]\nmode = \"absolute\"\ndead_man = \"RightTrigger\"\n\
             axes = [{ axis = \"LeftStickY\", dim = 27, scale = -1.0 }]\n",
        )
        .expect("valid");
        assert_eq!(config.keys.success, Key::Char('y'));
        assert_eq!(config.keys.failure, Key::Char('f'));
        assert_eq!(config.gamepad.mode, GamepadMode::Absolute);
        assert_eq!(config.gamepad.dead_man, Button::RightTrigger);
        assert_eq!(config.gamepad.axes.len(), 1);
        assert_eq!(config.gamepad.axes[0].scale, -1.0);
    }

    #[test]
    fn bad_files_are_typed_errors() {
        for (text, needle) in [
            ("[keys]\nsuccess = \"f\"\n", "mapped twice"),
            ("[keys]\nsuccess = \"ctrl-c\"\n", "mapped twice"),
            ("[keys]\nsuccess = \"xy\"\n", "unknown key"),
            ("[gamepad]\ndead_man = \"Trigger\"\n", "unknown variant"),
            ("[gamepad]\ndead_zone = 1.0\n", "dead_zone"),
            ("[gamepad]\nbound = -0.1\n", "bound"),
            ("[gamepad]\ngain = nan\n", "gain"),
            (
                "[gamepad]\naxes = [{ axis = \"LeftStickX\", dim = 20 }]\n",
                "not a trainable",
            ),
            (
                "[gamepad]\naxes = [{ axis = \"LeftStickX\", dim = 0, scale = inf }]\n",
                "scale",
            ),
            ("[gamepad]\nextra = 1\n", "unknown field"),
        ] {
            let e = OperatorConfig::from_toml_str(text).expect_err(text);
            assert!(e.to_string().contains(needle), "{text}: {e}");
        }
    }
}
