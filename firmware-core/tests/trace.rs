//! Event traces under a mock clock: every event with its episode frame, in exact order.
#![allow(clippy::unwrap_used, clippy::indexing_slicing)]

use firmware_core::{Event, Executor, Instant, Phase, RejectReason, Source};
use protocol::{
    Action, Chunk, EpisodeStart, FaultKind, Intervention, Limits, LoopConfig, Outcome, State,
};

/// A small loop: 2 dims, 10 Hz, n = 2, H = 6 (tail [4, 6): one window).
type Small = Executor<2, 1, 2, 6>;
const CONFIG: LoopConfig = LoopConfig {
    action_dims: 2,
    frame_rate_hz: 10,
    budget_frames: 2,
    horizon_frames: 6,
};
const PERIOD_US: u64 = 100_000;

fn limits() -> Limits<2> {
    Limits {
        position_min: Action([-10.0; 2]),
        position_max: Action([10.0; 2]),
        velocity_max: Action([10.0; 2]),
        acceleration_max: Action([100.0; 2]),
        jerk_max: Action([1000.0; 2]),
    }
}

/// A slow ramp in episode frames, so consecutive chunks agree where they overlap.
fn value(frame: u32) -> f32 {
    0.001 * frame as f32
}

fn chunk(episode: u32, seq: u32) -> Chunk<2, 6> {
    let first_frame = seq * 2;
    let mut frames = [Action([0.0; 2]); 6];
    for (i, f) in frames.iter_mut().enumerate() {
        let v = value(first_frame + i as u32);
        *f = Action([v, -v]);
    }
    Chunk {
        episode,
        seq,
        first_frame,
        frames,
        intervention: Intervention::None,
    }
}

/// Drives an executor frame by frame on a mock clock and records a trace.
struct Harness {
    exec: Small,
    now: Instant,
    trace: Vec<String>,
    issued: Vec<Action<2>>,
}

impl Harness {
    fn new() -> Self {
        Self {
            exec: Small::new(CONFIG, &limits(), &Action([0.0; 2])).unwrap(),
            now: Instant::ZERO,
            trace: Vec::new(),
            issued: Vec::new(),
        }
    }

    /// Ticks until one frame is issued (the clock advances in quarter periods, so ticks
    /// between frames issue nothing) and records its events.
    fn frame(&mut self) -> u32 {
        loop {
            let now = self.now;
            self.now = Instant::from_micros(now.total_micros() + PERIOD_US / 4);
            let out = self.exec.tick(now, &State([0.5]));
            let Some(issued) = out.issued else { continue };
            let f = issued.episode_frame.map_or(-1, i64::from);
            for e in out.events {
                self.trace.push(format!("f{f} {}", describe(e)));
            }
            self.issued.push(issued.action);
            return issued.episode_frame.unwrap_or(u32::MAX);
        }
    }

    fn frames(&mut self, n: usize) {
        for _ in 0..n {
            self.frame();
        }
    }

    fn offer(&mut self, c: &Chunk<2, 6>) -> Result<(), RejectReason> {
        let r = self.exec.on_chunk(c);
        let what = match r {
            Ok(()) => "accepted".to_string(),
            Err(e) => format!("rejected {e:?}"),
        };
        self.trace.push(format!("chunk {} {what}", c.seq));
        r
    }

    fn take(&mut self) -> Vec<String> {
        std::mem::take(&mut self.trace)
    }
}

fn describe(e: &Event<2, 1, 2>) -> String {
    match e {
        Event::ChunkRequest(r) => format!("request {} at {}", r.seq, r.frame),
        Event::ExecReport(r) => {
            let f = r.flags;
            let mut s = format!("report {}", r.seq);
            for (on, name) in [
                (f.late, "late"),
                (f.fallback, "fallback"),
                (f.rejected, "rejected"),
            ] {
                if on {
                    s.push(' ');
                    s.push_str(name);
                }
            }
            s
        }
        Event::Fault(f) => format!("fault {:?} at {}", f.kind, f.frame),
        Event::EpisodeEnd(e) => format!("end {:?} at {}", e.outcome, e.frame),
    }
}

fn requests(h: &Harness) -> Vec<protocol::ChunkRequest<2, 1, 2>> {
    h.exec
        .events()
        .iter()
        .filter_map(|e| match e {
            Event::ChunkRequest(r) => Some(*r),
            _ => None,
        })
        .collect()
}

