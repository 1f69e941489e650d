//! Hot model swap: the models served, kept in step with the registry directory.
//!
//! [`LiveModels`] holds the [`Models`] new sessions get (an `Arc` swapped whole) and the
//! [`Scanner`] that keeps them in step with `--models-dir`: every `--models-poll-ms` (and on
//! `Fusion.ReloadModels`) it lists the bundle directories and compares each one's files (name,
//! size, modification time) with the previous scan.
//!
//! - **Only complete bundles are loaded.** The trainer publishes atomically (a hidden `.tmp-*`
//!   directory renamed into place, `capsule_model::write_bundle`), so its bundles are complete
//!   when they appear. A copy is complete once `manifest.json` reads and every file it lists
//!   has its size; until then, while its files keep changing, the directory is *pending* (not
//!   logged as an error). A directory incomplete and unchanged over two scans (a copy that
//!   stopped half way, a corrupt manifest) is refused. Loading verifies every file's sha256
//!   (`Bundle::open`), so a bundle whose bytes are wrong is refused, never served.
//! - **A refused bundle** (incomplete, corrupt, failing to load or to warm up) is logged once
//!   with the reason, counted (`fusion_model_loads_total{outcome="failed"}`), and retried only
//!   when its files change.
//! - **New sessions get the new set**: the default is derived again from `--default-model`
//!   after each change (`newest`, `newest+ekf`: the newest bundle now; a fixed bundle, a
//!   built-in filter: unchanged). A fixed default bundle is kept served even if its directory
//!   goes (with a warning), so a session naming no model is never refused for it.
//! - **Running sessions keep their model**: a session holds its own `Model` (an `Arc`) from its
//!   start to its end; a bundle that is removed, changed or evicted is only no longer offered to
//!   new sessions, and its memory is freed when the last session on it ends.
//! - **Memory is bounded**: at most `--max-models` bundles are loaded (the newest by creation
//!   time, plus a fixed default), older valid ones stand by unloaded, ready should a newer one
//!   go. Resident models are therefore at most `max_models + 1` plus those still held by
//!   running sessions (at most one per session, `--max-sessions`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::{Duration, SystemTime};

use capsule_model::{Bundle, MANIFEST_FILE, Manifest, Model, RuntimeOptions};

use crate::config::{NEWEST_EKF_MODEL, NEWEST_MODEL};
use crate::engine::{batch_sizes, warm_up};
use crate::filter::{CLASSICAL_VO, EKF_SUFFIX, Estimator, MAGNETIC_KALMAN, ekf_version};
use crate::metrics::FusionMetrics;

/// A bundle directory's files as a scan saw them: name, size and modification time of each.
type Fingerprint = Vec<(String, u64, Option<SystemTime>)>;

fn fingerprint(dir: &Path) -> Fingerprint {
    let mut files: Fingerprint = match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .flatten()
            .map(|e| {
                // Follows symbolic links (a mounted volume may link its files).
                let meta = std::fs::metadata(e.path()).ok();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    meta.as_ref().map_or(0, |m| m.len()),
                    meta.and_then(|m| m.modified().ok()),
                )
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    files.sort();
    files
}

/// The manifest of a complete bundle: it reads and checks, and every file it lists has the
/// listed size (cheap; the hashes are checked when the bundle loads). Otherwise what is
/// missing or wrong.
fn complete(dir: &Path) -> Result<Manifest, String> {
    let manifest = Manifest::read(dir).map_err(|e| e.to_string())?;
    manifest.check(&dir.join(MANIFEST_FILE)).map_err(|e| e.to_string())?;
    for (name, entry) in &manifest.files {
        let path = dir.join(name);
        match std::fs::metadata(&path) {
            Ok(m) if m.len() == entry.bytes => {}
            Ok(m) => {
                return Err(format!("{}: {} bytes, the manifest says {}", path.display(), m.len(), entry.bytes));
            }
            Err(e) => return Err(format!("{}: {e}", path.display())),
        }
    }
    Ok(manifest)
}

/// The bundle in `dir` verified, its plans built and warmed up (a step at every planned batch
/// size must run and give a finite state).
/// A panic while building the plans or stepping (a graph tract trips on) refuses the bundle.
fn load(dir: &Path, options: &RuntimeOptions) -> Result<Model, String> {
    let built = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let bundle = Bundle::open(dir).map_err(|e| e.to_string())?;
        let model = Model::from_bundle(bundle, options).map_err(|e| e.to_string())?;
        let warm = warm_up(&model, &options.batch_sizes).map_err(|e| format!("warm-up: {e}"))?;
        Ok::<_, String>((model, warm))
    }));
    let (model, warm) = built.map_err(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        format!("loading panicked: {what}")
    })??;
    tracing::info!(
        version = model.version(),
        variant = %model.variant(),
        bundle = %dir.display(),
        warm_up_ms = warm.as_secs_f64() * 1e3,
        "model loaded"
    );
    if model.manifest().training.preprocess.is_none() {
        tracing::warn!(
            version = model.version(),
            "the bundle records no preprocessing (training.preprocess): its sessions get the preprocessing \
             service's defaults beyond input size, bins and keyframe threshold; start that service with the \
             settings the model was trained with"
        );
    }
    Ok(model)
}

