//! Units of work shared out to worker threads, each with its own state (a libtorch model is not
//! `Sync`, so every worker loads its own) and one libtorch thread.
//!
//! A forward pass is a long chain of small operations, and splitting each one over libtorch's
//! threads spends much of the time waking and joining them (two intra-op threads ran the paper
//! network no faster than one on a 2-core machine); whole units per worker keep every core busy
//! without that synchronisation. Used by `predict` ([`crate::predict::predict_rows_parallel`])
//! and `refine` on the CPU, and by their benchmarks.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// How many workers `predict` and `refine` run on `device`: the requested count (`-j`), else
/// every core, on the CPU; one (a single stream of passes) on a GPU.
pub fn worker_count(device: tch::Device, requested: Option<usize>) -> usize {
    match device {
        tch::Device::Cpu => {
            requested.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        }
        _ => 1,
    }
}

/// `work(state, i)` for every unit `i` in `0..n` on `workers` threads (capped at `n`; one runs
/// on the calling thread), each with its own `init()` state and one libtorch thread; the results
/// in unit order. An `init` error is returned first; otherwise the error of the lowest failed
/// unit, and units after it are skipped (earlier ones still run, so which error comes back does
/// not depend on the worker count).
pub fn run_on_workers<S, T: Send, E: Send>(
    workers: usize,
    n: usize,
    init: impl Fn() -> Result<S, E> + Sync,
    work: impl Fn(&mut S, usize) -> Result<T, E> + Sync,
) -> Result<Vec<T>, E> {
    let next = AtomicUsize::new(0);
    let first_failed = AtomicUsize::new(usize::MAX);
    let done: Mutex<Vec<Option<Result<T, E>>>> = Mutex::new((0..n).map(|_| None).collect());
    let init_error: Mutex<Option<E>> = Mutex::new(None);
    let worker = || {
        tch::set_num_threads(1);
        let mut state = match init() {
            Ok(s) => s,
            Err(e) => {
                init_error.lock().expect("no panics").get_or_insert(e);
                first_failed.store(0, Ordering::SeqCst);
                return;
            }
        };
        loop {
            let i = next.fetch_add(1, Ordering::SeqCst);
            if i >= n || i > first_failed.load(Ordering::SeqCst) {
                break;
            }
            let r = work(&mut state, i);
            if r.is_err() {
                first_failed.fetch_min(i, Ordering::SeqCst);
            }
            done.lock().expect("no panics")[i] = Some(r);
        }
    };
    let w = workers.clamp(1, n.max(1));
    if w == 1 {
        worker();
    } else {
        std::thread::scope(|scope| {
            for _ in 0..w {
                scope.spawn(worker);
            }
        });
    }
    if let Some(e) = init_error.into_inner().expect("no panics") {
        return Err(e);
    }
    // units after the first failure were skipped (None); the failure comes first in order
    done.into_inner()
        .expect("no panics")
        .into_iter()
        .map_while(|r| r)
        .collect::<Result<Vec<T>, E>>()
        .inspect(|v| assert_eq!(v.len(), n, "every unit ran"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_come_in_unit_order_for_any_worker_count() {
        for w in [1, 2, 5] {
            let out: Result<Vec<usize>, ()> =
                run_on_workers(w, 20, || Ok(10), |s: &mut usize, i| Ok(*s * i));
            assert_eq!(out.unwrap(), (0..20).map(|i| 10 * i).collect::<Vec<_>>());
        }
    }

    #[test]
    fn the_lowest_failed_unit_and_init_errors_are_returned() {
        for w in [1, 2, 3] {
            let r: Result<Vec<usize>, usize> = run_on_workers(
                w,
                30,
                || Ok(()),
                |_, i| if i == 7 || i == 20 { Err(i) } else { Ok(i) },
            );
            assert_eq!(r, Err(7), "{w} workers");
            let r: Result<Vec<usize>, &str> =
                run_on_workers(w, 4, || Err("load"), |_: &mut (), i| Ok(i));
            assert_eq!(r, Err("load"));
        }
    }
}
