//! `episode_transitions` on arbitrary decisions and reports of a small platform (n = 2,
//! two action dims): steps out of order, repeated, missing or off the frame grid, sizes
//! wrong, flags set, any end frame. It never panics, and what it builds holds to the
//! definition of a transition: `ã[0,n)` is what was issued over window k−1 (for k = 0 the
//! request's hold), `a[n,2n)` what was issued over window k, `ā` decision k's reference;
//! steps increase; a terminal transition bootstraps from nothing; every field has the
//! shapes' size; and from finite inputs come finite transitions.
#![no_main]

use host_core::transition::{Decision, Shapes, episode_transitions};
use libfuzzer_sys::arbitrary::{Result, Unstructured};
use libfuzzer_sys::fuzz_target;
use protocol::{Action, ClampCounts, ExecReport, Intervention, Outcome, ReportFlags};
use smoothrl_fuzz::{any_f32, near_u32};
use std::collections::BTreeMap;

const D: usize = 2;
const N: usize = 2;

fn shapes() -> Shapes {
    Shapes {
        z_dim: 1,
        state_dim: 1,
        action_dim: D,
        region_frames: N,
        trainable_dims: vec![0, 1],
    }
}

fuzz_target!(|data: &[u8]| {
    let _ = run(&mut Unstructured::new(data));
});

fn values(u: &mut Unstructured<'_>, len: usize, finite: bool) -> Result<Vec<f32>> {
    // Sometimes one value too many or too few.
    let len = match u.int_in_range(0u8..=15)? {
        0 => len.saturating_sub(1),
        1 => len + 1,
        _ => len,
    };
    (0..len)
        .map(|_| {
            let x = any_f32(u)?;
            Ok(if finite && !x.is_finite() { 0.25 } else { x })
        })
        .collect()
}

fn run(u: &mut Unstructured<'_>) -> Result<()> {
    let finite = u.arbitrary::<bool>()?;
    let count = u.int_in_range(0u32..=24)?;
    let mut decisions = Vec::new();
    let mut next = 0u32;
    for _ in 0..count {
        let seq = near_u32(u, next)?;
        next = seq.saturating_add(1);
        let frame = if u.ratio(15u8, 16)? {
            seq.wrapping_mul(N as u32)
        } else {
            u.arbitrary()?
        };
        decisions.push(Decision {
            seq,
            frame,
            state: values(u, 1, finite)?,
            z: values(u, 1, finite)?,
            committed: values(u, N * D, finite)?,
            reference: values(u, 2 * N * D, finite)?,
            intervention: *u.choose(&[
                Intervention::None,
                Intervention::None,
                Intervention::Residual,
                Intervention::Absolute,
            ])?,
        });
    }
    let mut reports = Vec::new();
    let mut next = 0u32;
    for _ in 0..u.int_in_range(0u32..=24)? {
        let seq = near_u32(u, next)?;
        next = seq.saturating_add(1);
        let mut issued = [Action([0.0; D]); N];
        for a in &mut issued {
            for x in &mut a.0 {
                let v = any_f32(u)?;
                *x = if finite && !v.is_finite() { -0.5 } else { v };
            }
        }
        reports.push(ExecReport::<D, N> {
            episode: 0,
            seq,
            issued,
            clamps: ClampCounts::default(),
            flags: ReportFlags {
                late: u.ratio(1u8, 8)?,
                fallback: u.ratio(1u8, 16)?,
                rejected: u.ratio(1u8, 16)?,
            },
        });
    }
    let end_frame = if u.arbitrary()? {
        u.arbitrary()?
    } else {
        u.int_in_range(0..=(count + 2) * N as u32)?
    };
    let outcome = *u.choose(&[Outcome::Success, Outcome::Failure, Outcome::Aborted])?;
    let shapes = shapes();
    let by_seq: BTreeMap<u32, Decision> = decisions.iter().map(|d| (d.seq, d.clone())).collect();
    let issued: BTreeMap<u32, Vec<f32>> = reports
        .iter()
        .map(|r| (r.seq, r.issued.iter().flat_map(|a| a.0).collect()))
        .collect();
    let Ok((transitions, interventions)) =
        episode_transitions(decisions, &reports, end_frame, outcome, &shapes, 0.9)
    else {
        return Ok(());
    };
    assert!(interventions as usize <= by_seq.len());
    for pair in transitions.windows(2) {
        assert!(pair[0].seq < pair[1].seq, "transitions in order of k");
    }
    for t in &transitions {
        // Sizes always; finiteness whenever the inputs were finite.
        match t.check(&shapes) {
            Ok(()) => {}
            Err(host_core::TransitionError::NonFinite { .. }) if !finite => {}
            Err(e) => panic!("transition {}: {e}", t.seq),
        }
        let d = &by_seq[&t.seq];
        assert_eq!(u64::from(t.frame), u64::from(t.seq) * N as u64);
        assert!(same(&t.reference, &d.reference));
        assert!(same(&t.state, &d.state));
        assert!(
            same(&t.executed, &issued[&t.seq]),
            "a[n,2n) is window k as issued"
        );
        let hold = match t.seq {
            0 => &d.committed,
            k => &issued[&(k - 1)],
        };
        assert!(same(&t.committed, hold), "ã[0,n) is window k−1 as issued");
        assert_eq!(t.intervened, d.intervention != Intervention::None);
        if t.done {
            assert!(t.next_state.iter().chain(&t.next_z).all(|x| *x == 0.0));
        }
    }
    Ok(())
}

/// Equal bit for bit (NaN included).
fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}
