//! The simulator's loop on the real stack (the base policy's calibration is in
//! `base_policy.rs`): the cost of pausing, reproducibility down to the bus traffic, what
//! the reports say against what the bus carried, bus faults, late chunks and the safe stop.

use hil_sim::base_policy::{LatencyModel, VlaFaults};
use hil_sim::bus::{BusConfig, BusEndpoint, CanBus, FaultPlan, FaultRates};
use hil_sim::clock::SimDuration;
use hil_sim::episode::ExecutionMode;
use hil_sim::layout::{ACTION_DIMS, BUDGET, Effector, HORIZON};
use hil_sim::operator::{InterventionMode, OperatorConfig, SimOperator};
use hil_sim::oracle::OracleActor;
use hil_sim::sim_loop::{SimEpisode, SimLoop, StackConfig, evaluate, evaluate_with};
use hil_sim::tasks::{TaskConfig, TaskKind};
use protocol::can::{CanFrame, CanLayout, CanMode};
use protocol::{FaultKind, Outcome};

const SEEDS: u64 = 3;

fn mean_rate(kind: TaskKind, mode: ExecutionMode, seeds: u64) -> (f64, Vec<usize>) {
    let per_seed: Vec<usize> = (0..seeds)
        .map(|s| evaluate(kind, s, mode).successes())
        .collect();
    let total: usize = per_seed.iter().sum();
    (
        total as f64 / (seeds as usize * kind.eval_size()) as f64,
        per_seed,
    )
}

/// A bus whose receive queues hold a whole episode, so a monitor can read it at the end.
fn roomy() -> StackConfig {
    StackConfig {
        bus: BusConfig {
            rx_capacity: 1 << 20,
            ..BusConfig::default()
        },
        ..StackConfig::s1()
    }
}

fn drain(monitor: &mut BusEndpoint) -> Vec<CanFrame> {
    std::iter::from_fn(|| monitor.recv(u64::MAX).ok().flatten()).collect()
}

/// Runs `lp` with a monitor on its bus; the episode and every frame the bus carried.
fn run_watched(lp: SimLoop) -> (SimEpisode, Vec<CanFrame>) {
    let mut monitor = lp.bus().endpoint();
    let episode = lp.run_full();
    let frames = drain(&mut monitor);
    (episode, frames)
}

/// The setpoint ticks on the bus, decoded: one action per `seq` run of setpoint frames.
fn setpoint_ticks(frames: &[CanFrame]) -> Vec<[f32; ACTION_DIMS]> {
    let layout = CanLayout::S1;
    let mut ticks: Vec<(u8, [f32; ACTION_DIMS])> = Vec::new();
    for frame in frames {
        let Ok(sp) = layout.decode_setpoint(frame) else {
            continue;
        };
        match ticks.last_mut() {
            Some((seq, action)) if *seq == sp.seq => sp.channels.copy_into(action),
            _ => {
                let mut action = [f32::NAN; ACTION_DIMS];
                sp.channels.copy_into(&mut action);
                ticks.push((sp.seq, action));
            }
        }
    }
    ticks.into_iter().map(|(_, a)| a).collect()
}