/// What became of one bundle directory.
#[derive(Debug, Clone)]
enum DirState {
    /// Incomplete and still changing: looked at again next scan.
    Pending(String),
    /// Served.
    Loaded(Model),
    /// Complete, not loaded (beyond `max_models`, or a second directory of a served version):
    /// considered again every scan.
    Standby(Box<Manifest>, String),
    /// Refused; retried when its files change.
    Failed(String),
}

#[derive(Debug, Clone)]
struct Known {
    fingerprint: Fingerprint,
    state: DirState,
}

/// What one scan did, and what is not served.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ScanReport {
    /// Versions loaded by this scan.
    pub loaded: Vec<String>,
    /// Versions no longer offered to new sessions, with why.
    pub unloaded: Vec<(String, String)>,
    /// Bundle directories refused (name in the registry, reason).
    pub failed: Vec<(String, String)>,
    /// How many of them this scan refused (logged and counted then; the others are unchanged
    /// since they were refused).
    pub newly_failed: usize,
    /// Valid bundles not loaded, with why.
    pub standby: Vec<(String, String)>,
    /// Directories still being written, with what is missing.
    pub pending: Vec<(String, String)>,
}

impl ScanReport {
    /// Whether the set of models served may have changed.
    fn changed(&self) -> bool {
        !self.loaded.is_empty() || !self.unloaded.is_empty()
    }
}

/// The registry directory's bundles as last scanned. Scans are blocking (file reads, tract's
/// plan building, the warm-up): run them on the blocking pool.
#[derive(Debug)]
pub struct Scanner {
    dir: PathBuf,
    options: RuntimeOptions,
    max_models: usize,
    known: BTreeMap<PathBuf, Known>,
    /// Models handed over already loaded (`serve_with_models`): used instead of loading a
    /// directory of the same version, and served for the replica's life.
    given: BTreeMap<String, Model>,
    /// The bundle a fixed `--default-model` names, and its model once loaded: always served.
    pinned: Option<String>,
    pinned_model: Option<Model>,
}

/// The bundle version a `--default-model` value fixes, if it names one.
fn pinned_bundle(default_model: &str) -> Option<String> {
    let builtin = [NEWEST_MODEL, NEWEST_EKF_MODEL, MAGNETIC_KALMAN, CLASSICAL_VO];
    if default_model.is_empty() || builtin.contains(&default_model) {
        return None;
    }
    Some(default_model.strip_suffix(EKF_SUFFIX).unwrap_or(default_model).to_string())
}

fn name_in(dir: &Path) -> String {
    dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned())
}

impl Scanner {
    /// A scanner of `dir` planning models for batches up to `max_batch`, loading at most
    /// `max_models` bundles; `default_model` (`--default-model`) names a bundle to keep, if it
    /// names one. Nothing is read until the first [`Scanner::scan`].
    pub fn new(dir: &Path, max_batch: usize, max_models: usize, default_model: &str) -> Self {
        Self {
            dir: dir.to_path_buf(),
            options: RuntimeOptions { batch_sizes: batch_sizes(max_batch) },
            max_models: max_models.max(1),
            known: BTreeMap::new(),
            given: BTreeMap::new(),
            pinned: pinned_bundle(default_model),
            pinned_model: None,
        }
    }

    /// The same, serving `models` (already loaded) for the replica's life; a directory of the
    /// same version is taken to be theirs and not loaded again.
    pub fn with_given(mut self, models: impl IntoIterator<Item = Model>) -> Self {
        self.given = models.into_iter().map(|m| (m.version().to_string(), m)).collect();
        self
    }

