//! The batcher that runs the sessions' model steps off the async reactor ([`Engine`]), and the
//! warm-up of a freshly loaded model. (The models served are [`crate::library`]'s.)
//!
//! **Batching.** Sessions submit [`Step`]s to one bounded queue. Each of `inference_jobs`
//! lanes takes the oldest step, plus every other step already waiting (up to `max_batch`), and
//! runs them as one call per model on the CPU pool: magnetic steps in rounds (the k-th
//! magnetic input of every session in one batched call), then one batched core step. No step
//! ever waits for a batch to fill, so a lone session pays nothing; under load, steps that
//! would have queued behind each other share one call (tract runs a batch of 8 in much less
//! than 8 times one: see BENCHMARKS.md). Each step's inputs and state are checked before the
//! call, so one session's bad input cannot fail another's step.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use capsule_model::{Flow, MagneticInput, Model, State};
use capsule_service::CpuPool;
use tokio::sync::{Mutex, mpsc, oneshot};

use crate::error::FusionError;
use crate::metrics::FusionMetrics;
use crate::session::{Step, StepDone};

/// Runs one magnetic and one core step at every planned batch size, so that the first
/// sessions do not pay tract's first-call costs (measured: about 30 ms on the first keyframe
/// of a fresh model, 3 ms after), and so that a model that cannot step is refused before any
/// session gets it. Returns the time it took, or what failed: a step's error, or a state that
/// is not finite after it.
pub fn warm_up(model: &Model, batch_sizes: &[usize]) -> Result<std::time::Duration, String> {
    let started = Instant::now();
    let c = model.config();
    for &n in batch_sizes {
        let steps = (0..n)
            .map(|_| {
                Ok(Step {
                    model: model.clone(),
                    state: model.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).map_err(|e| e.to_string())?,
                    magnetic: if model.variant() == capsule_model::Variant::Fusion {
                        vec![MagneticInput {
                            position_m: [0.0, 0.0, 0.08],
                            axis: [0.0, 0.0, 1.0],
                            valid: true,
                            dt_s: 0.01,
                            camera_position_m: None,
                        }]
                    } else {
                        Vec::new()
                    },
                    flow: Some(vec![(c.bins / 2) as f32; c.flow_len()]),
                })
            })
            .collect::<Result<Vec<_>, String>>()?;
        for done in run_batch(steps) {
            if let Some(e) = done.error {
                return Err(format!("a step at batch size {n} failed: {e}"));
            }
            if !done.state.pose.iter().all(|v| v.is_finite()) {
                return Err(format!("a step at batch size {n} gave a pose that is not finite"));
            }
        }
    }
    Ok(started.elapsed())
}

/// Batch sizes to plan for: powers of two up to `max_batch`, and `max_batch` itself.
pub fn batch_sizes(max_batch: usize) -> Vec<usize> {
    let mut sizes: Vec<usize> =
        std::iter::successors(Some(1usize), |n| n.checked_mul(2)).take_while(|n| *n <= max_batch).collect();
    sizes.push(max_batch.max(1));
    sizes.sort_unstable();
    sizes.dedup();
    sizes
}

struct Job {
    step: Step,
    submitted: Instant,
    reply: oneshot::Sender<Result<StepDone, FusionError>>,
}

/// Runs sessions' steps, batched, on the CPU pool. Cheap to clone.
#[derive(Clone)]
pub struct Engine {
    tx: mpsc::Sender<Job>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine").finish_non_exhaustive()
    }
}

impl Engine {
    /// Starts `lanes` batcher tasks (on the current runtime) running at most `max_batch` steps
    /// per call; the queue holds `queue` steps (sessions beyond wait to submit).
    pub fn start(lanes: usize, max_batch: usize, queue: usize, metrics: FusionMetrics) -> Self {
        let (tx, rx) = mpsc::channel::<Job>(queue.max(1));
        let rx = Arc::new(Mutex::new(rx));
        let pool = CpuPool::new(lanes.max(1));
        for _ in 0..lanes.max(1) {
            let (rx, pool, metrics) = (rx.clone(), pool.clone(), metrics.clone());
            tokio::spawn(async move {
                loop {
                    let jobs = {
                        let mut rx = rx.lock().await;
                        let Some(first) = rx.recv().await else { return };
                        let mut jobs = vec![first];
                        while jobs.len() < max_batch.max(1) {
                            match rx.try_recv() {
                                Ok(j) => jobs.push(j),
                                Err(_) => break,
                            }
                        }
                        jobs
                    };
                    run_jobs(&pool, &metrics, jobs).await;
                }
            });
        }
        Self { tx }
    }