#[test]
fn normal_schedule() {
    let mut h = Harness::new();
    h.exec.start_episode(&EpisodeStart { episode: 7 }).unwrap();
    let mut committed = Vec::new();
    let mut reports = Vec::new();
    for k in 0..4u32 {
        // The chunk comes back within the budget, just after its request.
        let f = h.frame();
        assert_eq!(f, k * 2);
        committed.extend(requests(&h));
        for e in h.exec.events() {
            if let Event::ExecReport(r) = e {
                reports.push(*r);
            }
        }
        h.offer(&chunk(7, k)).unwrap();
        h.frame();
    }
    h.frame();
    assert_eq!(
        h.take(),
        [
            "f0 request 0 at 0",
            "chunk 0 accepted",
            "f2 request 1 at 2",
            "chunk 1 accepted",
            "f4 report 0",
            "f4 request 2 at 4",
            "chunk 2 accepted",
            "f6 report 1",
            "f6 request 3 at 6",
            "chunk 3 accepted",
            "f8 report 2",
            "f8 request 4 at 8",
        ]
    );
    // Hold before the first chunk, then chunk k's frames [n, 2n) over [t_k + n, t_k + 2n).
    assert_eq!(h.issued[0], Action([0.0; 2]));
    assert_eq!(h.issued[1], Action([0.0; 2]));
    for t in 2..9 {
        assert_eq!(
            h.issued[t].0[0].to_bits(),
            value(t as u32).to_bits(),
            "frame {t}"
        );
    }
    // The committed region is what was issued, and so is every report.
    for r in &committed {
        let t = r.frame as usize;
        assert_eq!(&r.committed[..], &h.issued[t..t + 2], "request {}", r.seq);
    }
    for r in &reports {
        let t = (r.seq as usize + 1) * 2;
        assert_eq!(&r.issued[..], &h.issued[t..t + 2]);
        assert_eq!(r.clamps, Default::default());
    }
    assert_eq!(h.exec.counters().handovers, 4);
    assert_eq!(h.exec.telemetry().late_chunks, 0);
}

#[test]
fn early_chunk_waits_for_its_handover() {
    let mut h = Harness::new();
    h.exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    h.frame();
    h.offer(&chunk(1, 0)).unwrap();
    // Frame 1 still holds; frame 2 hands over on the grid.
    assert_eq!(h.frame(), 1);
    assert_eq!(h.exec.source(), Source::Hold);
    assert_eq!(h.issued[1], Action([0.0; 2]));
    assert_eq!(h.frame(), 2);
    assert_eq!(h.exec.source(), Source::Chunk);
    assert_eq!(h.issued[2], chunk(1, 0).frames[2]);
    assert_eq!(
        h.take(),
        ["f0 request 0 at 0", "chunk 0 accepted", "f2 request 1 at 2"]
    );
}

#[test]
fn late_chunk_falls_back_to_the_tail() {
    let mut h = Harness::new();
    h.exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    h.frame();
    h.offer(&chunk(1, 0)).unwrap();
    h.frames(2); // f1, f2 (request 1); chunk 1 never comes in time
    h.frames(1); // f3
    h.frame(); // f4: chunk 1 is late
    let tail_request = requests(&h)[0];
    // Chunk 1 arrives after its handover: stale.
    assert_eq!(
        h.offer(&chunk(1, 1)),
        Err(RejectReason::Stale {
            requested: 2,
            got: 1
        })
    );
    h.offer(&chunk(1, 2)).unwrap();
    h.frames(3); // f5, f6 (handover of 2), f7
    h.frame(); // f8
    assert_eq!(
        h.take(),
        [
            "f0 request 0 at 0",
            "chunk 0 accepted",
            "f2 request 1 at 2",
            "f4 report 0",
            "f4 request 2 at 4",
            "chunk 1 rejected Stale { requested: 2, got: 1 }",
            "chunk 2 accepted",
            "f6 report 1 late fallback rejected",
            "f6 request 3 at 6",
            "f8 report 2",
            "f8 request 4 at 8",
        ]
    );
    // Frames [4, 6) came from chunk 0's tail, and the request committed exactly them.
    let c0 = chunk(1, 0);
    assert_eq!(&h.issued[4..6], &c0.frames[4..6]);
    assert_eq!(&tail_request.committed[..], &c0.frames[4..6]);
    // Chunk 1, and chunk 3 (never sent) at frame 8.
    assert_eq!(h.exec.counters().late_chunks, 2);
    assert_eq!(h.exec.counters().rejects.stale, 1);
}