#[test]
fn asynchronous_toss_beats_synchronous_toss_on_the_real_executor() {
    let (async_rate, _) = mean_rate(TaskKind::Toss, ExecutionMode::Asynchronous, SEEDS);
    let (sync_rate, _) = mean_rate(TaskKind::Toss, ExecutionMode::Synchronous, SEEDS);
    assert!(
        async_rate >= sync_rate + 0.25,
        "async {async_rate:.2} vs sync {sync_rate:.2}"
    );

    // The synchronous robot holds at every chunk boundary and is never late.
    let config = TaskConfig::new(TaskKind::Toss, 7);
    let a = SimLoop::new(config, 2, ExecutionMode::Asynchronous).run_full();
    let s = SimLoop::new(config, 2, ExecutionMode::Synchronous).run_full();
    assert_eq!(a.record.smoothness.pauses, 0);
    assert_eq!(a.stack.tx.hold_ticks, 0);
    assert_eq!(
        s.record.smoothness.pauses as usize,
        s.record.decisions.len()
    );
    assert!(
        s.record
            .decisions
            .iter()
            .all(|d| !d.late && d.pause_frames > 0)
    );
    // Every hold frame is on the bus (the episode may end inside the last hold).
    let paused: u32 = s.record.decisions.iter().map(|d| d.pause_frames).sum();
    let held = s.record.frames.iter().filter(|f| f.paused).count() as u64;
    assert_eq!(s.stack.tx.hold_ticks, held);
    assert!(held <= u64::from(paused) && held + 12 > u64::from(paused));
    assert_eq!(s.stack.executor.late_chunks, 0);
    assert!(s.stack.rejected.is_empty());
    assert!(
        s.stack.nodes.iter().all(|n| n.timeouts == 0),
        "holds keep the drives fed"
    );
    // The pauses' jerk, without the policy's sampling faults.
    let smooth = |mode| {
        SimLoop::new(config, 2, mode)
            .with_vla_faults(VlaFaults::NONE)
            .run()
    };
    let (a, s) = (
        smooth(ExecutionMode::Asynchronous),
        smooth(ExecutionMode::Synchronous),
    );
    let right = Effector::Right as usize;
    let (ja, js) = (
        a.smoothness.effectors[right].episode.rms_jerk,
        s.smoothness.effectors[right].episode.rms_jerk,
    );
    assert!(js > 2.0 * ja, "sync jerk {js} vs async {ja}");
}

#[test]
fn an_oracle_residual_within_the_bound_still_fixes_toss_on_the_real_stack() {
    let total: usize = (0..SEEDS)
        .map(|s| {
            evaluate_with(TaskKind::Toss, s, ExecutionMode::Asynchronous, |lp| {
                lp.with_actor(OracleActor::new(TaskKind::Toss))
            })
            .successes()
        })
        .sum();
    let rate = total as f64 / (SEEDS as usize * TaskKind::Toss.eval_size()) as f64;
    assert!(rate >= 0.90, "oracle toss success {rate:.2}");
}

#[test]
fn a_seed_reproduces_an_episode_and_its_bus_traffic_bit_for_bit() {
    let faults = FaultPlan::none(5)
        .with_tx(FaultRates {
            drop: 0.01,
            corrupt: 0.01,
            ..FaultRates::NONE
        })
        .with_rx(FaultRates {
            drop: 0.01,
            ..FaultRates::NONE
        });
    let stacks = [
        roomy(),
        StackConfig {
            bus: roomy().bus,
            ..StackConfig::s1_servo(20)
        },
        roomy().with_faults(faults),
    ];
    for (n, stack) in stacks.into_iter().enumerate() {
        for mode in [ExecutionMode::Asynchronous, ExecutionMode::Synchronous] {
            for kind in TaskKind::ALL {
                if n > 0 && kind != TaskKind::Toss {
                    continue;
                }
                let config = TaskConfig::new(kind, 1);
                let run = |seed| {
                    let lp = SimLoop::with_stack_config(config, seed, mode, stack.clone())
                        .expect("valid stack");
                    let op =
                        SimOperator::new(kind, OperatorConfig::new(InterventionMode::Residual));
                    run_watched(lp.with_operator(op))
                };
                let (a, bus_a) = run(42);
                let (b, bus_b) = run(42);
                let bits = |e: &SimEpisode| {
                    e.record
                        .frames
                        .iter()
                        .map(|f| (f.issued.0.map(f32::to_bits), f.state.0.map(f32::to_bits)))
                        .collect::<Vec<_>>()
                };
                assert_eq!(bits(&a), bits(&b));
                assert_eq!(a, b, "stack {n} {mode:?} {}", kind.name());
                assert!(!bus_a.is_empty());
                assert_eq!(bus_a, bus_b);
                let (c, bus_c) = run(43);
                assert_ne!(a.record.frames, c.record.frames, "another seed");
                assert_ne!(bus_a, bus_c);
            }
        }
    }
}

