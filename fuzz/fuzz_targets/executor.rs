//! The frame-rate executor driven by a host message sequence that went through the wire
//! (encoded, possibly damaged, decoded), interleaved with ticks at arbitrary times.
//!
//! On every issued frame: the action is finite and inside every limit (position range,
//! velocity, acceleration and jerk over consecutive frames, with the tolerances of
//! `firmware-core/tests/props.rs`), both the exact `f64` positions and the issued `f32`
//! ones; episode frames count up from 0 in each episode; every report carries exactly what
//! was issued over its window and every request's committed region is exactly what is
//! issued next; no event is dropped; every event goes out as a decodable message. Every
//! accepted chunk is one the executor may accept (running episode, requested seq, first
//! frame, finite), and an episode start or end is refused exactly when it must be.
//!
//! How deep a corpus goes: `SMOOTHRL_FUZZ_STATS=1 fuzz/target/<triple>/release/executor
//! -runs=0 fuzz/corpus/executor` prints the executor's counters after each input.
#![no_main]

use firmware_core::{Event, Executor, Instant, Phase};
use libfuzzer_sys::arbitrary::{Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use protocol::Nonce;
use protocol::framing::{self, FrameDecoder, host_payload_max, max_frame_len};
use protocol::{
    Action, Chunk, ControllerMessage, EpisodeEnd, EpisodeStart, HelloReply, HostMessage,
    Intervention, Limits, LoopConfig, Outcome, State, check_reply,
};
use smoothrl_fuzz::{any_f32, near_u32, through_wire};

/// The small loop of the property tests: 3 dims, `n = 3`, `H = 8`.
const D: usize = 3;
const N: usize = 3;
const H: usize = 8;
type Exec = Executor<D, 1, N, H>;
type Host = HostMessage<D, H>;
type Controller = ControllerMessage<D, 1, N>;
const HOST_MAX: usize = max_frame_len(host_payload_max(D, H));
const RATE: u16 = 30;
const CONFIG: LoopConfig = LoopConfig {
    action_dims: D as u16,
    frame_rate_hz: RATE,
    budget_frames: N as u16,
    horizon_frames: H as u16,
};
/// One frame period in microseconds, rounded up: a tick this far apart is always due.
const PERIOD_US: u64 = 1_000_000 / RATE as u64 + 1;
/// Bound on the work per input.
const MAX_STEPS: usize = 3000;

fuzz_target!(|data: &[u8]| {
    let mut u = Unstructured::new(data);
    let _ = run(&mut u);
});

/// Limits and an initial position in the ranges of the property tests.
fn setup(u: &mut Unstructured<'_>) -> Result<(Limits<D>, Action<D>)> {
    let zero = Action([0.0; D]);
    let mut l = Limits {
        position_min: zero,
        position_max: zero,
        velocity_max: zero,
        acceleration_max: zero,
        jerk_max: zero,
    };
    let mut initial = zero;
    for d in 0..D {
        let range = f32::from(u.int_in_range(1u16..=500)?) * 0.01;
        let centre = range * 0.3;
        l.position_min.0[d] = centre - range;
        l.position_max.0[d] = centre + range;
        l.velocity_max.0[d] = f32::from(u.int_in_range(1u16..=100)?) * 0.05;
        l.acceleration_max.0[d] = f32::from(u.int_in_range(1u16..=250)?) * 0.2;
        l.jerk_max.0[d] = f32::from(u.int_in_range(1u16..=500)?);
        let at = f32::from(u.int_in_range(0u8..=100)?) * 0.01;
        initial.0[d] =
            (centre - range + 2.0 * range * at).clamp(l.position_min.0[d], l.position_max.0[d]);
    }
    Ok((l, initial))
}

/// Chunk frames: a constant target, a ramp, a walk, or any values at all (non-finite
/// included). Ramps and targets take few input bytes, so long inputs are not needed.
fn frames(u: &mut Unstructured<'_>, around: &Action<D>) -> Result<[Action<D>; H]> {
    let mut frames = [*around; H];
    let step = |u: &mut Unstructured<'_>| -> Result<f32> {
        Ok(f32::from(u.int_in_range(-20i8..=20)?) * 0.005)
    };
    match u.int_in_range(0u8..=5)? {
        0 => {
            let target = Action([any_f32(u)?, any_f32(u)?, any_f32(u)?]);
            frames = [target; H];
        }
        1 | 2 => {
            let slope = [step(u)?, step(u)?, step(u)?];
            for (i, f) in frames.iter_mut().enumerate() {
                for (x, s) in f.0.iter_mut().zip(slope) {
                    *x += s * (i + 1) as f32;
                }
            }
        }
        3 | 4 => {
            let mut at = *around;
            for f in &mut frames {
                for x in &mut at.0 {
                    *x += step(u)?;
                }
                *f = at;
            }
        }
        _ => {
            for f in &mut frames {
                for x in &mut f.0 {
                    *x = any_f32(u)?;
                }
            }
        }
    }
    Ok(frames)
}

