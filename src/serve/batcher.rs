//! The one engine and the task that feeds it: plans of clients that arrive
//! together (queued while the last batch ran) are sampled as one batch, so a
//! forward serves many clients. Each window keeps its own noise seed
//! (`sampler::sample_windows`), so a client's plan does not depend on whom it
//! was batched with.

use super::session::PlanJob;
use crate::backend::Engine;
use crate::level::Blocks;
use crate::sampler::SampleOptions;
use std::time::Instant;
use tokio::sync::{mpsc, oneshot};

/// A sampled window and how it was made.
pub struct Planned {
    /// `[T, D]`, normalised, as `History::accept_plan` takes it.
    pub sampled: Vec<f32>,
    /// Wall time of the batch's sampling.
    pub plan_ms: f64,
    /// Windows sampled in the same batch.
    pub batch: usize,
}

/// A plan request; the answer is the plan or a one-line error.
pub struct Job {
    pub plan: PlanJob,
    pub reply: oneshot::Sender<std::result::Result<Planned, String>>,
}

/// Runs until every sender is gone: takes the jobs queued now (at most
/// `max_batch`), skips those whose client left, and samples each group of
/// windows of one shape and sampler as one batch.
pub fn run(engine: &mut dyn Engine, jobs: &mut mpsc::Receiver<Job>, max_batch: usize) {
    while let Some(first) = jobs.blocking_recv() {
        let mut due = vec![first];
        while due.len() < max_batch.max(1) {
            match jobs.try_recv() {
                Ok(j) => due.push(j),
                Err(_) => break,
            }
        }
        due.retain(|j| !j.reply.is_closed());
        for group in groups(due) {
            sample_group(engine, group);
        }
    }
}

/// Jobs split by window length and sampler options (their seeds aside):
/// only windows of one shape and one sampler share a batch.
fn groups(jobs: Vec<Job>) -> Vec<Vec<Job>> {
    let mut out: Vec<Vec<Job>> = Vec::new();
    for j in jobs {
        let key = |j: &Job| {
            (
                j.plan.blocks.steps,
                SampleOptions {
                    seed: 0,
                    ..j.plan.opts.clone()
                },
            )
        };
        match out.iter_mut().find(|g| key(&g[0]) == key(&j)) {
            Some(g) => g.push(j),
            None => out.push(vec![j]),
        }
    }
    out
}

fn sample_group(engine: &mut dyn Engine, group: Vec<Job>) {
    let batch = group.len();
    let start = Instant::now();
    // A panic here would be a bug in the engine, not a client's doing; it
    // fails this batch's requests instead of the server.
    let result =
        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| plan_batch(engine, &group)));
    let plan_ms = start.elapsed().as_secs_f64() * 1e3;
    match result {
        Ok(Ok(out)) => {
            let w = out.len() / batch;
            for (j, sampled) in group.into_iter().zip(out.chunks_exact(w)) {
                let _ = j.reply.send(Ok(Planned {
                    sampled: sampled.to_vec(),
                    plan_ms,
                    batch,
                }));
            }
        }
        Ok(Err(e)) => {
            let msg = format!("planning failed: {e}");
            for j in group {
                let _ = j.reply.send(Err(msg.clone()));
            }
        }
        Err(_) => {
            for j in group {
                let _ = j
                    .reply
                    .send(Err("planning failed: the engine panicked".into()));
            }
        }
    }
}

/// One sample over the group's windows: alone through the engine's own
/// sampler (a GPU engine's stays on the device), batched through
/// `sample_windows` over its forward.
fn plan_batch(engine: &mut dyn Engine, group: &[Job]) -> crate::Result<Vec<f32>> {
    if let [one] = group {
        return engine.sample(&one.plan.x, &one.plan.blocks, None, &one.plan.opts);
    }
    let first = &group[0].plan.blocks;
    let mut blocks = Blocks {
        batch: group.len(),
        steps: first.steps,
        modalities: first.modalities,
        block: Vec::with_capacity(group.len() * first.block.len()),
        cond_level: Vec::with_capacity(group.len() * first.block.len()),
    };
    let mut x = Vec::with_capacity(group.len() * group[0].plan.x.len());
    let mut seeds = Vec::with_capacity(group.len());
    for j in group {
        blocks.block.extend_from_slice(&j.plan.blocks.block);
        blocks
            .cond_level
            .extend_from_slice(&j.plan.blocks.cond_level);
        x.extend_from_slice(&j.plan.x);
        seeds.push(j.plan.opts.seed);
    }
    crate::sampler::sample_windows(
        engine.as_forward(),
        &x,
        &blocks,
        &seeds,
        &group[0].plan.opts,
    )
}
