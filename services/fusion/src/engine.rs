//! The model side: the bundles this replica serves ([`Models`]) and the batcher that runs the
//! sessions' steps off the async reactor ([`Engine`]).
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
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use capsule_model::{Flow, MagneticInput, Model, RuntimeOptions, State};
use capsule_service::CpuPool;
use tokio::sync::{Mutex, mpsc, oneshot};

use crate::error::FusionError;
use crate::filter::{CLASSICAL_VO, EKF_SUFFIX, Estimator, MAGNETIC_KALMAN, ekf_version};
use crate::metrics::FusionMetrics;
use crate::session::{Step, StepDone};

/// The model bundles this replica serves, by version, and the built-in `magnetic-kalman`
/// filter (always served).
#[derive(Debug, Clone)]
pub struct Models {
    by_version: BTreeMap<String, Model>,
    default: String,
    /// The newest fusion bundle, else the newest DVO bundle: what a session naming no model
    /// gets when the default is the filter and the session has no magnetic stream.
    newest_network: Option<String>,
}

/// Runs one magnetic and one core step at every planned batch size, so that the first
/// sessions do not pay tract's first-call costs (measured: about 30 ms on the first keyframe
/// of a fresh model, 3 ms after). Errors are ignored: a model that cannot step fails its
/// sessions' steps with a message later, as it would have. Returns the time it took.
pub fn warm_up(model: &Model, batch_sizes: &[usize]) -> std::time::Duration {
    let started = Instant::now();
    let c = model.config();
    for &n in batch_sizes {
        let steps = (0..n)
            .filter_map(|_| {
                Some(Step {
                    model: model.clone(),
                    state: model.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).ok()?,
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
            .collect();
        run_batch(steps);
    }
    started.elapsed()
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

impl Models {
    /// Loads every valid bundle of the registry directory `dir` (`capsule_model::Registry`: one
    /// directory per version, hidden and invalid ones skipped, the latter with a warning). No
    /// valid bundle at all is a warning: the replica then serves `magnetic-kalman` only. The
    /// default is the newest fusion bundle (by creation time), else the newest DVO bundle, else
    /// `magnetic-kalman`. An unreadable directory is an error.
    pub fn load(dir: &Path, max_batch: usize) -> Result<Self, String> {
        let registry = capsule_model::Registry::open(dir).map_err(|e| {
            format!(
                "cannot read the model registry {}: {e} (set --models-dir to a directory of bundles)",
                dir.display()
            )
        })?;
        let mut failures = Vec::new();
        for bad in registry.invalid() {
            tracing::warn!(bundle = %bad.dir.display(), error = %bad.error, "model bundle skipped");
            failures.push(bad.error.to_string());
        }
        let options = RuntimeOptions { batch_sizes: batch_sizes(max_batch) };
        let mut models = Vec::new();
        for entry in registry.bundles() {
            match registry.load(entry.version(), &options) {
                Ok(model) => {
                    let warm = warm_up(&model, &options.batch_sizes);
                    tracing::info!(
                        version = model.version(),
                        variant = %model.variant(),
                        warm_up_ms = warm.as_secs_f64() * 1e3,
                        "model loaded"
                    );
                    if model.manifest().training.preprocess.is_none() {
                        tracing::warn!(
                            version = model.version(),
                            "the bundle records no preprocessing (training.preprocess): its sessions get the \
                             preprocessing service's defaults beyond input size, bins and keyframe threshold; \
                             start that service with the settings the model was trained with"
                        );
                    }
                    models.push(model);
                }
                Err(e) => {
                    tracing::warn!(bundle = %entry.dir.display(), error = %e, "model bundle skipped");
                    failures.push(e.to_string());
                }
            }
        }
        if models.is_empty() {
            tracing::warn!(
                dir = %dir.display(),
                failures = %failures.join("; "),
                "no loadable model bundle: serving the built-in {MAGNETIC_KALMAN} and {CLASSICAL_VO} filters only"
            );
        }
        Self::from_models(models)
    }

    /// A set of already loaded models (for tests and embedding); the default is chosen as in
    /// [`Models::load`].
    pub fn from_models(models: Vec<Model>) -> Result<Self, String> {
        let newest = |variant: capsule_model::Variant| {
            models
                .iter()
                .filter(|m| m.variant() == variant)
                .max_by_key(|m| (m.manifest().created_unix_ns, m.version().to_string()))
                .map(|m| m.version().to_string())
        };
        let newest_network = newest(capsule_model::Variant::Fusion)
            .or_else(|| newest(capsule_model::Variant::Dvo))
            .filter(|v| v != MAGNETIC_KALMAN);
        let default = newest_network.clone().unwrap_or_else(|| MAGNETIC_KALMAN.to_string());
        let by_version: BTreeMap<String, Model> = models
            .into_iter()
            .filter(|m| {
                let builtin = m.version() == MAGNETIC_KALMAN || m.version() == CLASSICAL_VO;
                if builtin {
                    tracing::warn!("model bundle {} skipped: the name is a built-in filter's", m.version());
                }
                !builtin
            })
            .map(|m| (m.version().to_string(), m))
            .collect();
        Ok(Self { by_version, default, newest_network })
    }

    /// The same models with `version` as the default: a loaded bundle, `magnetic-kalman`, or
    /// `newest` (or empty) to keep the default chosen by [`Models::load`] (the newest fusion
    /// bundle, else DVO, else `magnetic-kalman`).
    /// `newest+ekf` is the EKF over the newest network bundle (`magnetic-kalman` when there is
    /// none, with a warning).
    pub fn with_default(mut self, version: &str) -> Result<Self, String> {
        if version.is_empty() || version == crate::config::NEWEST_MODEL {
            return Ok(self);
        }
        if version == crate::config::NEWEST_EKF_MODEL {
            self.default = match &self.newest_network {
                Some(network) => ekf_version(network),
                None => {
                    tracing::warn!(
                        "default model {version}: no network bundle is loaded; the default is {MAGNETIC_KALMAN}"
                    );
                    MAGNETIC_KALMAN.to_string()
                }
            };
            return Ok(self);
        }
        if self.get(version).is_err() {
            return Err(format!(
                "the default model {version:?} (--default-model) is not served; this replica serves {} (or pass \
                 {:?} for the newest network bundle, {:?} for the EKF over it)",
                self.versions().join(", "),
                crate::config::NEWEST_MODEL,
                crate::config::NEWEST_EKF_MODEL,
            ));
        }
        self.default = version.to_string();
        Ok(self)
    }

    /// What a session naming no model runs: the default, except that a session without a
    /// magnetic stream (`has_magnetics` false) gets the newest network bundle when the default
    /// is a filter (which would have no fits to filter): for `<bundle>+ekf`, that bundle.
    pub fn default_for(&self, has_magnetics: bool) -> Result<Estimator, String> {
        if has_magnetics {
            return self.get("");
        }
        match (self.default.strip_suffix(EKF_SUFFIX), &self.newest_network) {
            (Some(bundle), _) => self.get(bundle),
            (None, Some(network)) if self.default == MAGNETIC_KALMAN || self.default == CLASSICAL_VO => {
                self.get(network)
            }
            _ => self.get(""),
        }
    }

    /// What a session asking for `version` runs (the default for an empty version).
    pub fn get(&self, version: &str) -> Result<Estimator, String> {
        let version = if version.is_empty() { self.default.as_str() } else { version };
        if version == MAGNETIC_KALMAN {
            return Ok(Estimator::MagneticKalman);
        }
        if version == CLASSICAL_VO {
            return Ok(Estimator::ClassicalVo);
        }
        if let Some(model) = version.strip_suffix(EKF_SUFFIX).and_then(|bundle| self.by_version.get(bundle)) {
            return Ok(Estimator::OdometryEkf { model: model.clone(), version: version.to_string() });
        }
        self.by_version.get(version).cloned().map(Estimator::Network).ok_or_else(|| {
            format!(
                "unknown model version {version:?}; this replica serves {} (leave model_version empty for the default, {})",
                self.versions().join(", "),
                self.default
            )
        })
    }

    /// Every version, sorted: the bundles, the EKF over each (`<bundle>+ekf`) and
    /// `magnetic-kalman`.
    pub fn versions(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .by_version
            .keys()
            .flat_map(|b| [b.clone(), ekf_version(b)])
            .chain([MAGNETIC_KALMAN.to_string(), CLASSICAL_VO.to_string()])
            .collect();
        v.sort();
        v
    }

    /// The newest fusion bundle, else the newest DVO bundle, if any is loaded.
    pub fn newest_network(&self) -> Option<&Model> {
        self.by_version.get(self.newest_network.as_deref()?)
    }

    /// The loaded network bundle of `version`, if any.
    pub fn network(&self, version: &str) -> Option<&Model> {
        self.by_version.get(version)
    }

    /// The default version.
    pub fn default_version(&self) -> &str {
        &self.default
    }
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
