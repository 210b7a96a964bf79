//! A structure-aware mutation fuzzer for the parsers of outside bytes, run as
//! an ordinary test on the stable toolchain (`tests/fuzz.rs` has the targets).
//!
//! `fuzz(target, run)` replays the target's committed crash cases
//! (`tests/fixtures/fuzz/crashes/{name}-*`), then runs a fixed number of
//! mutated inputs made from the seed corpus (`tests/fixtures/fuzz/{name}/`):
//! bit flips, byte sets, interesting integers (0, all-ones, u32/u64 max,
//! small and large lengths) at random offsets and at the length fields the
//! target names, truncation, range overwrite/duplicate/delete, splices of two
//! corpus entries, and interesting numbers in place of the digits of text.
//! Each input runs on a worker thread under `catch_unwind`, with a time limit
//! and with its allocations counted (`Counting`, the test binary's global
//! allocator, per thread), and must end in `Ok` or `Err` within the limit and
//! peak below `2 · len + allowance` bytes. A failing input is saved under
//! `target/fuzz-crashes/` with its path printed, and fails the test.
//!
//! The input count is `inputs` unless `FORCING_FUZZ_INPUTS` is set; the seed
//! is fresh each run and printed, `FORCING_FUZZ_SEED` replays one.
//!
//! A new target: a seed folder, a `#[test]` that builds a `Target` and calls
//! `fuzz` with a closure that parses the bytes the way the program does.

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicPtr, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

// ---------------------------------------------------------------- memory

/// Counts the live bytes, their peak and the largest single allocation of
/// the thread that allocates (a fuzz input runs on one worker thread, so its
/// numbers are not mixed with other tests running beside it). An allocation
/// above `HARD_LIMIT` is refused after the input that asked for it has been
/// written to its crash file, so the abort that follows leaves it on disk.
pub struct Counting;

thread_local! {
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

/// No single allocation of a fuzz input may exceed this (none of the
/// targets' seeds needs a hundredth of it).
pub const HARD_LIMIT: usize = 1 << 30;

/// The input being run and where to save it if it aborts the process.
static CUR_PTR: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static CUR_LEN: AtomicUsize = AtomicUsize::new(0);
static CRASH_PATH: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());