#[test]
fn reports_are_what_the_bus_carried_and_what_the_next_request_committed() {
    for kind in TaskKind::ALL {
        for index in [0, 3] {
            let config = TaskConfig::new(kind, index);
            // Configuration 0 with the plan alone, 3 with the policy's sampling faults.
            let faults = match index {
                0 => VlaFaults::NONE,
                _ => VlaFaults::calibrated(kind),
            };
            let lp = SimLoop::with_stack_config(config, 7, ExecutionMode::Asynchronous, roomy())
                .expect("valid stack")
                .with_vla_faults(faults);
            let (episode, frames) = run_watched(lp);
            let record = &episode.record;
            let ticks = setpoint_ticks(&frames);
            // Frame mode, asynchronous: one tick per frame, tick t is episode frame t.
            assert_eq!(ticks.len(), record.frames.len());
            assert_eq!(episode.stack.tx.ticks as usize, ticks.len());
            let scales = CanLayout::S1.scales();
            assert!(!record.reports.is_empty());
            for report in &record.reports {
                let first = (report.seq as usize + 1) * BUDGET;
                for (i, issued) in report.issued.iter().enumerate() {
                    let bus = &ticks[first + i];
                    for d in 0..ACTION_DIMS {
                        let err = (bus[d] - issued.0[d]).abs();
                        assert!(
                            err <= scales[d].scale / 2.0 + 1e-7,
                            "{} #{index} seq {} frame {i} dim {d}: bus {} vs report {}",
                            kind.name(),
                            report.seq,
                            bus[d],
                            issued.0[d]
                        );
                    }
                    assert_eq!(issued, &record.frames[first + i].issued);
                }
                let next = &record.requests[report.seq as usize + 1];
                assert_eq!(next.committed, report.issued, "seq {}", report.seq);
            }
            // The plan passes the limits unclamped; the faults' jitter meets the jerk
            // limit now and then (a real executor limits a real VLA's jitter too).
            let clamps = episode.stack.executor.clamps;
            if index == 0 {
                assert_eq!(clamps.total(), 0, "unclamped");
            } else {
                assert_eq!(clamps.position + clamps.velocity, 0, "{clamps:?}");
            }
        }
    }

    // The servo stage: the reports carry the frame-rate setpoints, the bus the
    // interpolation of them on CAN FD, at the servo rate.
    let config = TaskConfig::new(TaskKind::Toss, 2);
    let stack = StackConfig {
        bus: roomy().bus,
        ..StackConfig::s1_servo(20)
    };
    let lp = SimLoop::with_stack_config(config, 7, ExecutionMode::Asynchronous, stack)
        .expect("valid stack");
    let (episode, frames) = run_watched(lp);
    let record = &episode.record;
    for report in &record.reports {
        assert_eq!(
            record.requests[report.seq as usize + 1].committed,
            report.issued
        );
    }
    let ticks = setpoint_ticks(&frames);
    assert_eq!(ticks.len(), 20 * record.frames.len());
    assert!(
        frames
            .iter()
            .filter_map(|f| CanLayout::S1.decode_setpoint(f).ok())
            .all(|sp| sp.mode == CanMode::Fd)
    );
    assert_eq!(episode.stack.executor.servo_clamps.total(), 0);
    // At the start of frame t + 2 the cubic B-spline is at (P[t-1] + 4 P[t] + P[t+1]) / 6
    // (two frames of group delay), and the servo limiter lets it through unchanged.
    let p = |t: usize| record.frames[t].issued.0;
    for t in 1..record.frames.len() - 2 {
        let bus = &ticks[20 * (t + 2)];
        let (before, now, after) = (p(t - 1), p(t), p(t + 1));
        for (d, (&on_bus, scale)) in bus.iter().zip(CanLayout::S1.scales()).enumerate() {
            let spline = (before[d] + 4.0 * now[d] + after[d]) / 6.0;
            assert!(
                (on_bus - spline).abs() <= scale.scale / 2.0 + 1e-5,
                "frame {t} dim {d}: bus {on_bus} vs spline {spline}"
            );
        }
    }
}

