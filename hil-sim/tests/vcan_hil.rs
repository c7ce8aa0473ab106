//! Hardware-in-the-loop on `vcan0`: the motor nodes (`hil-motors`) and the controller
//! (`hil-controller`) as separate processes, the host side in this test on a loopback TCP
//! port, real CAN frames in between, recorded by `candump -L` and decoded with the shipped
//! DBC by python `cantools` (installed by `cargo xtask setup` into `.deps/python`).
//!
//! Ignored in a plain `cargo test` (it needs `vcan0`); `cargo xtask test` runs it with
//! `--ignored`, directly where the host kernel has vcan, else inside the QEMU micro-VM.
//! Episodes are a few seconds so the target stays well under two minutes there.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "support/vcan.rs"]
mod vcan;

use hil_sim::layout::BUDGET;
use hil_sim::protocol::{FaultKind, Outcome};
use vcan::*;

/// (a) + (b): a whole episode at the servo rate over CAN FD; the bus log decodes with the
/// DBC and stays within every range.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn a_whole_episode_over_vcan_with_separate_processes() {
    let motors = start_motors(true);
    let candump = start_candump();
    let frames = 48;
    let (mut policy, mut watcher) = on_time();
    let s = run_episode(
        &["--output", "servo", "--ratio", "20"],
        &mut policy,
        &mut watcher,
        &toss(frames),
    );
    drop(motors);
    let log = candump.finish();
    eprintln!(
        "episode: {:?} after {} frames, {} reports ({} late), reset {} frames, {:?}",
        s.outcome,
        s.frames,
        s.reports.len(),
        s.late,
        s.reset_frames,
        s.wall
    );
    assert_ne!(s.outcome, Outcome::Aborted, "{:?}", s.faults);
    assert!(s.frames >= frames);
    let seqs: Vec<u32> = s.reports.iter().map(|r| r.seq).collect();
    assert!(seqs.len() >= frames as usize / BUDGET - 2, "{seqs:?}");
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "a report every window: {seqs:?}"
    );
    assert_eq!(s.committed_mismatches, 0);
    let (decoded, ranges) = decode(&log);
    check_ranges(&decoded, &ranges);
    let setpoints = decoded
        .iter()
        .filter(|f| f.name.starts_with("Setpoint"))
        .count();
    let feedback = decoded
        .iter()
        .filter(|f| f.name.starts_with("Feedback"))
        .count();
    eprintln!(
        "candump: {} frames decoded ({setpoints} setpoint, {feedback} feedback)",
        decoded.len()
    );
    assert!(setpoints > 0 && feedback > 0);
    assert!(
        decoded.iter().all(|f| f.name.ends_with("_FD")),
        "FD frames only"
    );
}

/// (c) + (b): chunks from decision 3 on never come: the executor falls back onto the tail
/// (late, fallback), then safe-stops (`Fault{TailExhausted}`, `EpisodeEnd{Aborted}`), and
/// every report's issued frames are exactly the setpoints the bus carried.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn late_chunks_fall_back_then_safe_stop_and_reports_match_the_bus() {
    let motors = start_motors(false);
    let candump = start_setpoint_candump();
    let (policy, mut watcher) = on_time();
    let mut policy = policy.with_delay(|seq, latency| (seq < 3).then_some(latency));
    let s = run_episode(
        &["--output", "frame", "--classic"],
        &mut policy,
        &mut watcher,
        &toss(120),
    );
    let log = candump.stop();
    drop(motors);
    eprintln!(
        "episode: {:?}, {} reports, late {}, fallback {}, faults {:?}, end {:?}",
        s.outcome,
        s.reports.len(),
        s.late,
        s.fallback,
        s.faults,
        s.controller_end
    );
    assert_eq!(s.outcome, Outcome::Aborted);
    assert!(
        s.late >= 1 && s.fallback >= 1,
        "late {} fallback {}",
        s.late,
        s.fallback
    );
    assert!(
        s.faults.iter().any(|f| f.kind == FaultKind::TailExhausted),
        "{:?}",
        s.faults
    );
    assert_eq!(s.controller_end.map(|e| e.outcome), Some(Outcome::Aborted));
    let (decoded, ranges) = decode(&log);
    check_ranges(&decoded, &ranges);
    check_reports_against_bus(&s, &setpoint_ticks(&decoded));
}

/// The controller process measures each tick's lateness at 600 Hz and the host's episode
/// summary holds it: the rate, a tick count that covers the episode's frames, ordered
/// quantiles.
#[test]
#[ignore = "needs vcan0: run by `cargo xtask test` (QEMU micro-VM where the kernel has no CAN)"]
fn the_loop_lateness_histogram_reaches_the_host() {
    let motors = start_motors(true);
    let frames = 48;
    let (mut policy, mut watcher) = on_time();
    let s = run_episode(
        &["--output", "servo", "--ratio", "20"],
        &mut policy,
        &mut watcher,
        &toss(frames),
    );
    drop(motors);
    let l = s
        .lateness
        .expect("no lateness summary in the episode summary");
    eprintln!("lateness: {l:?}");
    assert_eq!(l.tick_rate_hz, 600, "{l:?}");
    let covered = u64::from(l.ticks) + u64::from(l.skipped);
    assert!(
        covered >= u64::from(s.frames) * 20,
        "{l:?}, {} frames",
        s.frames
    );
    // Not more ticks than the controller could have run since it started (60 s at most).
    assert!(l.ticks <= 600 * 60, "{l:?}");
    assert!(
        l.p50_us <= l.p99_us && l.p99_us <= l.p999_us && l.p999_us <= l.max_us,
        "{l:?}"
    );
    assert!(l.missed <= l.ticks, "{l:?}");
}
