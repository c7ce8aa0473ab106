//! The `hil-motors` binary as a separate process on `vcan0`, driven by a controller socket
//! in this test; `candump -L` (can-utils), where installed, records the bus meanwhile and
//! every frame it saw must be one of the layout's.
//!
//! Ignored in a plain `cargo test` (it needs `vcan0`); `cargo xtask test` runs it with
//! `--ignored`, directly where the host kernel has vcan, else inside the QEMU micro-VM.

use hil_sim::bus::{CanBus, SocketCanBus};
use hil_sim::motors::process::READY_LINE;
use hil_sim::protocol::can::{CanLayout, CanMode, feedback_id, setpoint_id};
use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const D: usize = 31;

fn iface() -> String {
    std::env::var("SMOOTHRL_VCAN").unwrap_or_else(|_| "vcan0".to_owned())
}

/// Kills the child when the test ends, however it ends.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `hil-motors` and waits for its ready line.
fn start_motors(mode: CanMode) -> Reaped {
    let mut command = Command::new(env!("CARGO_BIN_EXE_hil-motors"));
    command
        .args(["--iface", &iface(), "--servo-rate-hz", "600", "--ideal"])
        .args(["--duration-s", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    if mode == CanMode::Fd {
        command.arg("--fd");
    }
    let mut child = command.spawn().expect("start hil-motors");
    let stdout = child.stdout.take().expect("stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let child = Reaped(child);
    // Generous: under software emulation a process start takes a while.
    let line = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("hil-motors printed nothing within 30 s");
    assert!(
        line.starts_with(READY_LINE),
        "unexpected first line: {line}"
    );
    assert!(line.contains("nodes=1,2,3,4,5"), "{line}");
    child
}

/// `candump -L <iface>` if can-utils is installed (it exits after 1.5 s of silence), once
/// it has logged its first frame (the nodes' feedback flows all the time), so the test's
/// traffic is not sent before it listens. Its lines come on a channel from a reader thread,
/// so a full pipe never stalls it.
fn start_candump() -> Option<Candump> {
    let child = Command::new("candump")
        .args(["-L", "-T", "1500", &iface()])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn();
    let mut child = match child {
        Ok(child) => child,
        Err(e) => {
            eprintln!("candump not available ({e}): skipping the bus-log check");
            return None;
        }
    };
    let out = child.stdout.take().expect("stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let child = Reaped(child);
    let first = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("candump logged nothing within 30 s");
    assert!(first.contains(&iface()), "not a candump -L line: {first}");
    Some(Candump {
        child,
        first,
        rest: rx,
    })
}

/// A running candump and its log.
struct Candump {
    child: Reaped,
    first: String,
    rest: mpsc::Receiver<String>,
}

/// Drives the nodes with one setpoint vector until their feedback matches it.
fn drive_until_matched(mode: CanMode, setpoints: &[f32; D]) -> Duration {
    let layout = CanLayout::S1;
    let mut bus = SocketCanBus::open(&iface()).expect("open vcan");
    let start = Instant::now();
    let mut measured = [None; D];
    let mut seq = 0u8;
    let want: Vec<Option<f32>> = setpoints
        .iter()
        .zip(layout.scales())
        .map(|(&v, s)| s.to_raw(v).map(|(raw, _)| s.to_physical(raw)))
        .collect();
    while start.elapsed() < Duration::from_secs(20) {
        layout
            .pack_setpoints_with(seq, setpoints, mode, |f| {
                bus.send(0, &f).expect("send setpoint");
            })
            .expect("pack");
        seq = seq.wrapping_add(1);
        let deadline = Instant::now() + Duration::from_millis(5);
        while let Some(frame) = bus
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .expect("recv")
        {
            if let Ok(fb) = layout.decode_feedback(&frame) {
                assert_eq!(fb.mode, mode);
                for (d, &v) in fb.channels.dims().zip(fb.channels.values()) {
                    measured[d] = Some(v);
                }
            }
        }
        if measured.iter().zip(&want).all(|(m, w)| m == w) {
            return start.elapsed();
        }
    }
    panic!("feedback never matched the setpoints: {measured:?}");
}

/// Ids of the frames in `candump -L` lines (`(time) iface ID#DATA` or `ID##FDATA`).
fn candump_ids(log: &str) -> Vec<u32> {
    log.lines()
        .filter_map(|line| line.split_whitespace().nth(2))
        .filter_map(|frame| frame.split('#').next())
        .filter_map(|id| u32::from_str_radix(id, 16).ok())
        .collect()
}

fn layout_ids(mode: CanMode) -> BTreeSet<u32> {
    let mut ids = BTreeSet::new();
    for g in CanLayout::S1.groups() {
        let frames = match mode {
            CanMode::Classic => g.channels.div_ceil(3),
            CanMode::Fd => 1,
        };
        for index in 0..frames {
            ids.insert(setpoint_id(g.node, index, mode));
            ids.insert(feedback_id(g.node, index, mode));
        }
    }
    ids
}

fn check(mode: CanMode) {
    let mut motors = start_motors(mode);
    let candump = start_candump();
    let mut sp = [0.0f32; D];
    for (i, v) in sp.iter_mut().enumerate() {
        *v = if (27..29).contains(&i) {
            0.25
        } else {
            0.01 * i as f32 - 0.1
        };
    }
    let took = drive_until_matched(mode, &sp);
    eprintln!("{mode:?}: feedback matched after {took:?}");
    // A second setpoint: the process follows, not just echoes a constant.
    sp[0] = 0.5;
    drive_until_matched(mode, &sp);

    // Stop the bus traffic; candump exits on the silence and flushes its log.
    let _ = motors.0.kill();
    let status = motors.0.wait().expect("wait hil-motors");
    assert!(!status.success(), "killed, not finished");
    if let Some(mut candump) = candump {
        let deadline = Instant::now() + Duration::from_secs(20);
        let exit = loop {
            if let Some(exit) = candump.child.0.try_wait().expect("candump status") {
                break Some(exit);
            }
            if Instant::now() > deadline {
                // SIGINT: candump stops and flushes, as on Ctrl-C.
                let _ = Command::new("kill")
                    .args(["-INT", &candump.child.0.id().to_string()])
                    .status();
                std::thread::sleep(Duration::from_secs(1));
                // Still there: SIGKILL, so the reader sees the pipe close.
                let _ = candump.child.0.kill();
                break None;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        // The channel closes once candump is gone and its pipe drained.
        let log: String = std::iter::once(candump.first)
            .chain(candump.rest.iter())
            .map(|line| line + "\n")
            .collect();
        let ids = candump_ids(&log);
        assert!(
            !ids.is_empty(),
            "candump ({exit:?}) recorded nothing:\n{log}"
        );
        let expected = layout_ids(mode);
        let unknown: BTreeSet<u32> = ids
            .iter()
            .copied()
            .filter(|id| !expected.contains(id))
            .collect();
        assert!(
            unknown.is_empty(),
            "{mode:?}: ids outside the layout: {unknown:x?}"
        );
        let seen: BTreeSet<u32> = ids.into_iter().collect();
        assert_eq!(
            seen, expected,
            "{mode:?}: every setpoint and feedback id was on the bus"
        );
        if mode == CanMode::Fd {
            assert!(log.contains("##"), "FD frames are logged as FD");
        }
        eprintln!(
            "{mode:?}: candump saw {} frames, all in the layout",
            log.lines().count()
        );
    }
}

/// Both modes in one test: the two share `vcan0`, so they must not overlap.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn hil_motors_process_follows_setpoints_over_vcan() {
    check(CanMode::Fd);
    check(CanMode::Classic);
}

#[test]
fn candump_lines_parse() {
    let log =
        "(1700000000.000001) vcan0 310##0010203\n(1700000000.000002) vcan0 210#0102030405060708\n";
    assert_eq!(candump_ids(log), [0x310, 0x210]);
    assert_eq!(layout_ids(CanMode::Fd).len(), 10);
    assert_eq!(layout_ids(CanMode::Classic).len(), 22);
}
