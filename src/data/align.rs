//! Resamples an episode's modalities onto one clock.
//!
//! Ticks run at `rate_hz` from the episode's first message (over all
//! configured topics): tick `i` is `t0 + round(i · 1e9 / rate_hz)` ns, up to
//! the last message. At each tick every modality takes its latest message with
//! a stamp at or before the tick (zero-order hold); ticks before every
//! modality has a message are dropped. A gap is a stretch longer than the
//! tolerance with no new message of a modality inside the kept span: between
//! two consecutive messages, or from the last message to the last tick.

/// One modality's messages in an episode: stamps (ns) and `dim` features each.
#[derive(Clone, Debug, Default)]
pub struct Series {
    pub dim: usize,
    pub stamps: Vec<u64>,
    pub values: Vec<f32>,
}

impl Series {
    /// Orders messages by stamp; the sort is stable so messages with equal
    /// stamps keep their log order and the later one wins at a tick.
    pub fn sort(&mut self) {
        if self.stamps.windows(2).all(|w| w[0] <= w[1]) {
            return;
        }
        let mut order: Vec<usize> = (0..self.stamps.len()).collect();
        order.sort_by_key(|&i| self.stamps[i]);
        let d = self.dim;
        self.stamps = order.iter().map(|&i| self.stamps[i]).collect();
        self.values = order
            .iter()
            .flat_map(|&i| self.values[i * d..(i + 1) * d].iter().copied())
            .collect();
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Aligned {
    /// Kept tick times (ns).
    pub ticks: Vec<u64>,
    /// `[ticks, D]` with the modalities concatenated in order.
    pub data: Vec<f32>,
    /// Gaps per modality.
    pub gaps: Vec<usize>,
}

pub fn tick(t0: u64, i: u64, rate_hz: f64) -> u64 {
    t0.saturating_add((i as f64 * 1e9 / rate_hz).round() as u64)
}

/// About how many ticks `align` walks from the first stamp to the last (the
/// tick count before the leading ones are dropped), for a caller to refuse
/// an episode whose corrupt stamp would make it enormous.
pub fn span_ticks(series: &[Series], rate_hz: f64) -> f64 {
    let t0 = series.iter().filter_map(|s| s.stamps.first()).min();
    let end = series.iter().filter_map(|s| s.stamps.last()).max();
    match (t0, end) {
        (Some(&a), Some(&b)) => (b.saturating_sub(a) as f64 * rate_hz / 1e9).floor() + 1.0,
        _ => 0.0,
    }
}

/// Aligns sorted, non-empty series (see the module doc).
pub fn align(series: &[Series], rate_hz: f64, tolerance_ns: u64) -> Aligned {
    let d: usize = series.iter().map(|s| s.dim).sum();
    let t0 = series
        .iter()
        .filter_map(|s| s.stamps.first())
        .min()
        .copied()
        .unwrap_or(0);
    let end = series
        .iter()
        .filter_map(|s| s.stamps.last())
        .max()
        .copied()
        .unwrap_or(0);
    let start = series
        .iter()
        .filter_map(|s| s.stamps.first())
        .max()
        .copied()
        .unwrap_or(0);
    let mut out = Aligned {
        ticks: vec![],
        data: vec![],
        gaps: vec![0; series.len()],
    };
    if series.iter().any(|s| s.stamps.is_empty()) {
        return out;
    }
    // `next[m]`: the number of messages of m at or before the current tick.
    let mut next = vec![0usize; series.len()];
    // `tick` saturates, so the loop also stops by count near u64::MAX.
    let last = span_ticks(series, rate_hz) as u64;
    for i in 0..=last {
        let t = tick(t0, i, rate_hz);
        if t > end {
            break;
        }
        if t < start {
            continue;
        }
        for (s, n) in series.iter().zip(next.iter_mut()) {
            while *n < s.stamps.len() && s.stamps[*n] <= t {
                *n += 1;
            }
            let j = *n - 1;
            out.data
                .extend_from_slice(&s.values[j * s.dim..(j + 1) * s.dim]);
        }
        out.ticks.push(t);
    }
    debug_assert_eq!(out.data.len(), out.ticks.len() * d);
    if let (Some(&first), Some(&last)) = (out.ticks.first(), out.ticks.last()) {
        for (s, g) in series.iter().zip(out.gaps.iter_mut()) {
            *g = s
                .stamps
                .windows(2)
                .filter(|w| w[1] > first && w[1] - w[0] > tolerance_ns)
                .count();
            let tail = *s.stamps.last().expect("non-empty");
            if last > tail && last - tail > tolerance_ns {
                *g += 1;
            }
        }
    }
    out
}
