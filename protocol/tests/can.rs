//! CAN layout: golden frames, round trips within fixed-point resolution, typed errors.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use heapless::Vec as HVec;
use proptest::prelude::*;
use protocol::can::*;

const SEQ: u8 = 0x2a;

/// Left arm: exact values, both bounds, one LSB, one saturated; grippers and head simple.
fn setpoints() -> [f32; 31] {
    let mut s = [0.0f32; 31];
    s[..9].copy_from_slice(&[
        1.0,
        -1.0,
        0.5,
        0.25,
        -4.0,
        32767.0 / 8192.0,
        0.0,
        1e-4,
        100.0,
    ]);
    s[27] = 0.5; // gripper offset: raw 0
    s[28] = 1.0; // raw 16384
    s[29] = 0.125;
    s[30] = -0.125;
    s
}

fn frame(id: u32, data: &[u8]) -> CanFrame {
    let mut f = CanFrame::zeroed(id, data.len() as u8);
    f.data[..data.len()].copy_from_slice(data);
    f
}

fn pack(mode: CanMode) -> HVec<CanFrame, 16> {
    let mut out = HVec::new();
    let packed = CanLayout::S1
        .pack_setpoints(SEQ, &setpoints(), mode, &mut out)
        .expect("packs");
    assert_eq!(packed.saturated, 1);
    assert_eq!(packed.frames, out.len());
    out
}

#[test]
fn classic_setpoint_golden_frames() {
    let out = pack(CanMode::Classic);
    assert_eq!(out.len(), S1_CLASSIC_FRAMES);
    #[rustfmt::skip]
    let expected = [
        // seq, three i16 little-endian (LSB 2^-13), flags
        frame(0x110, &[0x2a, 0x00, 0x20, 0x00, 0xe0, 0x00, 0x10, 0x00]), // 1.0, -1.0, 0.5
        frame(0x111, &[0x2a, 0x00, 0x08, 0x00, 0x80, 0xff, 0x7f, 0x00]), // 0.25, min, max
        frame(0x112, &[0x2a, 0x00, 0x00, 0x01, 0x00, 0xff, 0x7f, 0x01]), // 0, 1 LSB, saturated; LAST
        frame(0x120, &[0x2a, 0, 0, 0, 0, 0, 0, 0x00]),
        frame(0x121, &[0x2a, 0, 0, 0, 0, 0, 0, 0x00]),
        frame(0x122, &[0x2a, 0, 0, 0, 0, 0, 0, 0x01]),
        frame(0x130, &[0x2a, 0, 0, 0, 0, 0, 0, 0x00]),
        frame(0x131, &[0x2a, 0, 0, 0, 0, 0, 0, 0x00]),
        frame(0x132, &[0x2a, 0, 0, 0, 0, 0, 0, 0x01]),
        // grippers: 0.5 is raw 0 (offset 0.5), 1.0 is 0x4000 (LSB 2^-15); slot 3 unused
        frame(0x140, &[0x2a, 0x00, 0x00, 0x00, 0x40, 0x00, 0x00, 0x01]),
        // head: 0.125 = 0x0400, -0.125 = 0xfc00
        frame(0x150, &[0x2a, 0x00, 0x04, 0x00, 0xfc, 0x00, 0x00, 0x01]),
    ];
    assert_eq!(out.as_slice(), &expected);
}

#[test]
fn fd_setpoint_golden_frames() {
    let out = pack(CanMode::Fd);
    assert_eq!(out.len(), S1_FD_FRAMES);
    #[rustfmt::skip]
    let left = frame(0x310, &[
        0x2a, 0x01, // seq, flags LAST
        0x00, 0x20, 0x00, 0xe0, 0x00, 0x10, 0x00, 0x08, 0x00, 0x80,
        0xff, 0x7f, 0x00, 0x00, 0x01, 0x00, 0xff, 0x7f, // 9 channels: 20 bytes, a valid FD length
    ]);
    let mut zeros = [0u8; 20];
    zeros[0] = SEQ;
    zeros[1] = 0x01;
    let expected = [
        left,
        frame(0x320, &zeros),
        frame(0x330, &zeros),
        frame(0x340, &[0x2a, 0x01, 0x00, 0x00, 0x00, 0x40]),
        frame(0x350, &[0x2a, 0x01, 0x00, 0x04, 0x00, 0xfc]),
    ];
    assert_eq!(out.as_slice(), &expected);
}

