//! The engine's threads: one forward pass runs on every thread of a small pool at once, each
//! computing its share of the columns of every linear layer and meeting the others at a spinning
//! barrier after it. One wake-up per pass instead of one per layer: waking a sleeping worker
//! costs tens of microseconds, as long as a small layer takes.

use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock, RwLock};

/// Spins (`pause`) between two offers of a waiter to yield its core: the scheduler may have put
/// both threads of a pass on one core for a while (after the caller kept the other core busy),
/// where spinning without yielding only delays the thread being waited for; yielding at every
/// turn instead costs a system call per turn.
const SPINS_PER_YIELD: u32 = 256;

/// A barrier whose waiters spin (then yield) instead of sleeping.
#[derive(Debug)]
struct SpinBarrier {
    n: usize,
    count: AtomicUsize,
    generation: AtomicUsize,
}

impl SpinBarrier {
    fn new(n: usize) -> Self {
        Self {
            n,
            count: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
        }
    }

    fn wait(&self) {
        let generation = self.generation.load(Ordering::Acquire);
        if self.count.fetch_add(1, Ordering::AcqRel) + 1 == self.n {
            self.count.store(0, Ordering::Relaxed);
            self.generation.fetch_add(1, Ordering::Release);
            return;
        }
        let mut spins = 0u32;
        while self.generation.load(Ordering::Acquire) == generation {
            spins += 1;
            if spins.is_multiple_of(SPINS_PER_YIELD) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
    }
}

/// What the threads of one pass share: the barrier, and per thread two slots for its part of a
/// result, used in turn (a thread writes its part of one layer's output while a slower one may
/// still read the previous layer's).
#[derive(Debug)]
struct Shared {
    barrier: SpinBarrier,
    slots: Vec<[RwLock<Vec<f32>>; 2]>,
}

/// One thread's view of a pass: its index among `n` threads and the shared buffers.
#[derive(Debug)]
pub struct Team<'a> {
    tid: usize,
    n: usize,
    shared: &'a Shared,
    turn: Cell<usize>,
}

impl Team<'_> {
    /// This thread's share `[start, end)` of `items` work items.
    pub fn share(&self, items: usize) -> (usize, usize) {
        self.share_of(self.tid, items)
    }

    /// Thread `tid`'s share `[start, end)` of `items` work items.
    pub fn share_of(&self, tid: usize, items: usize) -> (usize, usize) {
        (items * tid / self.n, items * (tid + 1) / self.n)
    }

    /// Whether this is the thread whose result the pass returns.
    pub fn is_leader(&self) -> bool {
        self.tid == 0
    }

    /// Hands this thread's part of a result to the others and calls `read(tid, part)` with
    /// every thread's part (its own included), once all have handed theirs.
    pub fn exchange(&self, mine: Vec<f32>, mut read: impl FnMut(usize, &[f32])) {
        if self.n == 1 {
            return read(0, &mine);
        }
        let turn = self.turn.get();
        self.turn.set(turn ^ 1);
        let write = |slot: &RwLock<Vec<f32>>| {
            *slot
                .write()
                .unwrap_or_else(|poisoned| poisoned.into_inner()) = mine;
        };
        write(&self.shared.slots[self.tid][turn]);
        self.shared.barrier.wait();
        for (tid, slots) in self.shared.slots.iter().enumerate() {
            let part = slots[turn]
                .read()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            read(tid, &part);
        }
    }
}

/// Where a pool's threads come from.
#[derive(Debug)]
enum Threads {
    /// Passes run on the calling thread alone.
    Caller,
    /// Rayon's global pool, which Burn's ops use too: no extra threads compete for the cores
    /// (a spinning barrier waits badly for a thread the scheduler has put aside).
    Global,
    /// A pool of its own.
    Own(rayon::ThreadPool),
}

/// A pool of threads that run passes together, one pass at a time.
#[derive(Debug)]
pub struct TeamPool {
    threads: Threads,
    size: usize,
    /// Passes run one after another: two passes interleaved on the threads would wait on each
    /// other's barriers.
    exclusive: Mutex<()>,
}

impl TeamPool {
    /// The process-wide pool: the threads of Rayon's global pool (`RAYON_NUM_THREADS`, else one
    /// per hardware thread).
    pub fn global() -> &'static TeamPool {
        static POOL: OnceLock<TeamPool> = OnceLock::new();
        POOL.get_or_init(|| {
            let size = rayon::current_num_threads();
            TeamPool {
                threads: if size > 1 {
                    Threads::Global
                } else {
                    Threads::Caller
                },
                size,
                exclusive: Mutex::new(()),
            }
        })
    }

    /// A pool of `threads` threads of its own (1: passes run on the caller).
    pub fn new(threads: usize) -> Self {
        let pool = (threads > 1)
            .then(|| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("maniflow-engine-{i}"))
                    .build()
                    .ok()
            })
            .flatten();
        match pool {
            Some(pool) => Self {
                threads: Threads::Own(pool),
                size: threads,
                exclusive: Mutex::new(()),
            },
            None => Self {
                threads: Threads::Caller,
                size: 1,
                exclusive: Mutex::new(()),
            },
        }
    }

    /// Runs `pass` on every thread and returns the leader's result; with `solo`, on the caller
    /// alone. Called from a thread of the pool itself (a pass inside a Rayon job), it runs on
    /// that thread alone too: waiting for the pool's other threads from inside it could wait for
    /// ever.
    pub fn run<T: Send>(&self, solo: bool, pass: impl Fn(&Team) -> Option<T> + Sync) -> T {
        let inside = solo
            || match &self.threads {
                Threads::Caller => true,
                Threads::Global => rayon::current_thread_index().is_some(),
                Threads::Own(pool) => pool.current_thread_index().is_some(),
            };
        let n = if inside { 1 } else { self.size };
        let shared = Shared {
            barrier: SpinBarrier::new(n),
            slots: (0..n)
                .map(|_| [RwLock::new(Vec::new()), RwLock::new(Vec::new())])
                .collect(),
        };
        let team = |tid| Team {
            tid,
            n,
            shared: &shared,
            turn: Cell::new(0),
        };
        let result = if n == 1 {
            pass(&team(0))
        } else {
            // The lock guards no data: a panicked pass leaves nothing to repair.
            let _one_at_a_time = self
                .exclusive
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            let results = match &self.threads {
                Threads::Own(pool) => pool.broadcast(|ctx| pass(&team(ctx.index()))),
                _ => rayon::broadcast(|ctx| pass(&team(ctx.index()))),
            };
            results.into_iter().flatten().next()
        };
        result.expect("the leader thread returns the pass's result")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_thread_sees_every_part_of_an_exchanged_result() {
        for threads in [1, 2, 3] {
            let pool = TeamPool::new(threads);
            let sums = pool.run(false, |team| {
                let mut total = 0.0;
                // Several rounds, so the slots are reused in turn.
                for round in 0..5 {
                    let (a, b) = team.share(100);
                    let mine: Vec<f32> = (a..b).map(|i| (i * round) as f32).collect();
                    let mut v = vec![0f32; 100];
                    team.exchange(mine, |tid, part| {
                        let (a, _) = team.share_of(tid, 100);
                        v[a..a + part.len()].copy_from_slice(part);
                    });
                    total += v.iter().sum::<f32>();
                }
                team.is_leader().then_some(total)
            });
            let want: f32 = (0..5)
                .map(|r| (0..100).map(|i| (i * r) as f32).sum::<f32>())
                .sum();
            assert_eq!(sums, want, "{threads} threads");
        }
    }
}