    /// Runs one session's step and returns it with its result.
    pub async fn run(&self, step: Step) -> Result<StepDone, FusionError> {
        let (reply, done) = oneshot::channel();
        self.tx.send(Job { step, submitted: Instant::now(), reply }).await.map_err(|_| FusionError::shutting_down())?;
        done.await.map_err(|_| FusionError::internal("the model batcher dropped a step".into()))?
    }
}

async fn run_jobs(pool: &CpuPool, metrics: &FusionMetrics, jobs: Vec<Job>) {
    let (replies, steps): (Vec<_>, Vec<_>) = jobs
        .into_iter()
        .map(|j| {
            metrics.inference_wait.record(j.submitted.elapsed());
            (j.reply, j.step)
        })
        .unzip();
    metrics.batches.inc();
    metrics.batched_steps.add(steps.len() as u64);
    match pool.run(move || run_batch(steps)).await {
        Ok(done) => {
            for (reply, d) in replies.into_iter().zip(done) {
                let _ = reply.send(Ok(d));
            }
        }
        Err(e) => {
            let e = FusionError::from(e);
            for reply in replies {
                let _ = reply.send(Err(e.clone()));
            }
        }
    }
}

/// Runs steps together: grouped by model, magnetic steps in rounds, then the core steps. Each
/// step's inputs and state are checked first, so a bad one fails alone and the others still
/// share their calls.
pub fn run_batch(steps: Vec<Step>) -> Vec<StepDone> {
    let started = Instant::now();
    let mut steps: Vec<(Step, Option<String>)> = steps.into_iter().map(|s| (s, None)).collect();
    // Grouped by version: two loaded copies of one version (a bundle reloaded after its files
    // changed) run the same graphs, since the version names the graphs' hash.
    let mut groups: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, (s, error)) in steps.iter_mut().enumerate() {
        *error = check(s).err();
        if error.is_none() {
            groups.entry(s.model.version().to_string()).or_default().push(i);
        }
    }
    for indices in groups.values() {
        if let Err(e) = run_group(&mut steps, indices) {
            tracing::warn!(error = %e, sessions = indices.len(), "a batched model call failed");
            for &i in indices {
                steps[i].1 = Some(e.clone());
            }
        }
    }
    let ran = started.elapsed();
    steps.into_iter().map(|(s, error)| StepDone { state: s.state, error, ran }).collect()
}

fn finite(values: &[f32]) -> bool {
    values.iter().all(|v| v.is_finite())
}

/// What the model checks before a call, per step, so one step cannot fail a batch.
fn check(step: &Step) -> Result<(), String> {
    let s = &step.state;
    if !(finite(&s.pose) && finite(&s.mag_h) && finite(&s.mag_c) && finite(&s.core_h) && finite(&s.core_c)) {
        return Err("the session's recurrent state is not finite".into());
    }
    for input in &step.magnetic {
        step.model.check_magnetic(input).map_err(|e| e.to_string())?;
    }
    if let Some(flow) = &step.flow {
        step.model.check_flow(Flow::PlanarF32(flow)).map_err(|e| e.to_string())?;
    }
    Ok(())
}

fn run_group(steps: &mut [(Step, Option<String>)], indices: &[usize]) -> Result<(), String> {
    let Some(&first) = indices.first() else { return Ok(()) };
    let model = steps[first].0.model.clone();
    let rounds = indices.iter().map(|&i| steps[i].0.magnetic.len()).max().unwrap_or(0);
    let mut selected: Vec<bool> = vec![false; steps.len()];
    for &i in indices {
        selected[i] = true;
    }
    for round in 0..rounds {
        let mut batch: Vec<(&mut State, MagneticInput)> = steps
            .iter_mut()
            .enumerate()
            .filter(|(i, (s, _))| selected[*i] && s.magnetic.len() > round)
            .map(|(_, (s, _))| {
                let input = s.magnetic[round];
                (&mut s.state, input)
            })
            .collect();
        model.step_magnetic(&mut batch).map_err(|e| e.to_string())?;
    }
    let mut batch: Vec<(&mut State, Flow<'_>)> = steps
        .iter_mut()
        .enumerate()
        .filter(|(i, _)| selected[*i])
        .filter_map(|(_, (s, _))| {
            let Step { state, flow, .. } = s;
            flow.as_deref().map(|f| (state, Flow::PlanarF32(f)))
        })
        .collect();
    if !batch.is_empty() {
        model.step_core(&mut batch).map_err(|e| e.to_string())?;
    }
    Ok(())
}