#[test]
fn feedback_golden_frames() {
    let status = NodeStatus::from_bits(NodeStatus::ENABLED | NodeStatus::AT_LIMIT).unwrap();
    let layout = CanLayout::S1;
    let mut frames = Vec::new();
    for mode in [CanMode::Classic, CanMode::Fd] {
        layout
            .pack_feedback(5, 7, status, &[0.125, -0.125], mode, |f| frames.push(f))
            .unwrap();
    }
    assert_eq!(
        frames,
        [
            // seq, positions, status (enabled | at limit)
            frame(0x250, &[0x07, 0x00, 0x04, 0x00, 0xfc, 0x00, 0x00, 0x05]),
            // seq, status, positions
            frame(0x450, &[0x07, 0x05, 0x00, 0x04, 0x00, 0xfc]),
        ]
    );
    let fb = layout.decode_feedback(&frames[0]).unwrap();
    assert_eq!(
        (fb.node, fb.seq, fb.index, fb.mode),
        (5, 7, 0, CanMode::Classic)
    );
    assert!(fb.status.contains(NodeStatus::AT_LIMIT));
    assert!(!fb.status.contains(NodeStatus::FAULT));
    assert_eq!(fb.channels.dims(), 29..31);
    assert_eq!(fb.channels.values(), &[0.125, -0.125]);
    assert_eq!(fb.channels.raw(), &[1024, -1024]);

    // Left arm over classic: three frames, status in each.
    let mut arm = Vec::new();
    let positions: Vec<f32> = (0..9).map(|i| i as f32 * 0.5 - 2.0).collect();
    layout
        .pack_feedback(1, 200, status, &positions, CanMode::Classic, |f| {
            arm.push(f)
        })
        .unwrap();
    assert_eq!(
        arm.iter().map(|f| f.id).collect::<Vec<_>>(),
        [0x210, 0x211, 0x212]
    );
    #[rustfmt::skip]
    assert_eq!(arm[2], frame(0x212, &[0xc8, 0x00, 0x20, 0x00, 0x30, 0x00, 0x40, 0x05])); // 1.0, 1.5, 2.0
}

#[test]
fn decoding_gives_back_the_values() {
    let layout = CanLayout::S1;
    let mut target = [f32::NAN; 31];
    let mut expected = setpoints();
    expected[8] = 32767.0 / 8192.0; // saturated
    expected[7] = 1.0 / 8192.0; // rounded to one LSB
    expected[5] = 32767.0 / 8192.0;
    for mode in [CanMode::Classic, CanMode::Fd] {
        let mut last = 0;
        for f in pack(mode) {
            let sp = layout.decode_setpoint(&f).expect("decodes");
            assert_eq!(sp.seq, SEQ);
            last += usize::from(sp.last);
            sp.channels.copy_into(&mut target);
        }
        assert_eq!(last, 5, "one LAST per node");
        assert_eq!(target, expected);
    }
}

#[test]
fn nan_and_infinity_are_rejected_before_anything_is_written() {
    let layout = CanLayout::S1;
    let mut out: HVec<CanFrame, 16> = HVec::new();
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut s = setpoints();
        s[20] = bad;
        assert_eq!(
            layout.pack_setpoints(0, &s, CanMode::Classic, &mut out),
            Err(CanError::NonFinite(20))
        );
        assert!(out.is_empty());
        let mut called = false;
        assert_eq!(
            layout.pack_setpoints_with(0, &s, CanMode::Fd, |_| called = true),
            Err(CanError::NonFinite(20))
        );
        assert!(!called);
    }
    assert_eq!(
        layout.pack_feedback(
            4,
            0,
            NodeStatus::default(),
            &[0.0, f32::NAN],
            CanMode::Fd,
            |_| ()
        ),
        Err(CanError::NonFinite(1))
    );
}

#[test]
fn a_short_output_is_refused_whole() {
    let mut out: HVec<CanFrame, 10> = HVec::new();
    assert_eq!(
        CanLayout::S1.pack_setpoints(0, &setpoints(), CanMode::Classic, &mut out),
        Err(CanError::OutputFull {
            needed: S1_CLASSIC_FRAMES
        })
    );
    assert!(out.is_empty());
    // FD needs only five.
    assert!(
        CanLayout::S1
            .pack_setpoints(0, &setpoints(), CanMode::Fd, &mut out)
            .is_ok()
    );
}

