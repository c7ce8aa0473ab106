//! The shipped DBC (`smoothrl_s1.dbc`) agrees with `protocol::can`: every frame id and
//! length, every signal's position, size, byte order, signedness, factor and offset, and the
//! physical values a DBC-driven decoder reads out of packed frames.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};

use protocol::can::*;

const DBC: &str = include_str!("../smoothrl_s1.dbc");
const GROUP_NAMES: [&str; 5] = ["LeftArm", "RightArm", "Torso", "Gripper", "Head"];

#[derive(Debug)]
struct Signal {
    name: String,
    start: u32,
    size: u32,
    little_endian: bool,
    signed: bool,
    factor: f64,
    offset: f64,
}

#[derive(Debug)]
struct Message {
    name: String,
    len: u8,
    signals: Vec<Signal>,
}

/// Reads the `BO_` / `SG_` lines and the FD frame-format attributes; panics on anything
/// malformed in those lines (it is a test of a file we ship).
fn parse(dbc: &str) -> (BTreeMap<u32, Message>, BTreeSet<u32>) {
    let mut messages = BTreeMap::new();
    let mut fd = BTreeSet::new();
    let mut current = None;
    for line in dbc.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("BO_ ") {
            // BO_ <id> <name>: <len> <sender>
            let mut it = rest.split_whitespace();
            let id: u32 = it.next().unwrap().parse().unwrap();
            let name = it.next().unwrap().trim_end_matches(':').to_string();
            let len: u8 = it.next().unwrap().parse().unwrap();
            let msg = Message {
                name,
                len,
                signals: Vec::new(),
            };
            assert!(messages.insert(id, msg).is_none(), "duplicate id {id}");
            current = Some(id);
        } else if let Some(rest) = line.strip_prefix("SG_ ") {
            // SG_ <name> : <start>|<size>@<order><sign> (<factor>,<offset>) [..] "" <rx>
            let (name, rest) = rest.split_once(" : ").unwrap();
            let (layout, rest) = rest.split_once(' ').unwrap();
            let (start, rest2) = layout.split_once('|').unwrap();
            let (size, order_sign) = rest2.split_once('@').unwrap();
            let scaling = rest
                .trim()
                .strip_prefix('(')
                .unwrap()
                .split_once(')')
                .unwrap()
                .0;
            let (factor, offset) = scaling.split_once(',').unwrap();
            let signal = Signal {
                name: name.to_string(),
                start: start.parse().unwrap(),
                size: size.parse().unwrap(),
                little_endian: order_sign.starts_with('1'),
                signed: order_sign.ends_with('-'),
                factor: factor.parse().unwrap(),
                offset: offset.parse().unwrap(),
            };
            let id = current.expect("SG_ after BO_");
            messages.get_mut(&id).unwrap().signals.push(signal);
        } else if let Some(rest) = line.strip_prefix("BA_ \"VFrameFormat\" BO_ ") {
            let mut it = rest.trim_end_matches(';').split_whitespace();
            let id: u32 = it.next().unwrap().parse().unwrap();
            // 14: StandardCAN_FD in the attribute's enum.
            assert_eq!(it.next(), Some("14"));
            fd.insert(id);
        } else if line.is_empty() {
            current = None;
        }
    }
    (messages, fd)
}

/// Every frame the S1 layout puts on the bus in one tick, both directions, both modes.
fn s1_frames() -> Vec<(CanMode, bool, CanFrame)> {
    let layout = CanLayout::S1;
    let mut setpoints = [0.0f32; 31];
    for (i, s) in setpoints.iter_mut().enumerate() {
        *s = (i as f32 * 0.37).sin() * 3.0;
    }
    setpoints[27] = 0.9;
    setpoints[28] = 0.1;
    let mut frames = Vec::new();
    for mode in [CanMode::Classic, CanMode::Fd] {
        layout
            .pack_setpoints_with(9, &setpoints, mode, |f| frames.push((mode, true, f)))
            .unwrap();
        for group in layout.groups() {
            let dims = layout.node_dims(group.node).unwrap();
            let status = NodeStatus::from_bits(NodeStatus::ENABLED).unwrap();
            let positions: Vec<f32> = setpoints[dims].iter().map(|x| x * 0.5).collect();
            layout
                .pack_feedback(group.node, 200, status, &positions, mode, |f| {
                    frames.push((mode, false, f))
                })
                .unwrap();
        }
    }
    frames
}

/// The raw value of `signal` in `data`, as a DBC-driven decoder (little-endian) reads it.
fn raw_value(signal: &Signal, data: &[u8]) -> i64 {
    assert!(signal.little_endian);
    let mut raw: u64 = 0;
    for bit in 0..signal.size {
        let pos = signal.start + bit;
        let byte = data[(pos / 8) as usize];
        raw |= u64::from((byte >> (pos % 8)) & 1) << bit;
    }
    if signal.signed && raw >> (signal.size - 1) & 1 == 1 {
        raw as i64 - (1i64 << signal.size)
    } else {
        raw as i64
    }
}

