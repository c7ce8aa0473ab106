//! The controller process's real-time setup: its memory locked (`mlockall`) and the
//! `SCHED_FIFO` policy where the system permits them, and a plain account of what it got.

use core::fmt;

/// The `SCHED_FIFO` priority asked for (capped at the system's maximum).
pub const FIFO_PRIORITY: i32 = 80;

/// What the real-time setup got.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RealtimeSetup {
    /// `Ok(priority)`, or the error name (`EPERM`, …) of the refusal.
    pub fifo: Result<i32, String>,
    /// `Ok(true)`: current and future pages locked; `Ok(false)`: current pages only (a
    /// finite `RLIMIT_MEMLOCK` would make later allocations fail under `MCL_FUTURE`);
    /// `Err`: the error name.
    pub memory: Result<bool, String>,
    /// `RLIMIT_MEMLOCK` in bytes, `None` when unlimited.
    pub memlock_limit: Option<u64>,
}

impl fmt::Display for RealtimeSetup {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.fifo {
            Ok(p) => write!(f, "realtime: SCHED_FIFO priority {p}")?,
            Err(e) => write!(f, "realtime: SCHED_FIFO refused ({e})")?,
        }
        match (&self.memory, self.memlock_limit) {
            (Ok(true), _) => write!(f, ", memory locked"),
            (Ok(false), Some(l)) => write!(
                f,
                ", memory locked (current pages only: RLIMIT_MEMLOCK {} KiB)",
                l / 1024
            ),
            (Ok(false), None) => write!(f, ", memory locked (current pages only)"),
            (Err(e), _) => write!(f, ", memory not locked ({e})"),
        }
    }
}

#[cfg(unix)]
fn errno_name() -> String {
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EPERM) => "EPERM".to_owned(),
        Some(libc::ENOMEM) => "ENOMEM".to_owned(),
        Some(libc::EAGAIN) => "EAGAIN".to_owned(),
        Some(libc::EINVAL) => "EINVAL".to_owned(),
        _ => e.to_string(),
    }
}

/// Locks the process's memory and asks for `SCHED_FIFO` for the calling thread (the
/// deadline loop's). Refusals are reported, not errors: the loop runs either way.
pub fn setup() -> RealtimeSetup {
    let (memory, memlock_limit) = lock_memory();
    RealtimeSetup {
        fifo: fifo(),
        memory,
        memlock_limit,
    }
}

/// Locks the process's memory (`mlockall`): whether future pages are locked too (or the
/// error name), and `RLIMIT_MEMLOCK` in bytes (`None`: unlimited).
#[cfg(unix)]
pub fn lock_memory() -> (Result<bool, String>, Option<u64>) {
    // SAFETY: getrlimit writes one rlimit into the struct it is given.
    let memlock_limit = unsafe {
        let mut l = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        if libc::getrlimit(libc::RLIMIT_MEMLOCK, &raw mut l) == 0 {
            (l.rlim_cur != libc::RLIM_INFINITY).then_some(l.rlim_cur)
        } else {
            Some(0)
        }
    };
    // SAFETY: geteuid has no preconditions.
    let root = unsafe { libc::geteuid() } == 0;
    // MCL_FUTURE under a finite limit makes any later allocation past the limit fail; lock
    // the future too only where the limit cannot bite (unlimited, or root, which Linux
    // exempts with CAP_IPC_LOCK).
    let future = memlock_limit.is_none() || root;
    let flags = if future {
        libc::MCL_CURRENT | libc::MCL_FUTURE
    } else {
        libc::MCL_CURRENT
    };
    // SAFETY: mlockall takes flags only.
    let memory = if unsafe { libc::mlockall(flags) } == 0 {
        Ok(future)
    } else {
        Err(errno_name())
    };
    (memory, memlock_limit)
}

/// Asks for `SCHED_FIFO` at [`FIFO_PRIORITY`] for the calling thread: the priority got, or
/// the error name.
#[cfg(unix)]
pub fn fifo() -> Result<i32, String> {
    // SAFETY: sched_get_priority_max takes a policy only.
    let max = unsafe { libc::sched_get_priority_max(libc::SCHED_FIFO) };
    let priority = FIFO_PRIORITY.min(max.max(1));
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; param outlives the call.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &raw const param) } == 0 {
        Ok(priority)
    } else {
        Err(errno_name())
    }
}

/// Not a Unix: nothing is locked.
#[cfg(not(unix))]
pub fn lock_memory() -> (Result<bool, String>, Option<u64>) {
    (Err("not supported here".to_owned()), None)
}

/// Not a Unix: nothing is asked for.
#[cfg(not(unix))]
pub fn fifo() -> Result<i32, String> {
    Err("not supported here".to_owned())
}