#[test]
fn exhausted_tail_stops_safely_then_first_chunk_after_hold_works() {
    let mut lim = limits();
    lim.jerk_max = Action([50.0; 2]);
    let mut h = Harness::new();
    h.exec = Small::new(CONFIG, &lim, &Action([0.0; 2])).unwrap();
    h.exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    h.frame();
    // A chunk moving fast, so the safe stop has to decelerate.
    let mut fast = chunk(1, 0);
    for (i, f) in fast.frames.iter_mut().enumerate() {
        *f = Action([0.5 * i as f32; 2]);
    }
    h.offer(&fast).unwrap();
    h.frames(6); // f1..f6: the tail [4, 6) runs out at frame 6
    assert_eq!(h.exec.phase(), Phase::Aborted);
    assert_eq!(h.offer(&chunk(1, 3)), Err(RejectReason::NoEpisode));
    h.frames(60);
    assert_eq!(
        h.take(),
        [
            "f0 request 0 at 0",
            "chunk 0 accepted",
            "f2 request 1 at 2",
            "f4 report 0",
            "f4 request 2 at 4",
            "f6 report 1 late fallback",
            "f6 fault TailExhausted at 6",
            "f6 end Aborted at 6",
            "chunk 3 rejected NoEpisode",
        ]
    );
    assert_eq!(h.exec.counters().safe_stops, 1);
    // The stop decelerates inside the limits and holds.
    let dt = 0.1f64;
    let x: Vec<f64> = h.issued.iter().map(|a| f64::from(a.0[0])).collect();
    for t in 3..x.len() {
        let v = (x[t] - x[t - 1]) / dt;
        let a = (x[t] - 2.0 * x[t - 1] + x[t - 2]) / (dt * dt);
        let j = (x[t] - 3.0 * x[t - 1] + 3.0 * x[t - 2] - x[t - 3]) / (dt * dt * dt);
        assert!(v.abs() <= 10.0 + 1e-3 && a.abs() <= 100.0 + 1e-2 && j.abs() <= 50.0 + 1e-1);
    }
    let rest = *h.issued.last().unwrap();
    assert_eq!(h.issued[h.issued.len() - 2], rest);

    // A new episode holds where it stopped and takes its first chunk on the grid.
    h.exec.start_episode(&EpisodeStart { episode: 2 }).unwrap();
    h.frame();
    let first = requests(&h)[0];
    assert_eq!(first.committed, [rest; 2]);
    let mut c = chunk(2, 0);
    c.frames = [rest; 6];
    c.frames[2] = Action([rest.0[0] + 0.001, rest.0[1]]);
    c.frames[3] = Action([rest.0[0] + 0.002, rest.0[1]]);
    h.offer(&c).unwrap();
    h.frames(2);
    assert_eq!(h.exec.source(), Source::Chunk);
    assert_eq!(h.issued[h.issued.len() - 1], c.frames[2]);
    h.frames(2);
    assert_eq!(
        h.take(),
        [
            "f0 request 0 at 0",
            "chunk 0 accepted",
            "f2 request 1 at 2",
            "f4 report 0",
            "f4 request 2 at 4",
        ]
    );
}

#[test]
fn rejected_chunks_are_counted_and_change_nothing() {
    let mut h = Harness::new();
    // Before any episode.
    assert_eq!(h.offer(&chunk(1, 0)), Err(RejectReason::NoEpisode));
    h.exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    // Before the first request.
    assert_eq!(
        h.offer(&chunk(1, 0)),
        Err(RejectReason::FutureSeq {
            requested: None,
            got: 0
        })
    );
    h.frame();
    let mut nan = chunk(1, 0);
    nan.frames[3].0[1] = f32::NAN;
    assert_eq!(
        h.offer(&nan),
        Err(RejectReason::NonFinite { frame: 3, dim: 1 })
    );
    let mut inf = chunk(1, 0);
    inf.frames[0].0[0] = f32::INFINITY;
    assert!(h.offer(&inf).is_err());
    assert_eq!(
        h.offer(&chunk(2, 0)),
        Err(RejectReason::WrongEpisode {
            expected: 1,
            got: 2
        })
    );
    assert_eq!(
        h.offer(&chunk(1, 1)),
        Err(RejectReason::FutureSeq {
            requested: Some(0),
            got: 1
        })
    );
    let mut shifted = chunk(1, 0);
    shifted.first_frame = 1;
    assert_eq!(
        h.offer(&shifted),
        Err(RejectReason::WrongFirstFrame {
            expected: 0,
            got: 1
        })
    );
    h.offer(&chunk(1, 0)).unwrap();
    assert_eq!(h.offer(&chunk(1, 0)), Err(RejectReason::Duplicate(0)));
    h.frames(4);
    assert_eq!(
        h.take(),
        [
            "chunk 0 rejected NoEpisode",
            "chunk 0 rejected FutureSeq { requested: None, got: 0 }",
            "f0 request 0 at 0",
            "chunk 0 rejected NonFinite { frame: 3, dim: 1 }",
            "chunk 0 rejected NonFinite { frame: 0, dim: 0 }",
            "chunk 0 rejected WrongEpisode { expected: 1, got: 2 }",
            "chunk 1 rejected FutureSeq { requested: Some(0), got: 1 }",
            "chunk 0 rejected WrongFirstFrame { expected: 0, got: 1 }",
            "chunk 0 accepted",
            "chunk 0 rejected Duplicate(0)",
            "f2 request 1 at 2",
            "f4 report 0 rejected",
            "f4 request 2 at 4",
        ]
    );
    // The accepted chunk was executed as if nothing had happened.
    assert_eq!(&h.issued[2..4], &chunk(1, 0).frames[2..4]);
    let c = h.exec.counters();
    assert_eq!(c.rejected_chunks, 8);
    assert_eq!(c.rejects.non_finite, 2);
    assert_eq!(c.rejects.future_seq, 2);
    assert_eq!(c.telemetry().rejected_chunks, 8);
}