#[test]
fn dbc_matches_the_layout() {
    let (messages, fd_ids) = parse(DBC);
    let layout = CanLayout::S1;
    let frames = s1_frames();
    let ids: BTreeSet<u32> = frames.iter().map(|(_, _, f)| f.id).collect();
    assert_eq!(
        ids,
        messages.keys().copied().collect(),
        "the DBC lists exactly the layout's frames"
    );
    assert_eq!(frames.len(), 2 * (S1_CLASSIC_FRAMES + S1_FD_FRAMES));
    let expected_fd: BTreeSet<u32> = frames
        .iter()
        .filter(|(mode, _, _)| *mode == CanMode::Fd)
        .map(|(_, _, f)| f.id)
        .collect();
    assert_eq!(fd_ids, expected_fd, "FD frames are marked StandardCAN_FD");

    for (mode, setpoint, frame) in &frames {
        let msg = &messages[&frame.id];
        assert_eq!(msg.len, frame.len, "{}", msg.name);
        let (node, index, channels) = if *setpoint {
            let d = layout.decode_setpoint(frame).unwrap();
            (d.node, d.index, d.channels)
        } else {
            let d = layout.decode_feedback(frame).unwrap();
            (d.node, d.index, d.channels)
        };
        let group = GROUP_NAMES[usize::from(node) - 1];
        let suffix = match mode {
            CanMode::Classic => format!("_{index}"),
            CanMode::Fd => "_FD".to_string(),
        };
        let kind = if *setpoint { "Setpoint" } else { "Feedback" };
        assert_eq!(msg.name, format!("{kind}{group}{suffix}"));

        let flag_name = if *setpoint { "Flags" } else { "Status" };
        let (flag_start, first_channel_start) = match mode {
            CanMode::Classic => (56, 8),
            CanMode::Fd => (8, 16),
        };
        let mut seen = 0;
        let node_first = layout.node_dims(node).unwrap().start;
        for signal in &msg.signals {
            assert!(signal.little_endian, "{}", signal.name);
            let raw = raw_value(signal, frame.payload());
            let physical = raw as f64 * signal.factor + signal.offset;
            match signal.name.as_str() {
                "Seq" => {
                    assert_eq!((signal.start, signal.size, signal.signed), (0, 8, false));
                    assert_eq!((signal.factor, signal.offset), (1.0, 0.0));
                    assert_eq!(physical, f64::from(frame.data[0]));
                    assert_eq!(raw, if *setpoint { 9 } else { 200 });
                }
                name if name == flag_name => {
                    assert_eq!(
                        (signal.start, signal.size, signal.signed),
                        (flag_start, 8, false)
                    );
                    assert_eq!((signal.factor, signal.offset), (1.0, 0.0));
                }
                name => {
                    let (prefix, channel) = name.rsplit_once('_').unwrap();
                    assert_eq!(prefix, group, "{name}");
                    let channel: usize = channel.parse().unwrap();
                    let dim = node_first + channel;
                    let slot = dim - channels.dims().start;
                    assert!(channels.dims().contains(&dim), "{name} in {}", msg.name);
                    assert_eq!(signal.start, first_channel_start + 16 * slot as u32);
                    assert_eq!((signal.size, signal.signed), (16, true), "{name}");
                    let scale = layout.scales()[dim];
                    assert_eq!(signal.factor, f64::from(scale.scale), "{name}");
                    assert_eq!(signal.offset, f64::from(scale.offset), "{name}");
                    assert_eq!(raw, i64::from(channels.raw()[slot]), "{name}");
                    // Powers of two: the DBC's decimal factor and the f32 agree exactly.
                    assert_eq!(physical, f64::from(channels.values()[slot]), "{name}");
                }
            }
            seen += 1;
        }
        assert_eq!(seen, 2 + channels.values().len(), "{}", msg.name);
    }
}

/// The bus time the DBC's frames take per tick (every message once: setpoints and feedback)
/// is the layout's, so the bus-load table in WIRE.md holds for the frames the DBC describes.
#[test]
fn dbc_frames_take_the_layouts_bus_time() {
    let (messages, fd_ids) = parse(DBC);
    let rates = [
        BitRates::classic(1_000_000),
        BitRates::fd(1_000_000, 2_000_000),
        BitRates::fd(1_000_000, 5_000_000),
    ];
    for stuffing in [Stuffing::None, Stuffing::WorstCase] {
        for rate in rates {
            for mode in [CanMode::Classic, CanMode::Fd] {
                let from_dbc: u64 = messages
                    .iter()
                    .filter(|(id, _)| fd_ids.contains(id) == (mode == CanMode::Fd))
                    .map(|(_, m)| {
                        let len = usize::from(m.len);
                        let bits = match mode {
                            CanMode::Classic => classic_frame_bits(len, stuffing),
                            CanMode::Fd => fd_frame_bits(len, stuffing),
                        };
                        bits.unwrap().time_ns(rate).unwrap()
                    })
                    .sum();
                let from_layout = CanLayout::S1.tick_time_ns(mode, rate, stuffing).unwrap();
                assert_eq!(from_dbc, from_layout, "{mode:?} {rate:?} {stuffing:?}");
            }
        }
    }
}