#[test]
fn dropped_and_corrupted_frames_are_survived_and_counted() {
    let faults = FaultPlan::none(11)
        .with_tx(FaultRates {
            drop: 0.02,
            corrupt: 0.01,
            ..FaultRates::NONE
        })
        .with_rx(FaultRates {
            drop: 0.02,
            corrupt: 0.01,
            ..FaultRates::NONE
        });
    for kind in TaskKind::ALL {
        let config = TaskConfig::new(kind, 0);
        let lp = SimLoop::new(config, 3, ExecutionMode::Asynchronous)
            .with_faults(faults.clone())
            .expect("valid plan");
        let episode = lp.run_full();
        let record = &episode.record;
        // The run completes: the task is decided or its time is up; no safe stop.
        assert!(
            record.status.is_terminal() || record.frames.len() == kind.episode_frames() as usize,
            "{}: {:?} after {} frames",
            kind.name(),
            record.status,
            record.frames.len()
        );
        assert_ne!(record.outcome, Outcome::Aborted);
        assert!(episode.stack.faults.is_empty());
        let injected = episode.stack.bus_faults.expect("fault layer");
        assert!(injected.tx.dropped > 0 && injected.tx.corrupted > 0);
        assert!(injected.rx.dropped > 0 && injected.rx.corrupted > 0);
        // The drives saw the losses in their sequence numbers...
        let lost: u64 = episode.stack.nodes.iter().map(|n| n.lost).sum();
        let incomplete: u64 = episode.stack.nodes.iter().map(|n| n.incomplete).sum();
        assert!(
            lost > 0 && incomplete > 0,
            "nodes: {:?}",
            episode.stack.nodes
        );
        // ...and the controller in the feedback's.
        let fb = episode.stack.feedback;
        assert!(fb.lost > 0, "{fb:?}");
        assert!(fb.frames > 0);
        // Nothing was dropped inside the executor: every report is still complete.
        assert_eq!(episode.stack.executor.events_dropped, 0);
        for report in &record.reports {
            assert_eq!(
                record.requests[report.seq as usize + 1].committed,
                report.issued
            );
        }
    }
}

#[test]
fn a_forced_overrun_falls_back_to_the_tail_and_is_flagged() {
    let config = TaskConfig::new(TaskKind::Toss, 4);
    let late_seq = 5;
    let episode = SimLoop::new(config, 1, ExecutionMode::Asynchronous)
        .with_latency_override(move |seq, drawn| {
            Some(if seq == late_seq {
                SimDuration::from_millis(260)
            } else {
                drawn.min(SimDuration::from_millis(180))
            })
        })
        .run_full();
    let record = &episode.record;
    let k = late_seq as usize;
    assert!(record.decisions[k].late);
    assert!(
        record
            .decisions
            .iter()
            .filter(|d| (d.seq as usize) < record.decisions.len() - 2)
            .all(|d| d.late == (d.seq as usize == k))
    );
    let report = record
        .reports
        .iter()
        .find(|r| r.seq as usize == k)
        .expect("report of the late window");
    // The stale answer came in during that window, so the window also counts it rejected.
    assert!(report.flags.late && report.flags.fallback && report.flags.rejected);
    assert!(
        record
            .reports
            .iter()
            .filter(|r| r.seq as usize != k)
            .all(|r| !r.flags.late && !r.flags.fallback)
    );
    // The window came from chunk k-1's tail, and that is what request k+1 committed.
    assert_eq!(
        record.requests[k + 1].committed[..],
        record.chunks[k - 1].frames[2 * BUDGET..3 * BUDGET]
    );
    assert_eq!(report.issued, record.requests[k + 1].committed);
    assert_eq!(episode.stack.executor.late_chunks, 1);
    assert_eq!(episode.stack.executor.rejects.stale, 1);
    assert!(matches!(
        episode.stack.rejected[..],
        [(seq, firmware_core::RejectReason::Stale { .. })] if seq == late_seq
    ));
    assert_ne!(record.outcome, Outcome::Aborted);
}