#[test]
fn decode_errors_are_typed() {
    let layout = CanLayout::S1;
    let good = pack(CanMode::Classic)[0];
    let with_id = |id| CanFrame { id, ..good };
    // Not a setpoint id at all; node 6 is not in the layout; node 1 uses frames 0..3 only;
    // an FD node has frame 0 only.
    assert_eq!(
        layout.decode_setpoint(&with_id(0x7ff)),
        Err(CanError::UnknownId(0x7ff))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x210)),
        Err(CanError::UnknownId(0x210))
    );
    assert_eq!(
        layout.decode_feedback(&with_id(0x110)),
        Err(CanError::UnknownId(0x110))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x160)),
        Err(CanError::UnknownNode(6))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x100)),
        Err(CanError::UnknownNode(0))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x113)),
        Err(CanError::UnknownId(0x113))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x141)),
        Err(CanError::UnknownId(0x141))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x311)),
        Err(CanError::UnknownId(0x311))
    );
    assert_eq!(
        layout.decode_setpoint(&with_id(0x1_0110)),
        Err(CanError::UnknownId(0x1_0110))
    );
    // Lengths: classic is always 8; FD the layout's; anything over 64 too.
    for len in [0u8, 7, 9, 64, 255] {
        assert_eq!(
            layout.decode_setpoint(&CanFrame { len, ..good }),
            Err(CanError::BadLength {
                expected: 8,
                got: len
            })
        );
    }
    let fd = pack(CanMode::Fd)[0];
    assert_eq!(
        layout.decode_setpoint(&CanFrame { len: 8, ..fd }),
        Err(CanError::BadLength {
            expected: 20,
            got: 8
        })
    );
    // Reserved bits.
    let mut reserved = good;
    reserved.data[7] = 0x81;
    assert_eq!(
        layout.decode_setpoint(&reserved),
        Err(CanError::ReservedBits(0x81))
    );
    let mut fb = Vec::new();
    layout
        .pack_feedback(4, 0, NodeStatus::default(), &[0.5, 0.5], CanMode::Fd, |f| {
            fb.push(f)
        })
        .unwrap();
    fb[0].data[1] = 0x10;
    assert_eq!(
        layout.decode_feedback(&fb[0]),
        Err(CanError::ReservedBits(0x10))
    );
    assert_eq!(NodeStatus::from_bits(0x10), None);
    // Feedback for a node that does not exist, or with the wrong count.
    assert_eq!(
        layout.pack_feedback(9, 0, NodeStatus::default(), &[0.0], CanMode::Fd, |_| ()),
        Err(CanError::UnknownNode(9))
    );
    assert_eq!(
        layout.pack_feedback(4, 0, NodeStatus::default(), &[0.0], CanMode::Fd, |_| ()),
        Err(CanError::ChannelCount {
            expected: 2,
            got: 1
        })
    );
}

/// A different robot: 35 dims on three nodes, one of them a full 64-byte FD frame.
fn other_robot() -> CanLayout<35> {
    let mut scales = [ChannelScale::new(1.0 / 1024.0, 0.0); 35];
    scales[34] = ChannelScale::new(0.01, -100.0);
    CanLayout::new(
        &[
            NodeGroup {
                node: 15,
                channels: 31,
            },
            NodeGroup {
                node: 2,
                channels: 1,
            },
            NodeGroup {
                node: 7,
                channels: 3,
            },
        ],
        scales,
    )
    .expect("valid")
}

#[test]
fn other_layouts_fit() {
    let layout = other_robot();
    assert_eq!(layout.frame_count(CanMode::Classic), 11 + 1 + 1);
    let s = [0.5f32; 35];
    let mut out: HVec<CanFrame, 16> = HVec::new();
    layout.pack_setpoints(1, &s, CanMode::Fd, &mut out).unwrap();
    assert_eq!(
        out.iter().map(|f| (f.id, f.len)).collect::<Vec<_>>(),
        [(0x3f0, 64), (0x320, 4), (0x370, 8)]
    );
    out.clear();
    layout
        .pack_setpoints(1, &s, CanMode::Classic, &mut out)
        .unwrap();
    assert_eq!(out[10].id, 0x1fa);
    assert_eq!(out[12].id, 0x170);
}