    /// The registry directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Every model to serve now: the loaded bundles, the given ones, the fixed default's.
    pub fn models(&self) -> Vec<Model> {
        let mut out: BTreeMap<String, Model> = self.given.clone();
        for k in self.known.values() {
            if let DirState::Loaded(m) = &k.state {
                out.insert(m.version().to_string(), m.clone());
            }
        }
        if let Some(m) = &self.pinned_model {
            out.entry(m.version().to_string()).or_insert_with(|| m.clone());
        }
        out.into_values().collect()
    }

    /// Lists the registry and brings the loaded set in step with it. With `settle` (the
    /// periodic scan) a directory incomplete and changed since the previous scan is left
    /// pending; without (the start, `ReloadModels`), it is refused at once. Fails only when
    /// the directory cannot be listed (nothing changes then).
    pub fn scan(&mut self, settle: bool) -> Result<ScanReport, String> {
        let listing = self.list()?;
        let mut report = ScanReport::default();
        // Removed directories.
        let gone: Vec<PathBuf> = self.known.keys().filter(|p| !listing.contains(*p)).cloned().collect();
        for path in gone {
            if let Some(Known { state: DirState::Loaded(m), .. }) = self.known.remove(&path) {
                report.unloaded.push((m.version().to_string(), format!("{} was removed", path.display())));
            }
        }
        // New and changed directories, and pending ones now complete.
        for path in &listing {
            let fp = fingerprint(path);
            let previous = self.known.get(path);
            let unchanged = previous.is_some_and(|k| k.fingerprint == fp);
            if unchanged && !matches!(previous.map(|k| &k.state), Some(DirState::Pending(_))) {
                continue;
            }
            if let Some(Known { state: DirState::Loaded(m), .. }) = previous
                && !unchanged
            {
                report.unloaded.push((m.version().to_string(), format!("the files of {} changed", path.display())));
            }
            let state = match complete(path) {
                // Loaded or left standing by in `select`.
                Ok(manifest) => DirState::Standby(Box::new(manifest), String::new()),
                // Still being written: the next scan looks again.
                Err(reason) if settle && !unchanged => DirState::Pending(reason),
                Err(reason) => {
                    report.newly_failed += 1;
                    tracing::warn!(bundle = %path.display(), error = %reason, "model bundle refused (incomplete or invalid); retried when its files change");
                    DirState::Failed(reason)
                }
            };
            self.known.insert(path.clone(), Known { fingerprint: fp, state });
        }
        self.select(&mut report);
        for (path, k) in &self.known {
            match &k.state {
                DirState::Pending(r) => report.pending.push((name_in(path), r.clone())),
                DirState::Failed(r) => report.failed.push((name_in(path), r.clone())),
                DirState::Standby(_, r) => report.standby.push((name_in(path), r.clone())),
                DirState::Loaded(_) => {}
            }
        }
        // Given models are served whatever became of their directories.
        report.unloaded.retain(|(v, _)| !self.given.contains_key(v));
        // So is the fixed default's.
        if let Some(pinned) = &self.pinned
            && self.pinned_model.is_some()
            && report.unloaded.iter().any(|(v, _)| v == pinned)
        {
            report.unloaded.retain(|(v, _)| v != pinned);
            if !self.known.values().any(|k| matches!(&k.state, DirState::Loaded(m) if m.version() == pinned)) {
                tracing::warn!(
                    version = %pinned,
                    "the fixed default model's bundle left the registry: it stays served to new sessions \
                     (--default-model)"
                );
            }
        }
        for (version, why) in &report.unloaded {
            tracing::info!(version = %version, reason = %why, "model no longer offered to new sessions (running sessions keep it)");
        }
        Ok(report)
    }

    /// The bundle directories of the registry (hidden entries, `.tmp-*` from a publish in
    /// progress, and plain files skipped), sorted.
    fn list(&self) -> Result<BTreeSet<PathBuf>, String> {
        let read = std::fs::read_dir(&self.dir).map_err(|e| {
            format!(
                "cannot read the model registry {}: {e} (set --models-dir to a directory of bundles)",
                self.dir.display()
            )
        })?;
        let mut paths = BTreeSet::new();
        for entry in read {
            let entry = entry.map_err(|e| format!("cannot read the model registry {}: {e}", self.dir.display()))?;
            if entry.file_name().to_string_lossy().starts_with('.') {
                continue;
            }
            let path = entry.path();
            if path.is_dir() {
                paths.insert(path);
            }
        }
        Ok(paths)
    }