#[test]
fn a_host_that_never_answers_in_time_runs_the_tail_out_into_a_safe_stop() {
    let config = TaskConfig::new(TaskKind::BoxOpen, 0);
    // Every answer overruns the budget, except the first one.
    let episode = SimLoop::new(config, 3, ExecutionMode::Asynchronous)
        .with_latency(LatencyModel::ALWAYS_LATE)
        .with_latency_override(|seq, drawn| {
            Some(if seq == 0 {
                SimDuration::from_millis(150)
            } else {
                drawn
            })
        })
        .run_full();
    let record = &episode.record;
    assert_eq!(record.outcome, Outcome::Aborted);
    // Chunk 0 covers frames [0, H): its tail runs out at frame H, inside the window planned
    // at the decision frame before it.
    let stop = HORIZON as u32;
    assert_eq!(episode.stack.faults.len(), 1);
    let fault = episode.stack.faults[0];
    assert_eq!(fault.kind, FaultKind::TailExhausted);
    assert_eq!(fault.frame, stop);
    let end = episode
        .stack
        .executor_end
        .expect("the executor ended the episode");
    assert_eq!((end.outcome, end.frame), (Outcome::Aborted, stop));
    assert_eq!(episode.stack.executor.safe_stops, 1);
    // No request for the window in which the tail ran out.
    assert_eq!(record.requests.len(), HORIZON / BUDGET);
    assert!(!record.decisions[0].late);
    assert!(record.decisions[1..].iter().all(|d| d.late));
    assert!(
        record.reports[1..]
            .iter()
            .all(|r| r.flags.late && r.flags.fallback)
    );
    assert_eq!(record.smoothness.pauses, 1);
    // Then the braking: the issued frames come to rest within the settle time.
    let tail = &record.frames[stop as usize..];
    assert!(!tail.is_empty() && tail.len() <= hil_sim::sim_loop::SETTLE_FRAMES as usize);
    let last = &tail[tail.len() - 1].issued;
    assert_eq!(&tail[tail.len().saturating_sub(2)].issued, last);

    // A host that never answers in time from the very first request leaves the executor
    // on its hold, which cannot run out: every window is late and the robot never moves.
    let episode = SimLoop::new(config, 3, ExecutionMode::Asynchronous)
        .with_latency(LatencyModel::ALWAYS_LATE)
        .run_full();
    let record = &episode.record;
    assert_eq!(record.outcome, Outcome::Failure);
    assert!(episode.stack.faults.is_empty());
    assert_eq!(
        record.frames.len(),
        TaskKind::BoxOpen.episode_frames() as usize
    );
    assert!(
        record
            .reports
            .iter()
            .all(|r| r.flags.late && r.flags.fallback)
    );
    let hold = record.frames[0].issued;
    assert!(record.frames.iter().all(|f| f.issued == hold));
}

#[test]
fn the_learner_state_is_proprioception_only_and_the_scene_reaches_it_through_the_token() {
    use hil_sim::layout::OBS_BASE;
    // Toss #0 and #2: the same object, bins at different distances. Nothing the
    // controller measures differs at the first decision; what the cameras see does.
    let run = |index| {
        let config = TaskConfig::new(TaskKind::Toss, index);
        SimLoop::new(config, 21, ExecutionMode::Asynchronous).run()
    };
    let (near, far) = (run(0), run(2));
    assert_eq!(near.requests[0].state, far.requests[0].state);
    assert_ne!(near.tokens[0], far.tokens[0], "the token carries the scene");
    for record in [&near, &far] {
        for r in &record.requests {
            assert!(
                r.state.0[OBS_BASE..].iter().all(|&x| x == 0.0),
                "{:?}",
                r.state
            );
        }
    }
}