fn on_alloc(size: usize) {
    let _ = LIVE.try_with(|l| {
        let now = l.get() + size;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
    let _ = LARGEST.try_with(|m| m.set(m.get().max(size)));
}

fn on_free(size: usize) {
    let _ = LIVE.try_with(|l| l.set(l.get().saturating_sub(size)));
}

/// Writes the current input to the crash path with raw system calls (no
/// allocation: this runs inside the allocator).
fn save_for_abort(size: usize) {
    let path = CRASH_PATH.load(Ordering::SeqCst);
    let ptr = CUR_PTR.load(Ordering::SeqCst);
    if path.is_null() || ptr.is_null() {
        return;
    }
    let len = CUR_LEN.load(Ordering::SeqCst);
    unsafe {
        let fd = libc::open(
            path as *const libc::c_char,
            libc::O_WRONLY | libc::O_CREAT | libc::O_TRUNC,
            0o644,
        );
        if fd >= 0 {
            libc::write(fd, ptr as *const libc::c_void, len);
            libc::close(fd);
        }
        let msg = b"fuzz: an input asked for an allocation above the hard limit; saved to ";
        libc::write(2, msg.as_ptr() as *const libc::c_void, msg.len());
        libc::write(
            2,
            path as *const libc::c_void,
            libc::strlen(path as *const libc::c_char),
        );
        libc::write(2, b"\n".as_ptr() as *const libc::c_void, 1);
    }
    let _ = size;
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if layout.size() > HARD_LIMIT {
            save_for_abort(layout.size());
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            on_alloc(layout.size());
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if layout.size() > HARD_LIMIT {
            save_for_abort(layout.size());
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            on_alloc(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        on_free(layout.size());
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > HARD_LIMIT {
            save_for_abort(new_size);
            return std::ptr::null_mut();
        }
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            // The old and the new block both exist for a moment in the
            // worst case (a moving realloc), so count the new one first.
            on_alloc(new_size);
            on_free(layout.size());
        }
        p
    }
}

/// Memory of one input, bytes above what the thread held before it.
#[derive(Clone, Copy, Debug, Default)]
pub struct Mem {
    pub peak: usize,
    pub largest: usize,
}

fn measure<T>(f: impl FnOnce() -> T) -> (T, Mem) {
    let base = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(base));
    LARGEST.with(|m| m.set(0));
    let out = f();
    let mem = Mem {
        peak: PEAK.with(|p| p.get()) - base,
        largest: LARGEST.with(|m| m.get()),
    };
    (out, mem)
}

// ---------------------------------------------------------------- random

/// SplitMix64: small, fast, and the whole run follows from one seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }

    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

// ---------------------------------------------------------------- mutation

/// An integer field of a seed the mutator aims at: offset and width in bytes
/// (little-endian unless `big`).
#[derive(Clone, Copy, Debug)]
pub struct Field {
    pub at: usize,
    pub width: usize,
    pub big: bool,
}

impl Field {
    pub fn le(at: usize, width: usize) -> Field {
        Field {
            at,
            width,
            big: false,
        }
    }
}

/// Values that break length checks: zero, one, off-by-one around powers of
/// two, all-ones of each width, and sizes just past the input.
fn interesting(rng: &mut Rng, len: usize) -> u64 {
    const FIXED: [u64; 16] = [
        0,
        1,
        2,
        7,
        8,
        0x7F,
        0x80,
        0xFF,
        0x100,
        0x7FFF,
        0xFFFF,
        0x7FFF_FFFF,
        0xFFFF_FFFF,
        0x1_0000_0000,
        0x7FFF_FFFF_FFFF_FFFF,
        u64::MAX,
    ];
    match rng.below(4) {
        0 | 1 => FIXED[rng.below(FIXED.len())],
        2 => (len as u64)
            .wrapping_add(rng.below(17) as u64)
            .wrapping_sub(8),
        _ => 1u64 << rng.below(64),
    }
}

fn put(buf: &mut [u8], f: Field, v: u64) {
    let bytes = if f.big {
        v.to_be_bytes()[8 - f.width..].to_vec()
    } else {
        v.to_le_bytes()[..f.width].to_vec()
    };
    if let Some(dst) = buf.get_mut(f.at..f.at + f.width) {
        dst.copy_from_slice(&bytes);
    }
}

const TEXT_NUMBERS: [&str; 12] = [
    "0",
    "-1",
    "1",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "99999999999999999999999",
    "1e308",
    "-1e308",
    "nan",
    "0.0000001",
    "65537",
];

/// One mutation of `buf` (`corpus` for splices and copied ranges).
fn mutate_once(rng: &mut Rng, buf: &mut Vec<u8>, corpus: &[Seed]) {
    let len = buf.len();
    let pick = rng.below(12);
    match pick {
        _ if len == 0 => buf.push(rng.next() as u8),
        0 => {
            let i = rng.below(len);
            buf[i] ^= 1 << rng.below(8);
        }
        1 => {
            let i = rng.below(len);
            buf[i] = rng.next() as u8;
        }
        2 | 3 => {
            let width = [1, 2, 4, 8][rng.below(4)];
            let v = interesting(rng, len);
            let at = rng.below(len);
            put(
                buf,
                Field {
                    at,
                    width: width.min(len - at),
                    big: rng.chance(4),
                },
                v,
            );
        }
        4 | 5 => {
            // A known length field of the seed this input came from, when it
            // still lines up (earlier mutations may have shifted it).
            let seed = &corpus[rng.below(corpus.len())];
            if seed.fields.is_empty() {
                let i = rng.below(len);
                buf[i] = buf[i].wrapping_add(1);
            } else {
                let f = seed.fields[rng.below(seed.fields.len())];
                let v = match rng.below(3) {
                    0 => interesting(rng, len),
                    // Nudge the real value: off-by-a-few errors.
                    _ => {
                        let mut cur = [0u8; 8];
                        if let Some(s) = buf.get(f.at..f.at + f.width) {
                            cur[..f.width].copy_from_slice(s);
                        }
                        u64::from_le_bytes(cur)
                            .wrapping_add(rng.below(9) as u64)
                            .wrapping_sub(4)
                    }
                };
                put(buf, f, v);
            }
        }
        6 => buf.truncate(rng.below(len)),
        7 => {
            // Overwrite a range with another range of this input or a seed.
            let src = &corpus[rng.below(corpus.len())].bytes;
            let n = 1 + rng.below(len.min(64));
            if src.len() >= n {
                let from = rng.below(src.len() - n + 1);
                let to = rng.below(len - n + 1);
                let piece = src[from..from + n].to_vec();
                buf[to..to + n].copy_from_slice(&piece);
            }
        }
        8 => {
            // Duplicate a range in place.
            let n = 1 + rng.below(len.min(256));
            let from = rng.below(len - n + 1);
            let piece = buf[from..from + n].to_vec();
            let at = rng.below(len + 1);
            buf.splice(at..at, piece);
        }
        9 => {
            let n = 1 + rng.below(len.min(256));
            let from = rng.below(len - n + 1);
            buf.drain(from..from + n);
        }
        10 => {
            // Splice: this input's head with another seed's tail.
            let other = &corpus[rng.below(corpus.len())].bytes;
            if !other.is_empty() {
                let cut = rng.below(len + 1);
                let from = rng.below(other.len());
                buf.truncate(cut);
                buf.extend_from_slice(&other[from..]);
            }
        }
        _ => {
            // Text: replace a run of digits with an interesting number.
            let starts: Vec<usize> = (0..len)
                .filter(|&i| buf[i].is_ascii_digit() && (i == 0 || !buf[i - 1].is_ascii_digit()))
                .collect();
            if starts.is_empty() {
                let i = rng.below(len);
                buf[i] ^= 0x20;
            } else {
                let s = starts[rng.below(starts.len())];
                let e = (s..len).find(|&i| !buf[i].is_ascii_digit()).unwrap_or(len);
                let num = TEXT_NUMBERS[rng.below(TEXT_NUMBERS.len())];
                buf.splice(s..e, num.bytes());
            }
        }
    }
}

/// A length-prefixed part of a seed (a safetensors header, an MCAP record
/// body): mutated on its own with its length field rewritten to match, so
/// the mutation reaches the parser of what is inside instead of stopping at
/// the outer length check.
#[derive(Clone, Copy, Debug)]
pub struct Region {
    pub len_field: Field,
    pub start: usize,
    pub end: usize,
}

/// 1 to 4 stacked mutations of a random seed; a third of the time the first
/// one edits a region of the seed and fixes up its length.
pub fn mutate(rng: &mut Rng, corpus: &[Seed]) -> Vec<u8> {
    let seed = &corpus[rng.below(corpus.len())];
    let mut buf = seed.bytes.clone();
    let mut n = 1 + rng.below(4);
    if !seed.regions.is_empty() && rng.chance(3) {
        let r = seed.regions[rng.below(seed.regions.len())];
        let mut body = buf[r.start..r.end].to_vec();
        for _ in 0..1 + rng.below(2) {
            mutate_once(rng, &mut body, corpus);
        }
        let fits = r.len_field.width >= 8 || (body.len() as u64) < 1u64 << (8 * r.len_field.width);
        if fits {
            buf.splice(r.start..r.end, body.iter().copied());
            put(&mut buf, r.len_field, body.len() as u64);
        }
        n = rng.below(2);
    }
    for _ in 0..n {
        mutate_once(rng, &mut buf, corpus);
    }
    buf
}

// ---------------------------------------------------------------- running

pub struct Seed {
    pub bytes: Vec<u8>,
    pub fields: Vec<Field>,
    pub regions: Vec<Region>,
}

pub struct Target<'a> {
    pub name: &'a str,
    /// Inputs in a plain test run (CI); `FORCING_FUZZ_INPUTS` overrides it.
    pub inputs: usize,
    /// Memory an input may use beyond `2 · len` bytes: the model or data the
    /// parser legitimately builds from a valid input (documented per target).
    pub allowance: usize,
    /// The length fields of a seed, for the mutator to aim at.
    pub fields: fn(&[u8]) -> Vec<Field>,
    /// The length-prefixed regions of a seed (`Region`).
    pub regions: fn(&[u8]) -> Vec<Region>,
}

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz")
}

