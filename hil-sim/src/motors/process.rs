//! The motor nodes as a real-time process on a SocketCAN interface (`hil-motors`).
//!
//! A controller in another process drives them over `vcan0` (or a real bus) exactly as it
//! would drive the robot's nodes.

use super::{BankCounters, MotorConfig, MotorError, MotorNodes, NodeCounters};
use crate::bus::{BusError, SocketCanBus};
use core::fmt;
use protocol::can::CanMode;
use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What `hil-motors` runs.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessConfig {
    /// SocketCAN interface, e.g. `vcan0`.
    pub iface: String,
    /// The motor bank; its `mode` decides classic or FD feedback.
    pub motors: MotorConfig,
    /// Stop after this long; `None`: until `shutdown`.
    pub duration: Option<Duration>,
}

impl ProcessConfig {
    /// S1 nodes with plausible dynamics on `iface`, until shut down.
    pub fn s1(iface: &str, mode: CanMode) -> Self {
        Self {
            iface: iface.to_owned(),
            motors: MotorConfig::s1(mode),
            duration: None,
        }
    }
}

/// What a finished run did.
#[derive(Debug, Clone, PartialEq)]
pub struct ProcessReport {
    /// Wall time the nodes ran.
    pub elapsed: Duration,
    /// Servo ticks skipped because the loop fell more than a few ticks behind.
    pub skipped_ticks: u64,
    /// Bank counters.
    pub bank: BankCounters,
    /// Per node: id and counters.
    pub nodes: Vec<(u8, NodeCounters)>,
}

impl fmt::Display for ProcessReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let b = &self.bank;
        writeln!(
            f,
            "hil-motors: {:.1} s, {} ticks ({} skipped), {} frames in ({} other, {} undecodable), \
             {} feedback frames out ({} refused), {} ticks found the bus off",
            self.elapsed.as_secs_f64(),
            b.ticks,
            self.skipped_ticks,
            b.frames_received,
            b.other_frames,
            b.decode_errors,
            b.feedback_sent,
            b.send_errors,
            b.bus_off
        )?;
        for (id, c) in &self.nodes {
            writeln!(
                f,
                "  node {id}: {} setpoint frames, {} ticks applied, {} lost, {} repeated, \
                 {} incomplete, {} timeouts",
                c.frames, c.applied, c.lost, c.repeated, c.incomplete, c.timeouts
            )?;
        }
        Ok(())
    }
}

/// Why the process stopped with an error.
#[derive(Debug)]
pub enum ProcessError {
    /// The interface could not be opened.
    Open {
        /// Interface name.
        iface: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A bad motor configuration.
    Motors(MotorError),
    /// Reading the bus failed.
    Bus(BusError),
}

impl fmt::Display for ProcessError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Open { iface, source } => write!(
                f,
                "cannot open CAN interface {iface}: {source} (does it exist and is it up? \
                 `ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 up`)"
            ),
            Self::Motors(e) => write!(f, "{e}"),
            Self::Bus(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ProcessError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Self::Open { source, .. } => Some(source),
            Self::Motors(e) => Some(e),
            Self::Bus(e) => Some(e),
        }
    }
}

/// The line `run` prints on stdout once the nodes listen (a supervisor may wait for it).
pub const READY_LINE: &str = "hil-motors: ready";

/// A loop this many ticks late skips ahead rather than sending a burst of stale feedback.
const MAX_TICKS_BEHIND: u64 = 5;

/// Runs the nodes in real time on `config.iface` until `shutdown` is set or
/// `config.duration` has passed. Prints [`READY_LINE`] (and the setup) on stdout once the
/// socket is open.
pub fn run(config: &ProcessConfig, shutdown: &AtomicBool) -> Result<ProcessReport, ProcessError> {
    let bus = SocketCanBus::open(&config.iface).map_err(|source| ProcessError::Open {
        iface: config.iface.clone(),
        source,
    })?;
    let mut nodes = MotorNodes::s1(bus, config.motors.clone()).map_err(ProcessError::Motors)?;
    let mode = match config.motors.mode {
        CanMode::Classic => "classic",
        CanMode::Fd => "fd",
    };
    let ids: Vec<String> = nodes.nodes().iter().map(|n| n.id().to_string()).collect();
    {
        let mut out = std::io::stdout().lock();
        // A closed stdout must not stop the nodes.
        let _ = writeln!(
            out,
            "{READY_LINE} iface={} mode={mode} servo_rate_hz={} nodes={}",
            config.iface,
            config.motors.servo_rate_hz,
            ids.join(",")
        );
        let _ = out.flush();
    }

    let period = Duration::from_secs(1) / config.motors.servo_rate_hz.max(1);
    let period_us = u64::try_from(period.as_micros()).unwrap_or(u64::MAX).max(1);
    let started = Instant::now();
    let mut skipped_ticks = 0;
    loop {
        let elapsed = started.elapsed();
        if shutdown.load(Ordering::Relaxed) || config.duration.is_some_and(|d| elapsed >= d) {
            break;
        }
        let now = u64::try_from(elapsed.as_micros()).unwrap_or(u64::MAX);
        if now.saturating_sub(nodes.next_tick_at()) > MAX_TICKS_BEHIND * period_us {
            skipped_ticks += nodes.skip_to(now);
        }
        nodes.advance_to(now).map_err(ProcessError::Bus)?;
        let next = Duration::from_micros(nodes.next_tick_at());
        if let Some(wait) = next.checked_sub(started.elapsed()) {
            std::thread::sleep(wait);
        }
    }
    Ok(ProcessReport {
        elapsed: started.elapsed(),
        skipped_ticks,
        bank: nodes.counters(),
        nodes: nodes
            .nodes()
            .iter()
            .map(|n| (n.id(), n.counters()))
            .collect(),
    })
}