    /// Decides which complete bundles are loaded: the `max_models` newest (and the fixed
    /// default), one directory per version; loads the new ones among them, evicts the others.
    fn select(&mut self, report: &mut ScanReport) {
        let mut pool: Vec<(PathBuf, u64, String)> = self
            .known
            .iter()
            .filter_map(|(path, k)| match &k.state {
                DirState::Loaded(m) => Some((path.clone(), m.manifest().created_unix_ns, m.version().to_string())),
                DirState::Standby(manifest, _) => {
                    Some((path.clone(), manifest.created_unix_ns, manifest.version.clone()))
                }
                _ => None,
            })
            .collect();
        // Newest first; a version keeps the directory it is loaded from (then the first by name).
        pool.sort_by(|a, b| {
            let loaded = |p: &PathBuf| matches!(self.known.get(p).map(|k| &k.state), Some(DirState::Loaded(_)));
            b.1.cmp(&a.1)
                .then_with(|| a.2.cmp(&b.2))
                .then_with(|| loaded(&b.0).cmp(&loaded(&a.0)))
                .then_with(|| a.0.cmp(&b.0))
        });
        let mut served: BTreeMap<String, PathBuf> = BTreeMap::new();
        for (path, _, version) in pool {
            let Some(known) = self.known.get_mut(&path) else { continue };
            let pinned = self.pinned.as_deref() == Some(version.as_str());
            let next = if let Some(other) = served.get(&version) {
                Some(format!("a second copy of version {version}, served from {}", other.display()))
            } else if served.len() >= self.max_models && !pinned {
                Some(format!("beyond --max-models: the {} newest bundles are served", self.max_models))
            } else {
                None
            };
            match (next, &known.state) {
                (Some(why), DirState::Loaded(m)) => {
                    report.unloaded.push((version.clone(), why.clone()));
                    let manifest = Box::new(m.manifest().clone());
                    known.state = DirState::Standby(manifest, why);
                }
                (Some(why), DirState::Standby(manifest, _)) => {
                    known.state = DirState::Standby(manifest.clone(), why);
                }
                (None, DirState::Loaded(m)) => {
                    if pinned {
                        self.pinned_model = Some(m.clone());
                    }
                    served.insert(version, path);
                }
                (None, DirState::Standby(manifest, _)) => {
                    let given = self.given.get(&version).filter(|m| m.manifest() == manifest.as_ref()).cloned();
                    let loaded = match given {
                        Some(m) => Ok(m),
                        None => load(&path, &self.options),
                    };
                    match loaded {
                        Ok(m) => {
                            if pinned {
                                self.pinned_model = Some(m.clone());
                            }
                            report.loaded.push(version.clone());
                            known.state = DirState::Loaded(m);
                            served.insert(version, path);
                        }
                        Err(reason) => {
                            report.newly_failed += 1;
                            tracing::warn!(bundle = %path.display(), error = %reason, "model bundle refused; retried when its files change");
                            known.state = DirState::Failed(reason);
                        }
                    }
                }
                (_, DirState::Pending(_) | DirState::Failed(_)) => {}
            }
        }
    }
}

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

impl Models {
    /// Loads every valid bundle of the registry directory `dir` (one directory per version,
    /// hidden ones skipped, incomplete or invalid ones and those that fail to load or to warm
    /// up skipped with a warning): one forced scan of a [`Scanner`] without a limit. No valid
    /// bundle at all is a warning: the replica then serves the built-in filters only. The
    /// default is the newest fusion bundle (by creation time), else the newest DVO bundle, else
    /// `magnetic-kalman`. An unreadable directory is an error.
    pub fn load(dir: &Path, max_batch: usize) -> Result<Self, String> {
        let mut scanner = Scanner::new(dir, max_batch, usize::MAX, "");
        let report = scanner.scan(false)?;
        let models = scanner.models();
        warn_if_empty(dir, &models, &report);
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

    /// The network bundles loaded.
    pub fn bundles(&self) -> impl Iterator<Item = &Model> {
        self.by_version.values()
    }

    /// How many network bundles are loaded.
    pub fn bundle_count(&self) -> usize {
        self.by_version.len()
    }
}

/// The warning of a registry without a loadable bundle.
pub(crate) fn warn_if_empty(dir: &Path, models: &[Model], report: &ScanReport) {
    if models.is_empty() {
        let failures: Vec<String> = report.failed.iter().map(|(b, r)| format!("{b}: {r}")).collect();
        tracing::warn!(
            dir = %dir.display(),
            failures = %failures.join("; "),
            "no loadable model bundle: serving the built-in {MAGNETIC_KALMAN} and {CLASSICAL_VO} filters only"
        );
    }
}

/// What `Fusion.ReloadModels` answers.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReloadOutcome {
    pub report: ScanReport,
    pub versions: Vec<String>,
    pub default_version: String,
}