fn read_dir_sorted(dir: &Path, prefix: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return vec![];
    };
    let mut paths: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(prefix) && !n.ends_with(".md"))
        })
        .collect();
    paths.sort();
    paths
        .into_iter()
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect()
}

/// What happened to one input.
enum Outcome {
    Ok,
    Refused(String),
    Panic(String),
}

/// A worker thread that runs inputs one at a time.
struct Worker {
    tx: mpsc::Sender<Vec<u8>>,
    rx: mpsc::Receiver<(Outcome, Mem)>,
}

impl Worker {
    fn start<E: std::fmt::Display>(
        name: &str,
        run: impl Fn(&[u8]) -> Result<(), E> + Send + 'static,
    ) -> Worker {
        let (tx, in_rx) = mpsc::channel::<Vec<u8>>();
        let (out_tx, rx) = mpsc::channel();
        std::thread::Builder::new()
            .name(format!("fuzz-{name}"))
            .spawn(move || {
                for input in in_rx {
                    CUR_PTR.store(input.as_ptr() as *mut u8, Ordering::SeqCst);
                    CUR_LEN.store(input.len(), Ordering::SeqCst);
                    let (res, mem) = measure(|| catch_unwind(AssertUnwindSafe(|| run(&input))));
                    CUR_PTR.store(std::ptr::null_mut(), Ordering::SeqCst);
                    let outcome = match res {
                        Ok(Ok(())) => Outcome::Ok,
                        Ok(Err(e)) => Outcome::Refused(e.to_string()),
                        Err(p) => Outcome::Panic(
                            p.downcast_ref::<String>()
                                .cloned()
                                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                                .unwrap_or_else(|| "non-string panic".into()),
                        ),
                    };
                    if out_tx.send((outcome, mem)).is_err() {
                        break;
                    }
                }
            })
            .unwrap();
        Worker { tx, rx }
    }
}