#[test]
fn episode_end_and_start_are_checked() {
    let mut h = Harness::new();
    let end = protocol::EpisodeEnd {
        episode: 1,
        frame: 0,
        outcome: Outcome::Success,
    };
    assert_eq!(h.exec.end_episode(&end), Err(RejectReason::NoEpisode));
    h.exec.start_episode(&EpisodeStart { episode: 1 }).unwrap();
    assert_eq!(
        h.exec.start_episode(&EpisodeStart { episode: 1 }),
        Err(RejectReason::SameEpisode(1))
    );
    h.frame();
    h.offer(&chunk(1, 0)).unwrap();
    h.frames(3);
    // Ending mid-window: the limiter goes back to the last issued frame and holds.
    h.exec.end_episode(&end).unwrap();
    assert_eq!(h.exec.phase(), Phase::Idle);
    let last = *h.issued.last().unwrap();
    h.frames(20);
    let x: Vec<f32> = h.issued.iter().map(|a| a.0[0]).collect();
    // Decelerates from the ramp's speed, never jumping.
    for w in x.windows(2).skip(3) {
        assert!((w[1] - w[0]).abs() < 0.01);
    }
    assert!(x[x.len() - 1] >= last.0[0]);
    assert!(h.take().iter().all(|e| !e.contains("report")));
}

#[test]
fn fault_kind_is_tail_exhausted() {
    // Guard on the trace vocabulary used above.
    assert_eq!(format!("{:?}", FaultKind::TailExhausted), "TailExhausted");
}

#[test]
fn s1_executor_runs_its_schedule() {
    use firmware_core::S1Executor;
    let lim = Limits {
        position_min: Action([-2.0; 31]),
        position_max: Action([2.0; 31]),
        velocity_max: Action([1.0; 31]),
        acceleration_max: Action([4.0; 31]),
        jerk_max: Action([40.0; 31]),
    };
    let mut e = S1Executor::new(LoopConfig::S1, &lim, &Action([0.0; 31])).unwrap();
    e.start_episode(&EpisodeStart { episode: 3 }).unwrap();
    let state = State([0.0; 64]);
    let mut requests = Vec::new();
    // 30 Hz on a microsecond clock: frame k is due at floor(k * 1e6 / 30).
    for k in 0..61u64 {
        let out = e.tick(Instant::from_micros(k * 1_000_000 / 30), &state);
        assert!(out.issued.is_some(), "frame {k} due");
        for ev in out.events {
            if let Event::ChunkRequest(r) = ev {
                requests.push(*r);
            }
        }
        if let Some(r) = requests.last().filter(|r| u64::from(r.frame) == k) {
            let c = Chunk {
                episode: 3,
                seq: r.seq,
                first_frame: r.frame,
                frames: [Action([0.0; 31]); 32],
                intervention: Intervention::None,
            };
            e.on_chunk(&c).unwrap();
        }
    }
    assert_eq!(requests.len(), 11);
    assert_eq!(e.counters().handovers, 10);
    assert_eq!(e.counters().frames, 61);
    assert_eq!(e.counters().overruns, 0);
}