struct Live {
    current: RwLock<Arc<Models>>,
    scanner: Arc<tokio::sync::Mutex<Scanner>>,
    default_model: String,
    metrics: FusionMetrics,
}

/// The models new sessions get, swapped whole when the registry changes. Cheap to clone.
#[derive(Clone)]
pub struct LiveModels {
    live: Arc<Live>,
}

impl std::fmt::Debug for LiveModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveModels").field("versions", &self.current().versions()).finish_non_exhaustive()
    }
}

impl LiveModels {
    /// Serves `models` (the default already applied, from `scanner`'s first scan or given)
    /// and keeps them in step with `scanner`'s directory; `default_model` is the
    /// `--default-model` applied after each change.
    pub fn new(models: Models, scanner: Scanner, default_model: &str, metrics: FusionMetrics) -> Self {
        metrics.models_served.set(models.bundle_count() as i64);
        Self {
            live: Arc::new(Live {
                current: RwLock::new(Arc::new(models)),
                scanner: Arc::new(tokio::sync::Mutex::new(scanner)),
                default_model: default_model.to_string(),
                metrics,
            }),
        }
    }

    /// The models in force now (a session keeps what it got from them to its end).
    pub fn current(&self) -> Arc<Models> {
        match self.live.current.read() {
            Ok(g) => g.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    fn set(&self, models: Models) {
        let models = Arc::new(models);
        match self.live.current.write() {
            Ok(mut g) => *g = models,
            Err(poisoned) => *poisoned.into_inner() = models,
        }
    }

    /// Scans the registry now (one scan at a time; a caller arriving during a scan waits for
    /// it, then scans again) and swaps in the new set if it changed.
    pub async fn rescan(&self, settle: bool) -> Result<ReloadOutcome, String> {
        let mut scanner = self.live.scanner.clone().lock_owned().await;
        let (scanner, result) = tokio::task::spawn_blocking(move || {
            let result = scanner.scan(settle).map(|report| (scanner.models(), report));
            (scanner, result)
        })
        .await
        .map_err(|e| format!("the model scan failed: {e}"))?;
        let (models, report) = result?;
        let metrics = &self.live.metrics;
        metrics.model_loads_loaded.add(report.loaded.len() as u64);
        metrics.model_loads_failed.add(report.newly_failed as u64);
        drop(scanner);
        if report.changed() {
            match Models::from_models(models).and_then(|m| m.with_default(&self.live.default_model)) {
                Ok(models) => {
                    tracing::info!(
                        versions = %models.versions().join(", "),
                        default = models.default_version(),
                        "models swapped: new sessions get this set"
                    );
                    metrics.models_served.set(models.bundle_count() as i64);
                    self.set(models);
                }
                Err(e) => tracing::error!(error = %e, "the new model set was not swapped in; the previous one stays"),
            }
        }
        let current = self.current();
        Ok(ReloadOutcome {
            report,
            versions: current.versions(),
            default_version: current.default_version().to_string(),
        })
    }

    /// Rescans every `interval` until `stop` resolves (the periodic scan; its failures are
    /// logged, the set in force stays).
    pub async fn watch(self, interval: Duration, stop: impl std::future::Future<Output = ()>) {
        let mut ticks = tokio::time::interval(interval);
        ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        ticks.tick().await;
        tokio::pin!(stop);
        loop {
            tokio::select! {
                () = &mut stop => return,
                _ = ticks.tick() => {
                    if let Err(e) = self.rescan(true).await {
                        tracing::warn!(error = %e, "model registry scan failed; the models served stay as they were");
                    }
                }
            }
        }
    }
}
