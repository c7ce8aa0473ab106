//! The executor's adversarial tick stream (`firmware_core::adversary`) on a Cortex-M7:
//! QEMU's `mps2-an500` board model, run with `-icount shift=0` so that guest time counts
//! executed instructions, one nanosecond each. SysTick, clocked from that time, measures
//! every call; a loop of known length calibrates it first (instructions per SysTick
//! count). Results go out over semihosting as `m7 key=value ...` lines, which
//! `cargo xtask test` and `cargo xtask bench-compare executor` read; then the firmware
//! exits through semihosting with the run's verdict.
//!
//! ```sh
//! cd cortex-m7 && cargo run --release      # needs qemu-system-arm (see .cargo/config.toml)
//! ```
//!
//! The tick count is `SMOOTHRL_M7_TICKS` at build time (36,000 by default: every host
//! behaviour once). Footprints come from the linker's symbols: flash is code, read-only
//! data and the initial values of `.data`; RAM is `.data`, `.bss` and the deepest stack
//! seen (the stack is painted before the run and scanned after it).
#![no_std]
#![no_main]

use core::panic::PanicInfo;
use cortex_m::peripheral::SYST;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};
use firmware_core::adversary::{self, Adversary, Call, Meter};

/// Servo ticks to run.
const TICKS: u64 = match option_env!("SMOOTHRL_M7_TICKS") {
    Some(s) => parse_u64(s),
    None => 36_000,
};

const fn parse_u64(s: &str) -> u64 {
    let bytes = s.as_bytes();
    let mut i = 0;
    let mut n = 0u64;
    while i < bytes.len() {
        let d = bytes[i];
        assert!(d >= b'0' && d <= b'9', "SMOOTHRL_M7_TICKS is a number");
        n = n * 10 + (d - b'0') as u64;
        i += 1;
    }
    n
}

/// SysTick counts down from this (its 24 bits).
const RELOAD: u32 = 0x00FF_FFFF;
/// The word the stack is painted with.
const PAINT: u32 = 0xDEAD_C0DE;

/// Largest and summed SysTick counts of each kind of call.
#[derive(Default)]
struct Counts {
    max: [u32; 4],
    sum: [u64; 4],
    calls: [u32; 4],
}

/// Reads SysTick around every call.
struct SysTickMeter {
    counts: Counts,
}

fn slot(call: Call) -> usize {
    match call {
        Call::ServoTick => 0,
        Call::FrameTick => 1,
        Call::DecisionTick => 2,
        Call::OnChunk => 3,
    }
}

/// SysTick counts elapsed between two readings (it counts down and wraps at 24 bits).
fn elapsed(before: u32, after: u32) -> u32 {
    before.wrapping_sub(after) & RELOAD
}

impl Meter for SysTickMeter {
    fn measure<T>(&mut self, call: Call, f: impl FnOnce() -> T) -> T {
        let before = SYST::get_current();
        let out = f();
        let after = SYST::get_current();
        let n = elapsed(before, after);
        let i = slot(call);
        self.counts.max[i] = self.counts.max[i].max(n);
        self.counts.sum[i] += u64::from(n);
        self.counts.calls[i] += 1;
        out
    }
}

/// `n` iterations of a two-instruction loop, the same on every run.
fn spin(n: u32) {
    // SAFETY: a register-only countdown loop; it touches no memory and no stack.
    unsafe {
        core::arch::asm!(
            "2:",
            "subs {0}, {0}, #1",
            "bne 2b",
            inout(reg) n => _,
            options(nomem, nostack),
        );
    }
}

unsafe extern "C" {
    static __stext: u8;
    static __erodata: u8;
    static __sdata: u8;
    static __edata: u8;
    static __sbss: u8;
    static __ebss: u8;
    static __sheap: u8;
    static _stack_start: u8;
}

fn address(symbol: &u8) -> usize {
    core::ptr::from_ref(symbol) as usize
}

/// Paints the free stack below the current stack pointer, leaving a margin.
fn paint_stack() {
    let bottom = address(unsafe { &__sheap });
    let sp = cortex_m::register::msp::read() as usize;
    let mut at = bottom.next_multiple_of(4);
    while at + 256 < sp {
        // SAFETY: between the end of .bss and the stack in use: RAM nothing else owns.
        unsafe { core::ptr::write_volatile(at as *mut u32, PAINT) };
        at += 4;
    }
}

