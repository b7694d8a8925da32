//! Independent per-modality branches of one forward pass, side by side.
//!
//! Why: at batch 1 a stream's encoder is a chain of small ops, each split
//! among the threads and joined again, and most of a 2-thread pool's time
//! went to those joins (README's performance section: CNN+LSTM at batch 1
//! ran 1.35x faster on two threads than on one). Streams that do not read
//! each other can instead run one a thread. Only where nothing is recorded
//! for a backward pass (inference): a training step records its graph in
//! one fixed order, so its gradients do not depend on thread timing.

use rayon::prelude::*;

/// `f` on each of `inputs`, in order: all at once on the thread pool where
/// `concurrent`, one after another otherwise.
pub fn per_stream<T, R, F>(inputs: Vec<T>, concurrent: bool, f: F) -> Vec<R>
where
    T: Send,
    R: Send,
    F: Fn(T) -> R + Sync + Send,
{
    if concurrent && inputs.len() > 1 {
        inputs.into_par_iter().map(f).collect()
    } else {
        inputs.into_iter().map(f).collect()
    }
}

/// `(a(), b())`: at once on the thread pool where `concurrent`, one after
/// the other otherwise (two streams of different types).
pub fn side_by_side<A, B>(
    concurrent: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B)
where
    A: Send,
    B: Send,
{
    if concurrent {
        rayon::join(a, b)
    } else {
        (a(), b())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Arrives at `meeting` and waits for a second arrival: whether it came
    /// (a guard of 10 s instead of a wait forever, so that streams run one
    /// after the other fail the test rather than hang it).
    fn meet(meeting: &AtomicUsize) -> bool {
        meeting.fetch_add(1, Ordering::SeqCst);
        let guard = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while meeting.load(Ordering::SeqCst) < 2 {
            if std::time::Instant::now() > guard {
                return false;
            }
            std::thread::yield_now();
        }
        true
    }

    /// Concurrent or not, the results come back in the inputs' order, and
    /// concurrent streams do run at the same time on a 2-thread pool: two
    /// streams that each wait for the other both see it arrive.
    #[test]
    fn results_keep_the_inputs_order_and_streams_share_the_pool() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("a thread pool");
        let ordered = pool.install(|| per_stream((0..5).collect(), true, |i: usize| i * i));
        assert_eq!(ordered, vec![0, 1, 4, 9, 16]);
        assert_eq!(per_stream(vec![3, 1], false, |i: usize| i + 1), vec![4, 2]);
        let meeting = AtomicUsize::new(0);
        let together =
            pool.install(|| per_stream(vec![1, 2], true, |i: usize| (i, meet(&meeting))));
        assert_eq!(together, vec![(1, true), (2, true)]);
        let meeting = AtomicUsize::new(0);
        let pair = pool.install(|| side_by_side(true, || meet(&meeting), || meet(&meeting)));
        assert_eq!(pair, (true, true));
    }
}