struct Checker {
    limits: Limits<D>,
    /// Issued positions, `f32` and exact, with three frames of rest before the first.
    issued: Vec<[f32; D]>,
    exact: Vec<[f64; D]>,
    /// The running episode's issued actions by episode frame (`None`: no episode runs).
    episode: Option<Vec<Action<D>>>,
    /// Requests of the running episode not yet checked: (frame, committed).
    requests: Vec<(u32, [Action<D>; N])>,
}

impl Checker {
    fn new(limits: Limits<D>, initial: &Action<D>) -> Self {
        let exact = initial.0.map(f64::from);
        Self {
            limits,
            issued: vec![initial.0; 3],
            exact: vec![exact; 3],
            episode: None,
            requests: Vec::new(),
        }
    }

    fn start(&mut self) {
        self.episode = Some(Vec::new());
        self.requests.clear();
    }

    fn stop(&mut self) {
        self.episode = None;
        self.requests.clear();
    }

    fn frame(
        &mut self,
        exec: &Exec,
        action: Action<D>,
        episode_frame: Option<u32>,
        events: &[Event<D, 1, N>],
    ) {
        assert!(action.is_finite(), "non-finite action {action:?}");
        self.issued.push(action.0);
        self.exact.push(*exec.issued_f64());
        self.check_limits();

        match (&mut self.episode, episode_frame) {
            (Some(run), Some(f)) => {
                // Events of a decision frame come before its frame is issued.
                for e in events {
                    check_event_before(run, f, e, &mut self.requests, exec.episode());
                }
                assert_eq!(f as usize, run.len(), "episode frames count up from 0");
                run.push(action);
            }
            (None, None) => assert!(events.is_empty(), "events outside an episode: {events:?}"),
            (run, f) => panic!(
                "episode frame {f:?} while the checker has {:?}",
                run.as_ref().map(Vec::len)
            ),
        }
        if let Some(run) = &self.episode {
            self.requests.retain(|(t, committed)| {
                let t = *t as usize;
                match run.get(t..t + N) {
                    Some(issued) => {
                        assert_eq!(
                            issued, committed,
                            "request at {t}: committed is not what was issued"
                        );
                        false
                    }
                    None => true,
                }
            });
        }
        for e in events {
            // Every event goes out as a message the host decodes.
            let msg = Controller::from(*e);
            assert_eq!(through_wire::<Controller>(&msg), msg);
            if let Event::EpisodeEnd(end) = e {
                assert_eq!(end.outcome, Outcome::Aborted);
                assert_eq!(exec.phase(), Phase::Aborted);
                self.stop();
            }
        }
        let faults = events
            .iter()
            .filter(|e| matches!(e, Event::Fault(_)))
            .count();
        let ends = events
            .iter()
            .filter(|e| matches!(e, Event::EpisodeEnd(_)))
            .count();
        assert_eq!(faults, ends, "a safe stop sends a fault and an episode end");
        assert_eq!(exec.counters().events_dropped, 0);
    }