/// The deepest the stack went: its top minus the lowest word no longer painted.
fn stack_peak() -> usize {
    let bottom = address(unsafe { &__sheap }).next_multiple_of(4);
    let top = address(unsafe { &_stack_start });
    let mut at = bottom;
    // SAFETY: reads of the RAM painted above (or in use by the stack).
    while at < top && unsafe { core::ptr::read_volatile(at as *const u32) } == PAINT {
        at += 4;
    }
    top - at
}

#[entry]
fn main() -> ! {
    let Some(mut core) = cortex_m::Peripherals::take() else {
        fail("no core peripherals");
    };
    core.SYST.set_clock_source(SystClkSource::Core);
    core.SYST.set_reload(RELOAD);
    core.SYST.clear_current();
    core.SYST.enable_counter();

    // Calibration: 2·n + a few instructions.
    let n = 500_000u32;
    let before = SYST::get_current();
    spin(n);
    let counts = elapsed(before, SYST::get_current());
    let per_count = (2.0 * f64::from(n)) / f64::from(counts.max(1));
    hprintln!(
        "m7 calibration instructions={} counts={} per_count={:.3}",
        2 * n,
        counts,
        per_count
    );

    paint_stack();
    let Ok(mut servo) = adversary::servo_executor() else {
        fail("the executor's setup was refused");
    };
    let mut host = Adversary::new(adversary::SEED);
    let mut meter = SysTickMeter {
        counts: Counts::default(),
    };
    for _ in 0..TICKS {
        host.step(&mut servo, &mut meter);
    }

    let to_instructions = |n: f64| n * per_count;
    for (i, name) in ["servo_tick", "frame_tick", "decision_tick", "on_chunk"]
        .iter()
        .enumerate()
    {
        let c = &meter.counts;
        let mean = c.sum[i] as f64 / f64::from(c.calls[i].max(1));
        hprintln!(
            "m7 call={} calls={} max={:.0} mean={:.0}",
            name,
            c.calls[i],
            to_instructions(f64::from(c.max[i])),
            to_instructions(mean)
        );
    }
    let text = address(unsafe { &__erodata }) - address(unsafe { &__stext });
    let data = address(unsafe { &__edata }) - address(unsafe { &__sdata });
    let bss = address(unsafe { &__ebss }) - address(unsafe { &__sbss });
    hprintln!(
        "m7 footprint flash={} data={} bss={} stack_peak={} executor={} host={}",
        // The vector table and code start at 0; .data's initial values follow the code.
        address(unsafe { &__erodata }) + data,
        data,
        bss,
        stack_peak(),
        core::mem::size_of::<firmware_core::S1ServoExecutor>(),
        core::mem::size_of::<Adversary>()
    );
    let _ = text;
    let t = host.tally();
    let c = servo.frames().counters();
    hprintln!(
        "m7 tally ticks={} episodes={} behaviours_seen={} mispredicted={} lost={} handovers={} late={} rejected={} safe_stops={} clamps={} can_errors={}",
        t.ticks,
        t.episodes,
        t.seen.iter().filter(|&&n| n > 0).count(),
        t.mispredicted,
        t.lost,
        c.handovers,
        c.late_chunks,
        c.rejected_chunks,
        c.safe_stops,
        c.clamps.total(),
        c.can_errors
    );
    // On a line of its own: the report's other numbers are read as f64.
    hprintln!("m7 digest setpoints={}", t.setpoints);
    let ok = t.mispredicted == 0 && t.lost == 0 && c.can_errors == 0 && c.events_dropped == 0;
    hprintln!("m7 done ok={}", ok);
    debug::exit(if ok {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    fail("semihosting exit returned");
}

/// Reports and stops the emulator with a failure.
fn fail(why: &str) -> ! {
    hprintln!("m7 failed: {}", why);
    debug::exit(debug::EXIT_FAILURE);
    loop {
        cortex_m::asm::bkpt();
    }
}

#[panic_handler]
fn panic(info: &PanicInfo) -> ! {
    hprintln!("m7 panicked: {}", info);
    debug::exit(debug::EXIT_FAILURE);
    loop {
        cortex_m::asm::bkpt();
    }
}
