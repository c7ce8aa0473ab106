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
//!
//! [teleop]             # where an absolute intervention's frames come from
//! source = "velocity"  # the gamepad's sticks (absolute mode) or the keyboard's hold;
//!                      # "udp": a leader arm's pose stream (crate::pose_stream)
//!
//! [teleop.udp]         # only read with source = "udp"
//! listen = "127.0.0.1:9870"  # the address the datagrams come to (IP:port); loopback unless a key is set
//! # key = "link.key"   # the project's key file (smoothrl keygen): every datagram authenticated
//! # sender = "192.168.1.20" # if set, datagrams from any other address are dropped
//! timeout_ms = 100     # a pose older than this is not followed: the target holds
//! max_speed = 0.5      # each mapped dim moves towards the pose at most this per second
//! map = []             # value i onto an action dim: [{ dim = 0, scale = 1.0, offset = 0.0 }, …];
//!                      # empty: value i onto dim i, all 31 dims
//! ```
//!
//! Ctrl-C always quits, whatever the map says.

use crate::event::{Axis, Button, Key};
use protocol::s1::{ACTION_DIMS, RESIDUAL_BOUND, TRAINABLE_DIMS};
use serde::Deserialize;
use std::collections::HashSet;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

/// The whole mapping.
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorConfig {
    /// The keyboard's keys.
    pub keys: KeyMap,
    /// The gamepad's sticks and dead-man button.
    pub gamepad: GamepadMap,
    /// Where absolute interventions' frames come from.
    pub teleop: TeleopConfig,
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

/// Where absolute interventions' frames come from (`[teleop]`).
#[derive(Debug, Clone, PartialEq, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TeleopConfig {
    /// The source.
    pub source: TeleopKind,
    /// The leader arm's stream, with `source = "udp"`.
    pub udp: UdpPoseConfig,
}

/// The teleoperation sources.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum TeleopKind {
    /// Velocity commands integrated from where the robot is: the gamepad's sticks in
    /// absolute mode, zero (hold) for the keyboard ([`crate::teleop::VelocityTarget`]).
    #[default]
    Velocity,
    /// Target poses streamed over UDP by a leader arm or a tracked hand
    /// ([`crate::pose_stream::UdpPoseSource`]).
    Udp,
}

/// A leader arm's pose stream (`[teleop.udp]`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UdpPoseConfig {
    /// The address the datagrams come to, `IP:port` (port 0: any free port). Without a
    /// key it must be a loopback address.
    pub listen: String,
    /// The project's key file (`smoothrl keygen`): every datagram must then carry its MAC
    /// (format 2, [`crate::pose_stream`]). Without one the stream is unauthenticated and
    /// listens on loopback only.
    pub key: Option<PathBuf>,
    /// If set, datagrams from any other address are dropped (and counted).
    pub sender: Option<IpAddr>,
    /// A pose older than this is not followed: the target holds where the robot is.
    pub timeout_ms: u64,
    /// Each mapped dim moves towards the pose at most this much per second.
    pub max_speed: f32,
    /// Value `i` of each datagram onto `map[i]`'s action dim; empty: value `i` onto dim
    /// `i`, all of them.
    pub map: Vec<PoseMap>,
}

impl Default for UdpPoseConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:9870".to_owned(),
            key: None,
            sender: None,
            timeout_ms: 100,
            max_speed: 0.5,
            map: Vec::new(),
        }
    }
}

impl UdpPoseConfig {
    /// The map in effect: [`Self::map`], or every dim in order when it is empty.
    pub fn mapping(&self) -> Vec<PoseMap> {
        if self.map.is_empty() {
            (0..ACTION_DIMS)
                .map(|dim| PoseMap {
                    dim,
                    scale: 1.0,
                    offset: 0.0,
                })
                .collect()
        } else {
            self.map.clone()
        }
    }

    /// Checks the address, the numbers and the map (also with `source = "velocity"`, so
    /// a typo shows before anyone switches source).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let Ok(listen) = self.listen.parse::<SocketAddr>() else {
            return Err(ConfigError::Listen(self.listen.clone()));
        };
        if self.key.is_none() && !listen.ip().is_loopback() {
            return Err(ConfigError::Unauthenticated(self.listen.clone()));
        }
        let out_of_range = |name, value: f32, why| ConfigError::OutOfRange { name, value, why };
        if !(1..=10_000).contains(&self.timeout_ms) {
            return Err(out_of_range(
                "timeout_ms",
                self.timeout_ms as f32,
                "must be in [1, 10000]",
            ));
        }
        if !(self.max_speed > 0.0 && self.max_speed <= MAX_MAGNITUDE) {
            return Err(out_of_range(
                "max_speed",
                self.max_speed,
                "must be in (0, 10]",
            ));
        }
        let mut seen = HashSet::new();
        for m in &self.map {
            if m.dim >= ACTION_DIMS {
                return Err(ConfigError::PoseDim {
                    dim: m.dim,
                    why: "is not an S1 action dim (0 to 30)",
                });
            }
            if !seen.insert(m.dim) {
                return Err(ConfigError::PoseDim {
                    dim: m.dim,
                    why: "is mapped twice",
                });
            }
            for (name, value) in [("scale", m.scale), ("offset", m.offset)] {
                if !(value.is_finite() && value.abs() <= MAX_MAGNITUDE) {
                    return Err(out_of_range(name, value, "must be finite, |value| <= 10"));
                }
            }
        }
        Ok(())
    }
}

