//! The critic ensemble's members split over CPU threads.
//!
//! The `N` critics are independent networks, so a step's per-member work (forward,
//! backward, Adam update) can run on several threads at once, each thread with one
//! libtorch intra-op thread. On a small core count this beats one member at a time on
//! an intra-op team: every operation of a `B × 512` layer is too short for a team to pay
//! off its fork and join, where a thread of its own keeps a core busy with no waiting.
//!
//! Every job is computed before any is finished: a finish writes the shared weights in
//! place (an Adam update), and a write while another thread still holds a member's
//! autograd graph would change the version of the stacked tensor that graph saved.

use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::Barrier;

/// Runs `compute` on every job and then, once every job is computed, `finish` on each
/// result, and returns the finished results in job order.
///
/// With `threads` above 1 the jobs are split into that many contiguous groups (at most
/// one per job), each on its own thread, the caller's thread taking the first; each runs
/// with one libtorch intra-op thread, and the caller's intra-op thread count is restored
/// afterwards. With 1 everything runs on the caller's thread, as it is.
///
/// A panic in any job is raised again on the caller once every thread has stopped.
pub fn compute_then_finish<J, C, T>(
    threads: usize,
    jobs: Vec<J>,
    compute: impl Fn(J) -> C + Sync,
    finish: impl Fn(C) -> T + Sync,
) -> Vec<T>
where
    J: Send,
    C: Send,
    T: Send,
{
    let threads = threads.clamp(1, jobs.len().max(1));
    if threads == 1 {
        let computed: Vec<C> = jobs.into_iter().map(&compute).collect();
        return computed.into_iter().map(&finish).collect();
    }
    let per_group = jobs.len().div_ceil(threads);
    let mut groups: Vec<Vec<J>> = Vec::with_capacity(threads);
    let mut jobs = jobs.into_iter().peekable();
    while jobs.peek().is_some() {
        groups.push(jobs.by_ref().take(per_group).collect());
    }
    let barrier = Barrier::new(groups.len());
    let run_group = |group: Vec<J>| {
        // libtorch sets a thread's intra-op count from a process-wide value at the
        // thread's first parallel operation, unless that happened already: trigger it
        // first, so the count set next stays.
        let _ = tch::get_num_threads();
        tch::set_num_threads(1);
        let computed = catch_unwind(AssertUnwindSafe(|| {
            group.into_iter().map(&compute).collect::<Vec<C>>()
        }));
        // Every thread reaches the barrier, whatever happened to its jobs, so none waits
        // forever on one that panicked.
        barrier.wait();
        match computed {
            Ok(computed) => catch_unwind(AssertUnwindSafe(|| {
                computed.into_iter().map(&finish).collect::<Vec<T>>()
            })),
            Err(panic) => Err(panic),
        }
    };
    let caller_threads = tch::get_num_threads();
    let outcomes = std::thread::scope(|scope| {
        let mut groups = groups.into_iter();
        let first = groups.next().unwrap_or_default();
        let others: Vec<_> = groups
            .map(|group| scope.spawn(|| run_group(group)))
            .collect();
        let mut outcomes = vec![run_group(first)];
        for handle in others {
            outcomes.push(handle.join().unwrap_or_else(Err));
        }
        outcomes
    });
    tch::set_num_threads(caller_threads);
    let mut results = Vec::new();
    for outcome in outcomes {
        match outcome {
            Ok(group) => results.extend(group),
            Err(panic) => resume_unwind(panic),
        }
    }
    results
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;
    use std::thread::ThreadId;

    #[test]
    fn every_job_is_computed_before_any_is_finished_and_results_keep_job_order() {
        for threads in [1, 2, 3, 8] {
            let log = Mutex::new(Vec::new());
            let out = compute_then_finish(
                threads,
                (0..7).collect(),
                |j: i32| {
                    log.lock()
                        .expect("log")
                        .push(("compute", std::thread::current().id()));
                    j * 10
                },
                |c: i32| {
                    log.lock()
                        .expect("log")
                        .push(("finish", std::thread::current().id()));
                    c + 1
                },
            );
            assert_eq!(out, [1, 11, 21, 31, 41, 51, 61], "{threads} threads");
            let log = log.into_inner().expect("log");
            let last_compute = log.iter().rposition(|(what, _)| *what == "compute");
            let first_finish = log.iter().position(|(what, _)| *what == "finish");
            assert!(last_compute < first_finish, "{threads} threads: {log:?}");
            let mut ids: Vec<ThreadId> = log.iter().map(|(_, id)| *id).collect();
            ids.sort_by_key(|id| format!("{id:?}"));
            ids.dedup();
            assert_eq!(ids.len(), threads.min(7), "{threads} threads");
        }
    }

    #[test]
    fn the_callers_intra_op_thread_count_is_restored() {
        let before = tch::get_num_threads();
        let _ = compute_then_finish(2, vec![1, 2], |j: i32| j, |c: i32| c);
        assert_eq!(tch::get_num_threads(), before);
    }

    #[test]
    fn the_intra_op_guard_restores_the_count_it_found() {
        let _ = tch::get_num_threads();
        tch::set_num_threads(3);
        {
            let _one = IntraOpThreads::set(1);
            assert_eq!(tch::get_num_threads(), 1);
        }
        assert_eq!(tch::get_num_threads(), 3);
    }

    #[test]
    fn a_panicking_job_reaches_the_caller_and_stops_no_thread_for_ever() {
        let outcome = catch_unwind(|| {
            compute_then_finish(
                2,
                vec![1, 2, 3, 4],
                |j: i32| {
                    assert_ne!(j, 4, "job 4 fails");
                    j
                },
                |c: i32| c,
            )
        });
        assert!(outcome.is_err());
    }
}

/// Sets libtorch's intra-op thread count for as long as it lives, then restores the
/// previous count. A learner step on the CPU runs at one: its work is split over
/// threads of its own, and an OpenMP team left behind by a parallel operation keeps
/// spinning for milliseconds afterwards, on a core those threads need.
#[derive(Debug)]
pub struct IntraOpThreads {
    previous: i32,
}

impl IntraOpThreads {
    /// `threads` intra-op threads until the guard drops.
    pub fn set(threads: i32) -> Self {
        // Read first: a thread's first parallel operation would replace the count.
        let previous = tch::get_num_threads();
        tch::set_num_threads(threads);
        Self { previous }
    }
}

impl Drop for IntraOpThreads {
    fn drop(&mut self) {
        tch::set_num_threads(self.previous);
    }
}
