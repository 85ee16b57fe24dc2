//! An endless stream of training samples produced ahead on worker threads: sample `i` is a
//! function of its index alone ([`SampleSource`]), so the stream is the same for any number
//! of workers and a resumed run continues it. Both networks' generators feed one.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex};

use anyhow::{anyhow, Result};
use rand::rngs::StdRng;
use rand::SeedableRng;

/// Golden-ratio increment that spreads sample indices over seeds.
const SEED_MIX: u64 = 0x9E37_79B9_7F4A_7C15;

/// The generator of sample `i` of a stream seeded `seed`, for the draw `salt`.
pub fn sub_rng(seed: u64, i: u64, salt: u64) -> StdRng {
    StdRng::seed_from_u64(seed ^ i.wrapping_mul(SEED_MIX) ^ salt.rotate_left(17))
}

/// Something that makes sample `i` of an endless stream from its index alone (so the stream
/// is the same for any number of workers), shared by the worker threads of a [`Stream`].
pub trait SampleSource: Send + Sync + 'static {
    type Sample: Send + 'static;
    /// Sample `i`.
    fn make(&self, i: u64) -> Result<Self::Sample>;
    /// Samples generated ahead of the consumer.
    fn queue_len(&self) -> usize;
}

struct Queue<T> {
    next_job: u64,
    taken: u64,
    ready: BTreeMap<u64, Result<T, String>>,
    stop: bool,
}

struct Shared<G: SampleSource> {
    gen: Arc<G>,
    q: Mutex<Queue<G::Sample>>,
    cv_ready: Condvar,
    cv_space: Condvar,
    cap: u64,
}

/// Samples `start, start + 1, …` of a [`SampleSource`], produced ahead by worker threads and
/// handed out in order.
pub struct Stream<G: SampleSource> {
    shared: Arc<Shared<G>>,
    workers: Vec<std::thread::JoinHandle<()>>,
    next: u64,
}

impl<G: SampleSource> Stream<G> {
    /// Starts `workers` threads (0 = generate on the caller's thread) at sample `start`.
    pub fn start(gen: Arc<G>, start: u64, workers: usize) -> Self {
        let cap = gen.queue_len().max(1) as u64;
        let shared = Arc::new(Shared {
            gen,
            q: Mutex::new(Queue {
                next_job: start,
                taken: start,
                ready: BTreeMap::new(),
                stop: false,
            }),
            cv_ready: Condvar::new(),
            cv_space: Condvar::new(),
            cap,
        });
        let workers = (0..workers)
            .map(|_| {
                let sh = shared.clone();
                std::thread::spawn(move || worker(&sh))
            })
            .collect();
        Self {
            shared,
            workers,
            next: start,
        }
    }

    /// Index of the next sample [`Stream::take`] returns.
    pub fn position(&self) -> u64 {
        self.next
    }

    /// The next sample (waits for a worker if needed).
    pub fn take(&mut self) -> Result<G::Sample> {
        let i = self.next;
        self.next += 1;
        if self.workers.is_empty() {
            return self.shared.gen.make(i);
        }
        let mut q = self.shared.q.lock().expect("stream queue");
        let r = loop {
            if let Some(r) = q.ready.remove(&i) {
                break r;
            }
            q = self.shared.cv_ready.wait(q).expect("stream queue");
        };
        q.taken = i + 1;
        self.shared.cv_space.notify_all();
        r.map_err(|e| anyhow!(e))
    }
}

fn worker<G: SampleSource>(sh: &Shared<G>) {
    loop {
        let job = {
            let mut q = sh.q.lock().expect("stream queue");
            while !q.stop && q.next_job >= q.taken + sh.cap {
                q = sh.cv_space.wait(q).expect("stream queue");
            }
            if q.stop {
                return;
            }
            q.next_job += 1;
            q.next_job - 1
        };
        let r = sh.gen.make(job).map_err(|e| format!("{e:#}"));
        let mut q = sh.q.lock().expect("stream queue");
        q.ready.insert(job, r);
        sh.cv_ready.notify_all();
    }
}

impl<G: SampleSource> Drop for Stream<G> {
    fn drop(&mut self) {
        if let Ok(mut q) = self.shared.q.lock() {
            q.stop = true;
        }
        self.shared.cv_space.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// Worker threads for `requested` (0 = one per two cores, at least one).
pub fn worker_count(requested: usize) -> usize {
    if requested > 0 {
        return requested;
    }
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2);
    (cores / 2).max(1)
}