fn value_in(scale: ChannelScale) -> impl Strategy<Value = f32> {
    let (lo, hi) = scale.range();
    // Mostly in range, some beyond it (saturation).
    prop_oneof![4 => lo..=hi, 1 => (2.0 * lo - hi)..(2.0 * hi - lo)]
}

fn check_close(got: f32, want: f32, scale: ChannelScale) -> Result<(), TestCaseError> {
    let (lo, hi) = scale.range();
    let want = want.clamp(lo, hi);
    // Half an LSB, plus the rounding of the f32 arithmetic itself.
    let tolerance = scale.scale * 0.501 + want.abs() * f32::EPSILON * 4.0;
    prop_assert!(
        (got - want).abs() <= tolerance,
        "got {got}, want {want}, tolerance {tolerance}"
    );
    Ok(())
}

proptest! {
    #[test]
    fn setpoints_round_trip_within_resolution(
        values in prop::array::uniform31(value_in(S1_JOINT_SCALE)),
        grippers in [value_in(S1_GRIPPER_SCALE), value_in(S1_GRIPPER_SCALE)],
        seq in any::<u8>(),
        fd in any::<bool>(),
    ) {
        let layout = CanLayout::S1;
        let mut s = values;
        s[27] = grippers[0];
        s[28] = grippers[1];
        let mode = if fd { CanMode::Fd } else { CanMode::Classic };
        let mut out: HVec<CanFrame, 16> = HVec::new();
        layout.pack_setpoints(seq, &s, mode, &mut out).unwrap();
        let mut back = [f32::NAN; 31];
        for f in &out {
            let sp = layout.decode_setpoint(f).unwrap();
            prop_assert_eq!(sp.seq, seq);
            prop_assert_eq!(sp.mode, mode);
            sp.channels.copy_into(&mut back);
        }
        for (i, (&got, &want)) in back.iter().zip(&s).enumerate() {
            check_close(got, want, layout.scales()[i])?;
        }
    }

    #[test]
    fn feedback_round_trips_within_resolution(
        node in 1u8..=5,
        positions in prop::collection::vec(value_in(S1_JOINT_SCALE), 9),
        status in 0u8..16,
        seq in any::<u8>(),
        fd in any::<bool>(),
    ) {
        let layout = CanLayout::S1;
        let dims = layout.node_dims(node).unwrap();
        let positions = &positions[..dims.len()];
        let mode = if fd { CanMode::Fd } else { CanMode::Classic };
        let status = NodeStatus::from_bits(status).unwrap();
        let mut frames = Vec::new();
        layout.pack_feedback(node, seq, status, positions, mode, |f| frames.push(f)).unwrap();
        let mut back = [f32::NAN; 31];
        for f in &frames {
            let fb = layout.decode_feedback(f).unwrap();
            prop_assert_eq!((fb.node, fb.seq, fb.status), (node, seq, status));
            fb.channels.copy_into(&mut back);
        }
        for (i, &want) in dims.clone().zip(positions) {
            check_close(back[i], want, layout.scales()[i])?;
        }
    }

    #[test]
    fn decoders_never_panic(id in 0u32..0x800, len in any::<u8>(), data in any::<[u8; 32]>()) {
        let mut frame = CanFrame::zeroed(id, len);
        frame.data[..32].copy_from_slice(&data);
        let _ = CanLayout::S1.decode_setpoint(&frame);
        let _ = CanLayout::S1.decode_feedback(&frame);
        let _ = other_robot().decode_setpoint(&frame);
    }

    #[test]
    fn tracker_counts_every_loss(start in any::<u8>(), steps in prop::collection::vec(1u8..=10, 1..50)) {
        let mut t = SequenceTracker::new();
        prop_assert_eq!(t.observe(start), SeqClass::First);
        let mut seq = start;
        for step in steps {
            seq = seq.wrapping_add(step);
            let expected = if step == 1 { SeqClass::Next } else { SeqClass::Gap(step - 1) };
            prop_assert_eq!(t.observe(seq), expected);
            prop_assert_eq!(t.observe(seq), SeqClass::Repeated);
        }
    }
}
