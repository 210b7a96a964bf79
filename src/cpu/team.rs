//! A pair of threads for products too short for a thread pool: at B·T = 10
//! rows one matmul takes a few microseconds, less than a rayon wake-up, yet
//! the weights (3.5 MB for *small*, 25 MB for *base*) stream from cache on
//! every step. Splitting each product's column panels between two threads
//! halves both the FLOPs and the bytes per core.
//!
//! Items are claimed from both ends of one atomic range: the caller takes
//! them from the front, the helper from the back. On an idle machine each
//! thread keeps doing the same half (so its half of the weights stays in its
//! L2); when the helper is descheduled (another process on the other core),
//! the caller simply takes everything and waits for nothing it did not hand
//! out. The helper spins briefly between jobs and parks when idle.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long the helper spins for the next job before parking.
const SPIN: Duration = Duration::from_micros(300);

type Job = dyn Fn(usize) + Sync;

struct Shared {
    /// `generation << 32 | front << 16 | back`: items `front..back` are unclaimed.
    range: AtomicU64,
    /// Items finished in the current generation.
    done: AtomicUsize,
    /// The current job as a fat pointer; only dereferenced after a claim.
    job: [AtomicUsize; 2],
    stop: AtomicBool,
}

impl Shared {
    /// Claims one item of generation `gen` from the front or the back.
    fn claim(&self, gen: u64, front: bool) -> Option<usize> {
        let mut cur = self.range.load(Ordering::Acquire);
        loop {
            let (g, f, b) = (cur >> 32, (cur >> 16) & 0xffff, cur & 0xffff);
            if g != gen || f >= b {
                return None;
            }
            let (next, item) = if front {
                (g << 32 | (f + 1) << 16 | b, f)
            } else {
                (g << 32 | f << 16 | (b - 1), b - 1)
            };
            match self
                .range
                .compare_exchange_weak(cur, next, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return Some(item as usize),
                Err(now) => cur = now,
            }
        }
    }
}

pub struct Team {
    shared: Arc<Shared>,
    helper: Option<JoinHandle<()>>,
    generation: std::cell::Cell<u64>,
}

impl Team {
    /// A team when the machine has at least two hardware threads and the
    /// thread pool may use them (`RAYON_NUM_THREADS=1` turns both off).
    pub fn new() -> Option<Team> {
        if rayon::current_num_threads() < 2 {
            return None;
        }
        let shared = Arc::new(Shared {
            range: AtomicU64::new(0),
            done: AtomicUsize::new(0),
            job: [AtomicUsize::new(0), AtomicUsize::new(0)],
            stop: AtomicBool::new(false),
        });
        let s = shared.clone();
        let helper = std::thread::Builder::new()
            .name("forcing-team".into())
            .spawn(move || helper(&s))
            .ok()?;
        Some(Team {
            shared,
            helper: Some(helper),
            generation: std::cell::Cell::new(0),
        })
    }

    /// Runs `f(i)` for every `i in 0..n` on the two threads; returns when all are done.
    pub fn run(&self, n: usize, f: &(dyn Fn(usize) + Sync + '_)) {
        assert!(n < 1 << 16, "team jobs hold at most 65535 items");
        let s = &*self.shared;
        let gen = (self.generation.get() + 1) & 0xffff_ffff;
        self.generation.set(gen);
        // SAFETY: a `&dyn Fn` is two words. The helper dereferences it only
        // after claiming an item of this generation, and we return only once
        // every item is done, so the erased lifetime is never outlived.
        let raw: [usize; 2] =
            unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync + '_), [usize; 2]>(f) };
        s.job[0].store(raw[0], Ordering::Relaxed);
        s.job[1].store(raw[1], Ordering::Relaxed);
        s.done.store(0, Ordering::Relaxed);
        s.range.store(gen << 32 | n as u64, Ordering::Release);
        if let Some(h) = &self.helper {
            h.thread().unpark();
        }
        let mut mine = 0;
        while let Some(i) = s.claim(gen, true) {
            f(i);
            mine += 1;
        }
        s.done.fetch_add(mine, Ordering::AcqRel);
        while s.done.load(Ordering::Acquire) != n {
            std::hint::spin_loop();
        }
    }
}

fn helper(s: &Shared) {
    let mut seen = 0u64;
    loop {
        let start = Instant::now();
        let mut spins = 0u32;
        let gen = loop {
            let gen = s.range.load(Ordering::Acquire) >> 32;
            if gen != seen {
                break gen;
            }
            if s.stop.load(Ordering::Relaxed) {
                return;
            }
            spins = spins.wrapping_add(1);
            // Reading the clock costs more than a spin: look every 256.
            if !spins.is_multiple_of(256) || start.elapsed() < SPIN {
                std::hint::spin_loop();
            } else {
                std::thread::park_timeout(Duration::from_millis(10));
            }
        };
        seen = gen;
        let mut mine = 0;
        let mut f: Option<&Job> = None;
        while let Some(i) = s.claim(gen, false) {
            // SAFETY: the claim succeeded, so the caller of this generation
            // is still waiting and its closure is alive.
            let job = *f.get_or_insert_with(|| unsafe {
                std::mem::transmute::<[usize; 2], &Job>([
                    s.job[0].load(Ordering::Relaxed),
                    s.job[1].load(Ordering::Relaxed),
                ])
            });
            job(i);
            mine += 1;
        }
        if mine > 0 {
            s.done.fetch_add(mine, Ordering::AcqRel);
        }
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.helper.take() {
            h.thread().unpark();
            let _ = h.join();
        }
    }
}