/// What a target's run found.
#[derive(Debug, Default)]
pub struct Report {
    pub inputs: usize,
    pub refused: usize,
    pub crashes: Vec<String>,
    pub peak: usize,
    pub peak_input_len: usize,
    pub largest: usize,
    pub seconds: f64,
}

fn crash_dir() -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-crashes");
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn hash(b: &[u8]) -> u64 {
    // FNV-1a: a stable name for a crash input.
    b.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &x| {
        (h ^ x as u64).wrapping_mul(0x100_0000_01b3)
    })
}

fn env_usize(key: &str) -> Option<usize> {
    std::env::var(key).ok().map(|v| {
        v.parse()
            .unwrap_or_else(|_| panic!("{key} must be a whole number, got '{v}'"))
    })
}

/// Replays the target's crash cases, then fuzzes it; panics (failing the
/// test) with the saved inputs' paths if any input crashed, hung or used
/// too much memory.
pub fn fuzz<E: std::fmt::Display>(
    t: &Target<'_>,
    run: impl Fn(&[u8]) -> Result<(), E> + Send + 'static,
) -> Report {
    let corpus: Vec<Seed> = read_dir_sorted(&root().join(t.name), "")
        .into_iter()
        .map(|(_, bytes)| Seed {
            fields: (t.fields)(&bytes),
            regions: (t.regions)(&bytes),
            bytes,
        })
        .collect();
    assert!(
        !corpus.is_empty(),
        "no seeds in {}",
        root().join(t.name).display()
    );
    let regressions = read_dir_sorted(&root().join("crashes"), &format!("{}-", t.name));
    let inputs = env_usize("FORCING_FUZZ_INPUTS").unwrap_or(t.inputs);
    let seed = env_usize("FORCING_FUZZ_SEED")
        .map(|s| s as u64)
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
                ^ hash(t.name.as_bytes())
        });
    let limit = Duration::from_secs_f64(
        std::env::var("FORCING_FUZZ_TIMEOUT_S")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(10.0),
    );
    // Where an input that aborts the process is left (NUL-terminated for
    // the allocator's raw `open`).
    let abort_path = crash_dir().join(format!("{}-abort-{seed}.bin", t.name));
    let c_path: &'static [u8] = Box::leak(
        format!("{}\0", abort_path.display())
            .into_bytes()
            .into_boxed_slice(),
    );
    CRASH_PATH.store(c_path.as_ptr() as *mut u8, Ordering::SeqCst);
    eprintln!(
        "fuzz {}: seed {seed} (FORCING_FUZZ_SEED={seed} replays it), {} seeds, {} regression cases, {inputs} inputs",
        t.name,
        corpus.len(),
        regressions.len()
    );

    let worker = Worker::start(t.name, run);
    let mut report = Report::default();
    let mut rng = Rng::new(seed);
    let start = Instant::now();
    let cases = regressions
        .into_iter()
        .map(|(p, b)| (Some(p), b))
        .chain(corpus.iter().map(|s| (None, s.bytes.clone())));
    let fresh = (0..inputs).map(|_| (None, mutate(&mut rng, &corpus)));
    for (from, input) in cases.chain(fresh) {
        let len = input.len();
        worker.tx.send(input.clone()).unwrap();
        let failure = match worker.rx.recv_timeout(limit) {
            Ok((outcome, mem)) => {
                report.inputs += 1;
                if mem.peak > report.peak {
                    report.peak = mem.peak;
                    report.peak_input_len = len;
                }
                report.largest = report.largest.max(mem.largest);
                let bound = 2 * len + t.allowance;
                match outcome {
                    Outcome::Panic(msg) => Some(("panic", format!("panicked: {msg}"))),
                    _ if mem.peak > bound => Some((
                        "memory",
                        format!(
                            "peak {} bytes above 2 × {len} + {} (largest allocation {})",
                            mem.peak, t.allowance, mem.largest
                        ),
                    )),
                    Outcome::Refused(_) => {
                        report.refused += 1;
                        None
                    }
                    Outcome::Ok => None,
                }
            }
            Err(_) => {
                // The worker is stuck with the target's closure, so the run
                // stops here (after saving the input); the thread is left.
                report.inputs += 1;
                Some(("hang", format!("ran longer than {limit:?}")))
            }
        };
        if let Some((kind, why)) = failure {
            let path = match &from {
                Some(p) => p.clone(),
                None => {
                    let p =
                        crash_dir().join(format!("{}-{kind}-{:016x}.bin", t.name, hash(&input)));
                    std::fs::write(&p, &input).unwrap();
                    p
                }
            };
            let line = format!("{}: {why}; input saved as {}", t.name, path.display());
            eprintln!("fuzz {line}");
            report.crashes.push(line);
            if kind == "hang" {
                break;
            }
        }
    }
    report.seconds = start.elapsed().as_secs_f64();
    println!(
        "fuzz {}: {} inputs, {} errors (refused), {} crashes, peak {} bytes (input of {} bytes), largest allocation {} bytes, {:.1} s",
        t.name,
        report.inputs,
        report.refused,
        report.crashes.len(),
        report.peak,
        report.peak_input_len,
        report.largest,
        report.seconds
    );
    assert!(
        report.crashes.is_empty(),
        "{} inputs of {} failed (copy them to tests/fixtures/fuzz/crashes/ once fixed):\n{}",
        report.crashes.len(),
        t.name,
        report.crashes.join("\n")
    );
    report
}
