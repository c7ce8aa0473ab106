//! A person at the robot as SmoothRL's [`host_core::Operator`]: a keyboard in the
//! terminal, a gamepad, or a script, all through one mapping.
//!
//! * [`event`]: device-independent input events (keys, gamepad buttons and axes).
//! * [`config`]: the mapping file (TOML): which key marks success or failure, starts and
//!   stops an intervention, aborts; which axes move which trainable dims, at what gain
//!   and bound, behind which dead-man button, with what dead zone.
//! * [`mapping`]: the [`Mapper`], the one state machine from events to interventions,
//!   outcomes and aborts; tested with scripted events.
//! * [`teleop`]: where an absolute intervention's frames come from ([`TeleopSource`]),
//!   chosen in the mapping's `[teleop]`: the gamepad's velocity commands integrated into
//!   an absolute target, or
//! * [`pose_stream`]: a leader arm's target poses over UDP, checked datagram by datagram.
//! * [`source`]: where events come from: device threads through a channel, or a script
//!   of events at session moments (tests and automation).
//! * [`keyboard`], [`gamepad`] (feature `gamepad`, on by default): the devices, thin layers
//!   over the mapping.
//! * [`human`]: [`HumanOperator`], the `Operator` a real-robot session runs with.
//!
//! The outcome is the paper's sparse binary reward: success 1, failure 0 (an aborted
//! episode ends too, with reward 0); an episode nobody labels ends at its frame limit as a
//! failure.

pub mod config;
pub mod event;
#[cfg(feature = "gamepad")]
pub mod gamepad;
pub mod human;
pub mod keyboard;
pub mod mapping;
pub mod pose_stream;
pub mod source;
pub mod teleop;

pub use config::{ConfigError, GamepadMode, OperatorConfig, TeleopKind, UdpPoseConfig};
pub use event::{Axis, Button, InputEvent, Key};
pub use human::{HumanCounters, HumanOperator, apply_command};
pub use keyboard::DeviceError;
pub use mapping::{Command, Effect, Mapper};
pub use pose_stream::{PacketError, PoseCounters, UdpPoseSource};
pub use source::{ChannelSource, Flow, InputSource, Moment, ScriptError, ScriptSource};
pub use teleop::{TeleopSource, VelocityTarget};

/// One S1 frame's action.
pub type Action = host_core::Action;

/// Why an operator could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum OperatorError {
    /// A device (the terminal, the pose stream's socket) could not be opened.
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// The script does not parse.
    #[error(transparent)]
    Script(#[from] ScriptError),
}

/// A keyboard operator: raw-mode keys on their own thread, absolute interventions from
/// the configured teleoperation source. Fails at once without a terminal on stdin.
pub fn keyboard_operator(config: OperatorConfig) -> Result<HumanOperator, DeviceError> {
    let teleop = teleop::from_config(&config.teleop)?;
    let (tx, rx) = std::sync::mpsc::channel();
    let keyboard = keyboard::Keyboard::start(tx)?;
    let source = ChannelSource::new(rx, vec![Box::new(keyboard)]);
    Ok(HumanOperator::with_teleop(config, Box::new(source), teleop))
}

/// A gamepad operator: the gamepad for interventions, the keyboard for outcomes, aborts
/// and resets. Without a gamepad (none connected, no gamepad support in this build, or
/// the library failed) it is the keyboard operator; the second value then says why.
/// Fails at once without a terminal on stdin.
pub fn gamepad_operator(
    config: OperatorConfig,
) -> Result<(HumanOperator, Result<String, DeviceError>), DeviceError> {
    let teleop = teleop::from_config(&config.teleop)?;
    let (tx, rx) = std::sync::mpsc::channel();
    let keyboard = keyboard::Keyboard::start(tx.clone())?;
    #[cfg_attr(not(feature = "gamepad"), allow(unused_mut))]
    let mut devices: Vec<Box<dyn Send>> = vec![Box::new(keyboard)];
    #[cfg(feature = "gamepad")]
    let pad = gamepad::Gamepad::start(tx).map(|pad| {
        let name = pad.name().to_owned();
        devices.push(Box::new(pad));
        name
    });
    #[cfg(not(feature = "gamepad"))]
    let pad = {
        drop(tx);
        Err(DeviceError::Gamepad(
            "this build has no gamepad support (feature `gamepad` of host-operator)".to_owned(),
        ))
    };
    let source = ChannelSource::new(rx, devices);
    Ok((
        HumanOperator::with_teleop(config, Box::new(source), teleop),
        pad,
    ))
}

/// A scripted operator ([`source`]'s format), for tests and automation, absolute
/// interventions from the configured teleoperation source.
pub fn script_operator(
    config: OperatorConfig,
    script: &str,
) -> Result<HumanOperator, OperatorError> {
    let source = ScriptSource::parse(script)?;
    let teleop = teleop::from_config(&config.teleop)?;
    Ok(HumanOperator::with_teleop(config, Box::new(source), teleop))
}