    /// The last frame against the frames before it, as `check_stream` in the property tests.
    fn check_limits(&self) {
        let dt = 1.0 / f64::from(RATE);
        let t = self.issued.len() - 1;
        for d in 0..D {
            let l = &self.limits;
            let lo = f64::from(l.position_min.0[d]);
            let hi = f64::from(l.position_max.0[d]);
            let bounds = [
                f64::from(l.velocity_max.0[d]),
                f64::from(l.acceleration_max.0[d]),
                f64::from(l.jerk_max.0[d]),
            ];
            let scale = lo.abs().max(hi.abs()).max(1.0);
            // f64 rounding only, as the property tests allow for the exact stream.
            let tiny = 1e-13 * scale;
            let exact_tol = [
                tiny,
                2.0 * tiny / dt,
                4.0 * tiny / (dt * dt),
                8.0 * tiny / (dt * dt * dt),
            ];
            let x: Vec<f64> = self.exact[t - 3..=t].iter().map(|p| p[d]).collect();
            check(&x, lo, hi, bounds, dt, exact_tol, "f64", t, d);
            // The f32 rounding of the exact stream: half an ulp of the largest magnitude.
            let e = scale * f64::from(f32::EPSILON) * 0.5;
            let tol = [
                e,
                2.0 * e / dt,
                4.0 * e / (dt * dt),
                8.0 * e / (dt * dt * dt),
            ]
            .map(|t| t * 1.01 + 1e-12);
            let y: Vec<f64> = self.issued[t - 3..=t]
                .iter()
                .map(|p| f64::from(p[d]))
                .collect();
            check(&y, lo, hi, bounds, dt, tol, "f32", t, d);
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn check(
    x: &[f64],
    lo: f64,
    hi: f64,
    [v_max, a_max, j_max]: [f64; 3],
    dt: f64,
    tol: [f64; 4],
    what: &str,
    t: usize,
    d: usize,
) {
    let p = x[3];
    assert!(
        p.is_finite() && p >= lo - tol[0] && p <= hi + tol[0],
        "{what}: position {p} at {t} dim {d}, range [{lo}, {hi}]"
    );
    let v = (x[3] - x[2]) / dt;
    assert!(
        v.abs() <= v_max * (1.0 + 1e-9) + tol[1],
        "{what}: velocity {v} at {t} dim {d}, max {v_max}"
    );
    let a = (x[3] - 2.0 * x[2] + x[1]) / (dt * dt);
    assert!(
        a.abs() <= a_max * (1.0 + 1e-9) + tol[2],
        "{what}: acceleration {a} at {t} dim {d}, max {a_max}"
    );
    let j = (x[3] - 3.0 * x[2] + 3.0 * x[1] - x[0]) / (dt * dt * dt);
    assert!(
        j.abs() <= j_max * (1.0 + 1e-9) + tol[3],
        "{what}: jerk {j} at {t} dim {d}, max {j_max}"
    );
}

/// An event emitted at episode frame `f`, before that frame is issued.
fn check_event_before(
    run: &[Action<D>],
    f: u32,
    e: &Event<D, 1, N>,
    requests: &mut Vec<(u32, [Action<D>; N])>,
    episode: u32,
) {
    match e {
        Event::ChunkRequest(r) => {
            assert_eq!((r.episode, r.frame), (episode, f));
            assert_eq!(r.frame, r.seq * N as u32, "requests at t_k = k n");
            requests.push((r.frame, r.committed));
        }
        Event::ExecReport(r) => {
            assert_eq!(r.episode, episode);
            let start = (r.seq as usize + 1) * N;
            assert_eq!(start + N, f as usize, "a report at the end of its window");
            assert_eq!(
                &run[start..start + N],
                &r.issued[..],
                "report {} is not what was issued",
                r.seq
            );
        }
        Event::Fault(fault) => assert_eq!((fault.episode, fault.frame), (episode, f)),
        Event::EpisodeEnd(end) => assert_eq!((end.episode, end.frame), (episode, f)),
    }
}

fn dispatch(exec: &mut Exec, checker: &mut Checker, msg: Host) {
    let (phase, episode, requested) = (exec.phase(), exec.episode(), exec.requested());
    match msg {
        HostMessage::EpisodeStart(s) => {
            let refused = exec.start_episode(&s).is_err();
            assert_eq!(refused, phase == Phase::Running && s.episode == episode);
            if !refused {
                checker.start();
            }
        }
        HostMessage::EpisodeEnd(e) => {
            let accepted = exec.end_episode(&e).is_ok();
            assert_eq!(accepted, phase == Phase::Running && e.episode == episode);
            if accepted {
                checker.stop();
            }
        }
        HostMessage::Chunk(c) => {
            if exec.on_chunk(&c).is_ok() {
                assert_eq!(phase, Phase::Running);
                assert_eq!(c.episode, episode);
                assert_eq!(Some(c.seq), requested);
                assert_eq!(c.first_frame, c.seq * N as u32);
                assert!(c.frames.iter().all(Action::is_finite));
            }
        }
        HostMessage::HelloReply(r) => {
            let _ = check_reply(&r);
        }
        // The executor never sees handshake tags: the link consumes them.
        HostMessage::Auth(_) => {}
    }
}

/// The executor, its checker, and the host link in front of it.
struct Rig {
    exec: Exec,
    checker: Checker,
    decoder: FrameDecoder<HOST_MAX>,
    wire: Vec<u8>,
    now: u64,
}

impl Rig {
    /// Advances the clock by `gap` and ticks; returns the events of an issued frame.
    fn tick(&mut self, gap: u64) -> Vec<Event<D, 1, N>> {
        self.now = self.now.saturating_add(gap);
        let out = self
            .exec
            .tick(Instant::from_micros(self.now), &State([0.0]));
        let (issued, events) = (out.issued, out.events.to_vec());
        match issued {
            Some(i) => self
                .checker
                .frame(&self.exec, i.action, i.episode_frame, &events),
            None => assert!(events.is_empty()),
        }
        events
    }

    /// Bytes from the host, decoded and handed to the executor.
    fn receive(&mut self, bytes: &[u8]) {
        for m in self.decoder.decode_iter::<Host>(bytes).flatten() {
            dispatch(&mut self.exec, &mut self.checker, m);
        }
    }

    /// `msg` through the wire, sometimes with one byte damaged.
    fn send(&mut self, u: &mut Unstructured<'_>, msg: &Host) -> Result<()> {
        let n = framing::encode(msg, &mut self.wire).expect("fits");
        let mut frame = self.wire[..n].to_vec();
        if u.ratio(1u8, 32)? {
            let at = u.choose_index(n)?;
            frame[at] ^= u.int_in_range(1u8..=255)?;
        }
        self.receive(&frame);
        Ok(())
    }

    fn chunk(
        &self,
        u: &mut Unstructured<'_>,
        episode: u32,
        seq: u32,
        first_frame: u32,
    ) -> Result<Host> {
        Ok(Host::Chunk(Chunk {
            episode,
            seq,
            first_frame,
            frames: frames(u, &Action(self.exec.issued_f64().map(|p| p as f32)))?,
            intervention: *u.choose(&[
                Intervention::None,
                Intervention::Absolute,
                Intervention::Residual,
            ])?,
        }))
    }
}

fn run(u: &mut Unstructured<'_>) -> Result<()> {
    let (limits, initial) = setup(u)?;
    let mut rig = Rig {
        exec: Exec::new(CONFIG, &limits, &initial).expect("limits in the tested ranges"),
        checker: Checker::new(limits, &initial),
        decoder: FrameDecoder::new(),
        wire: vec![0u8; HOST_MAX],
        now: 0,
    };
    for _ in 0..MAX_STEPS {
        if u.is_empty() {
            break;
        }
        let msg = match u.int_in_range(0u8..=15)? {
            // Ticks: one frame period apart, a run of them, or any gap (overruns).
            0..=3 => {
                let (count, gap) = match u.int_in_range(0u8..=3)? {
                    0 => (1, PERIOD_US),
                    1 => (u.int_in_range(1u8..=30)?, PERIOD_US),
                    2 => (1, u.int_in_range(0..=2 * PERIOD_US)?),
                    _ => (1, u.int_in_range(0..=2_000_000)?),
                };
                for _ in 0..count {
                    rig.tick(gap);
                }
                None
            }
            // A steady host: frames on time, each request answered at once (mostly).
            4 | 5 => {
                let count = u.int_in_range(1u8..=60)?;
                for _ in 0..count {
                    for e in rig.tick(PERIOD_US) {
                        // (An exhausted input answers every request.)
                        if let Event::ChunkRequest(r) = e
                            && u.ratio(15u8, 16)?
                        {
                            let msg = rig.chunk(u, r.episode, r.seq, r.frame)?;
                            rig.send(u, &msg)?;
                        }
                    }
                }
                None
            }
            // The chunk the executor asked for last, or nearly.
            6..=8 => {
                let seq = near_u32(u, rig.exec.requested().unwrap_or(0))?;
                let episode = near_u32(u, rig.exec.episode())?;
                let first_frame = near_u32(u, seq.wrapping_mul(N as u32))?;
                Some(rig.chunk(u, episode, seq, first_frame)?)
            }
            9 | 10 => Some(Host::EpisodeStart(EpisodeStart {
                episode: near_u32(u, rig.exec.episode().wrapping_add(1))?,
            })),
            11 => Some(Host::EpisodeEnd(EpisodeEnd {
                episode: near_u32(u, rig.exec.episode())?,
                frame: u.arbitrary()?,
                outcome: *u.choose(&[Outcome::Success, Outcome::Failure, Outcome::Aborted])?,
            })),
            12 => Some(Host::HelloReply(HelloReply::Accepted {
                version: u.arbitrary()?,
                nonce: Nonce(u.arbitrary()?),
            })),
            // Line noise between frames.
            _ => {
                let len = u.int_in_range(1usize..=12)?;
                let noise = u.bytes(len)?.to_vec();
                rig.receive(&noise);
                None
            }
        };
        if let Some(msg) = msg {
            rig.send(u, &msg)?;
        }
    }
    let c = rig.exec.counters();
    if std::env::var_os("SMOOTHRL_FUZZ_STATS").is_some() {
        eprintln!(
            "STATS frames={} handovers={} late={} safe_stops={} clamps={} accepted={} overruns={}",
            c.frames,
            c.handovers,
            c.late_chunks,
            c.safe_stops,
            c.clamps.total(),
            c.accepted_chunks,
            c.overruns
        );
    }
    Ok(())
}