/// One streamed value onto one action dim: `value * scale + offset`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseMap {
    /// The S1 action dim.
    pub dim: usize,
    /// Multiplies the value.
    #[serde(default = "one")]
    pub scale: f32,
    /// Added after the scale.
    #[serde(default)]
    pub offset: f32,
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
    /// `[teleop.udp] listen` is not a loopback address and no key is set.
    #[error(
        "operator mapping: [teleop.udp] listen = {0:?}: without a key the pose stream \
         listens on loopback only (set [teleop.udp] key to a key file from `smoothrl keygen`)"
    )]
    Unauthenticated(String),
    /// `[teleop.udp] listen` is not an `IP:port`.
    #[error(
        "operator mapping: [teleop.udp] listen = {0:?}: not an IP:port (for example 0.0.0.0:9870)"
    )]
    Listen(String),
    /// A streamed value onto a dim that does not exist, or onto a dim twice.
    #[error("operator mapping: [teleop.udp] map: dim {dim} {why}")]
    PoseDim {
        /// The dim.
        dim: usize,
        /// What is wrong with it.
        why: &'static str,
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
        self.teleop.udp.validate()
    }

    /// The teleoperation source's description, one line.
    pub fn teleop_help(&self) -> String {
        match self.teleop.source {
            TeleopKind::Velocity => {
                "operator teleop: velocity (the gamepad's sticks in absolute mode, the \
                 keyboard's hold)"
                    .to_owned()
            }
            TeleopKind::Udp => {
                let u = &self.teleop.udp;
                format!(
                    "operator teleop: leader poses over udp on {} ({} values per datagram, \
                     timeout {} ms, at most {}/s per dim{}, {})",
                    u.listen,
                    u.mapping().len(),
                    u.timeout_ms,
                    u.max_speed,
                    u.sender
                        .map_or(String::new(), |s| format!(", only from {s}")),
                    u.key.as_ref().map_or_else(
                        || "unauthenticated: loopback only".to_owned(),
                        |k| format!("authenticated with {}", k.display())
                    )
                )
            }
        }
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
        assert_eq!(config.teleop.source, TeleopKind::Velocity);
    }

    #[test]
    fn the_udp_source_is_chosen_and_mapped_in_the_file() {
        let config = OperatorConfig::from_toml_str(
            "[teleop]\nsource = \"udp\"\n[teleop.udp]\nlisten = \"0.0.0.0:9000\"\n\
             key = \"link.key\"\nsender = \"10.0.0.2\"\nmap = [{ dim = 0 }, { dim = 9, scale = -1.0, offset = 0.2 }]\n",
        )
        .expect("valid");
        assert_eq!(config.teleop.source, TeleopKind::Udp);
        let udp = &config.teleop.udp;
        assert_eq!(udp.sender, Some("10.0.0.2".parse().expect("ip")));
        assert_eq!(udp.key.as_deref(), Some(std::path::Path::new("link.key")));
        assert_eq!(udp.mapping().len(), 2);
        assert_eq!(
            (udp.map[1].dim, udp.map[1].scale, udp.map[1].offset),
            (9, -1.0, 0.2)
        );
        // No map: every dim in order.
        let all = UdpPoseConfig::default().mapping();
        assert_eq!(all.len(), ACTION_DIMS);
        assert!(
            all.iter()
                .enumerate()
                .all(|(i, m)| m.dim == i && m.scale == 1.0)
        );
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
            ("[teleop]\nsource = \"vr\"\n", "unknown variant"),
            (
                "[teleop.udp]\nlisten = \"localhost:9870\"\n",
                "not an IP:port",
            ),
            ("[teleop.udp]\nlisten = \"0.0.0.0:9870\"\n", "loopback only"),
            ("[teleop.udp]\ntimeout_ms = 0\n", "timeout_ms"),
            ("[teleop.udp]\nmax_speed = 0.0\n", "max_speed"),
            (
                "[teleop.udp]\nmap = [{ dim = 31 }]\n",
                "not an S1 action dim",
            ),
            (
                "[teleop.udp]\nmap = [{ dim = 3 }, { dim = 3 }]\n",
                "mapped twice",
            ),
            (
                "[teleop.udp]\nmap = [{ dim = 3, offset = nan }]\n",
                "offset",
            ),
            ("[teleop.udp]\nport = 1\n", "unknown field"),
        ] {
            let e = OperatorConfig::from_toml_str(text).expect_err(text);
            assert!(e.to_string().contains(needle), "{text}: {e}");
        }
    }
}
