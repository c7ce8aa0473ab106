//! The bus-load table in WIRE.md is the one `protocol::can` computes: the test renders it
//! from the code and fails, printing the table to paste, if the document differs.

// In a test a failed unwrap is a failed test, with its location.
#![allow(clippy::unwrap_used)]

use protocol::can::{
    BitRates, CLASSIC_DATA_LEN, CanLayout, CanMode, Stuffing, classic_frame_bits, classic_frames,
    fd_data_len, fd_frame_bits,
};

const WIRE: &str = include_str!("../WIRE.md");
const BEGIN: &str = "<!-- bus-load table: rendered by tests/bus_load.rs -->\n";
const END: &str = "<!-- end of bus-load table -->";

/// Servo rates of the table's load columns.
const SERVO_HZ: [u32; 2] = [600, 1_000];

/// Tenths of a percent, rounded up, from parts per million.
fn percent(ppm: u64) -> String {
    let tenths = ppm.div_ceil(1_000);
    format!("{}.{} %", tenths / 10, tenths % 10)
}

/// Microseconds with one decimal, rounded up, from nanoseconds.
fn micros(ns: u64) -> String {
    let tenths = ns.div_ceil(100);
    format!("{}.{} µs", tenths / 10, tenths % 10)
}

fn bits_per_second(bps: u32) -> String {
    if bps.is_multiple_of(1_000_000) {
        format!("{} Mbit/s", bps / 1_000_000)
    } else {
        format!("{} kbit/s", bps / 1_000)
    }
}

/// One row per bus: frames, worst-case bits per frame, bus time per tick and load.
fn render() -> String {
    let layout = CanLayout::S1;
    let buses = [
        (CanMode::Classic, BitRates::classic(1_000_000)),
        (CanMode::Fd, BitRates::fd(500_000, 2_000_000)),
        (CanMode::Fd, BitRates::fd(1_000_000, 2_000_000)),
        (CanMode::Fd, BitRates::fd(1_000_000, 5_000_000)),
    ];
    let mut out = String::new();
    out.push_str(
        "| bus | frames per tick, each way | bits per frame, worst case | bus time per tick, both ways, worst case | load at 600 Hz, worst case (no stuff bits) | load at 1 kHz, worst case (no stuff bits) |\n",
    );
    out.push_str("|---|---|---|---|---|---|\n");
    for (mode, rates) in buses {
        // Frame lengths in layout order, counted.
        let mut lengths: Vec<(usize, usize)> = Vec::new();
        for group in layout.groups() {
            let channels = usize::from(group.channels);
            let (len, count) = match mode {
                CanMode::Classic => (CLASSIC_DATA_LEN, classic_frames(channels)),
                CanMode::Fd => (fd_data_len(channels), 1),
            };
            match lengths.iter_mut().find(|(l, _)| *l == len) {
                Some((_, c)) => *c += count,
                None => lengths.push((len, count)),
            }
        }
        let frames: Vec<String> = lengths
            .iter()
            .map(|(len, count)| format!("{count} × {len} B"))
            .collect();
        let bits: Vec<String> = lengths
            .iter()
            .map(|&(len, _)| match mode {
                CanMode::Classic => {
                    let b = classic_frame_bits(len, Stuffing::WorstCase).unwrap();
                    format!("{len} B: {}", b.nominal)
                }
                CanMode::Fd => {
                    let b = fd_frame_bits(len, Stuffing::WorstCase).unwrap();
                    format!("{len} B: {} + {}", b.nominal, b.data)
                }
            })
            .collect();
        let bus = match mode {
            CanMode::Classic => format!("classic, {}", bits_per_second(rates.nominal_bps)),
            CanMode::Fd => format!(
                "FD, {} / {}",
                bits_per_second(rates.nominal_bps),
                bits_per_second(rates.data_bps)
            ),
        };
        let time = layout
            .tick_time_ns(mode, rates, Stuffing::WorstCase)
            .unwrap();
        let loads: Vec<String> = SERVO_HZ
            .iter()
            .map(|&hz| {
                let worst = layout
                    .bus_load_ppm(mode, rates, hz, Stuffing::WorstCase)
                    .unwrap();
                let best = layout
                    .bus_load_ppm(mode, rates, hz, Stuffing::None)
                    .unwrap();
                format!("{} ({})", percent(worst), percent(best))
            })
            .collect();
        out.push_str(&format!(
            "| {bus} | {} | {} | {} | {} |\n",
            frames.join(", "),
            bits.join(", "),
            micros(time),
            loads.join(" | ")
        ));
    }
    out
}

#[test]
fn wire_md_bus_load_table_is_the_codes() {
    let expected = render();
    let start = WIRE
        .find(BEGIN)
        .expect("WIRE.md has the bus-load table's start marker")
        + BEGIN.len();
    let len = WIRE[start..]
        .find(END)
        .expect("WIRE.md has the bus-load table's end marker");
    let documented = &WIRE[start..start + len];
    assert_eq!(
        documented, expected,
        "WIRE.md's bus-load table differs from the code; the code's table:\n{expected}"
    );
}

#[test]
fn percent_and_micros_round_up() {
    assert_eq!(percent(420_000), "42.0 %");
    assert_eq!(percent(420_001), "42.1 %");
    assert_eq!(percent(1_782_000), "178.2 %");
    assert_eq!(micros(81_600), "81.6 µs");
    assert_eq!(micros(81_601), "81.7 µs");
}
