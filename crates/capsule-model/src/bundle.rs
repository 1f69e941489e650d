//! Model bundles: a directory with `fusion.onnx`, `magnetic.onnx` (fusion variant) and
//! `manifest.json`, published atomically into a registry directory and verified on opening.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::onnx::{self, FUSION_FILE, GraphIo, MAGNETIC_FILE, META_MAGNETIC_SHA256, OPSET};
use crate::weights::{NetConfig, Normalization, Variant, Weights};
use crate::{ModelError, Result};

/// Manifest format written and accepted.
pub const MANIFEST_FORMAT: u32 = 2;
/// File name of the manifest inside a bundle.
pub const MANIFEST_FILE: &str = "manifest.json";
/// Largest manifest read, bytes.
pub const MAX_MANIFEST_BYTES: u64 = 4 << 20;
/// Largest graph file read, bytes (the default network is about 1.5 MB).
pub const MAX_GRAPH_BYTES: u64 = 512 << 20;

/// A file of the bundle as the manifest records it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Lower-case hex sha256 of the file's bytes.
    pub sha256: String,
    /// Size in bytes.
    pub bytes: u64,
}

/// How the model was trained; free-form beyond the named fields, filled by the trainer.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrainingInfo {
    /// The data set (directory or identifier) and its manifest's sha256, if known.
    pub dataset: String,
    pub dataset_sha256: Option<String>,
    /// Split name (`train`, `validation`, `test`) to the sessions in it.
    pub splits: BTreeMap<String, Vec<String>>,
    /// Hyperparameters by name (learning rate, batch, window, epochs, seed, ...).
    pub hyperparameters: BTreeMap<String, serde_json::Value>,
    /// How `beta` was estimated (see `docs/model.md`).
    pub beta_method: String,
    /// The command line that reproduces the training.
    pub command: String,
    /// Wall time of the training, seconds.
    pub duration_s: Option<f64>,
    /// The complete preprocessing the features were computed with; the fusion service sends it
    /// to the preprocessing service. `None` in bundles from before it was recorded (they are
    /// served with that service's defaults).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preprocess: Option<crate::PreprocessRecord>,
    /// Anything else the trainer records.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// Validation metrics of the trained model; free-form beyond the named fields.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Metrics {
    pub validation_loss: Option<f64>,
    /// Absolute trajectory error (RMSE of positions), metres.
    pub validation_ate_m: Option<f64>,
    /// RMSE of orientation errors, radians.
    pub validation_rotation_rmse_rad: Option<f64>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

/// The export check: tract's outputs against the trainer's forward pass.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ExportCheck {
    /// Largest absolute difference over every output value compared.
    pub max_abs_diff: f64,
    /// Number of steps (inputs) compared.
    pub inputs: u64,
    /// What the outputs were compared against (e.g. `burn flex forward`).
    pub reference: String,
}

/// `manifest.json` (`docs/model.md`, "Bundle").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`MANIFEST_FORMAT`].
    pub format: u32,
    /// `<variant>-<yyyymmdd>-<first 8 hex of sha256(fusion.onnx)>`, UTC date of `created_unix_ns`.
    pub version: String,
    pub variant: Variant,
    pub created_unix_ns: u64,
    pub opset: i64,
    pub config: NetConfig,
    pub normalization: Normalization,
    /// Weight of the orientation term of the loss.
    pub beta: f64,
    /// File name to hash and size (the graphs; not the manifest itself).
    pub files: BTreeMap<String, FileEntry>,
    /// File name to the graph's inputs and outputs.
    pub graphs: BTreeMap<String, GraphIo>,
    #[serde(default)]
    pub training: TrainingInfo,
    #[serde(default)]
    pub metrics: Metrics,
    #[serde(default)]
    pub export_check: Option<ExportCheck>,
}

/// What the caller adds to the weights when publishing a bundle.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BundleMeta {
    pub beta: f64,
    pub training: TrainingInfo,
    pub metrics: Metrics,
    pub export_check: Option<ExportCheck>,
    /// Creation time; `None` means now.
    pub created_unix_ns: Option<u64>,
}

/// A bundle just published by [`write_bundle`].
#[derive(Debug, Clone, PartialEq)]
pub struct BundleInfo {
    pub version: String,
    /// `registry_dir/<version>`.
    pub dir: PathBuf,
    pub manifest: Manifest,
}

/// A verified bundle: its manifest and the bytes of its graphs (the bytes whose hashes were
/// checked, so what is loaded is what was verified).
#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub fusion_onnx: Vec<u8>,
    pub magnetic_onnx: Option<Vec<u8>>,
}

/// The version string for `variant`, created at `created_unix_ns`, whose `fusion.onnx` has
/// sha256 `fusion_sha256` (hex).
pub fn version_string(variant: Variant, created_unix_ns: u64, fusion_sha256: &str) -> String {
    let days = (created_unix_ns / 1_000_000_000 / 86_400) as i64;
    let (y, m, d) = civil_from_days(days);
    let sha8: String = fusion_sha256.chars().take(8).collect();
    format!("{variant}-{y:04}{m:02}{d:02}-{sha8}")
}

/// Gregorian date of a day count since 1970-01-01 (H. Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

fn now_unix_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Builds the manifest for `weights` and its encoded `graphs` (no file is written).
pub fn build_manifest(weights: &Weights, graphs: &onnx::Graphs, meta: &BundleMeta) -> Result<Manifest> {
    if !meta.beta.is_finite() || meta.beta < 0.0 {
        return Err(ModelError::InvalidConfig(format!("beta = {} must be finite and non-negative", meta.beta)));
    }
    let created_unix_ns = meta.created_unix_ns.unwrap_or_else(now_unix_ns);
    let config = &weights.config;
    let fusion_sha = onnx::sha256_hex(&graphs.fusion);
    let mut files = BTreeMap::new();
    let mut graph_io = BTreeMap::new();
    files.insert(FUSION_FILE.to_string(), FileEntry { sha256: fusion_sha.clone(), bytes: graphs.fusion.len() as u64 });
    graph_io.insert(FUSION_FILE.to_string(), onnx::fusion_io(config));
    if let (Some(bytes), Some(io)) = (&graphs.magnetic, onnx::magnetic_io(config)) {
        files.insert(
            MAGNETIC_FILE.to_string(),
            FileEntry { sha256: onnx::sha256_hex(bytes), bytes: bytes.len() as u64 },
        );
        graph_io.insert(MAGNETIC_FILE.to_string(), io);
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        version: version_string(config.variant, created_unix_ns, &fusion_sha),
        variant: config.variant,
        created_unix_ns,
        opset: OPSET,
        config: config.clone(),
        normalization: weights.normalization.clone(),
        beta: meta.beta,
        files,
        graphs: graph_io,
        training: meta.training.clone(),
        metrics: meta.metrics.clone(),
        export_check: meta.export_check.clone(),
    };
    // What `Bundle::open` would refuse is never written (e.g. a recorded preprocessing that
    // disagrees with the network's input).
    manifest.check(Path::new(MANIFEST_FILE))?;
    Ok(manifest)
}

/// Writes the graphs of `weights` and their manifest as a new bundle in `registry_dir`
/// (created if missing), atomically: everything goes into a hidden temporary directory in the
/// registry, is flushed to disk, then renamed to `registry_dir/<version>`. Readers never see a
/// partial bundle; a crash leaves at most a `.tmp-*` directory, which [`crate::Registry`] skips.
///
/// If a bundle of the same version already exists (same variant, same UTC day, same graphs),
/// it is left untouched and [`ModelError::BundleExists`] is returned: the version names the
/// graphs, so the existing bundle already serves these weights.
pub fn write_bundle(registry_dir: &Path, weights: &Weights, meta: BundleMeta) -> Result<BundleInfo> {
    let graphs = onnx::write_graphs(weights)?;
    let manifest = build_manifest(weights, &graphs, &meta)?;
    let version = manifest.version.clone();
    fs::create_dir_all(registry_dir).map_err(|e| ModelError::io(registry_dir, e))?;
    let dir = registry_dir.join(&version);
    if dir.exists() {
        return Err(ModelError::BundleExists { version, path: dir });
    }
    let tmp = registry_dir.join(format!(".tmp-{version}-{}-{}", std::process::id(), now_unix_ns()));
    let result = (|| {
        fs::create_dir(&tmp).map_err(|e| ModelError::io(&tmp, e))?;
        write_synced(&tmp.join(FUSION_FILE), &graphs.fusion)?;
        if let Some(bytes) = &graphs.magnetic {
            write_synced(&tmp.join(MAGNETIC_FILE), bytes)?;
        }
        let json = serde_json::to_vec_pretty(&manifest)
            .map_err(|e| ModelError::Json { path: tmp.join(MANIFEST_FILE), source: e })?;
        write_synced(&tmp.join(MANIFEST_FILE), &json)?;
        sync_dir(&tmp)?;
        // rename() of a directory onto an existing non-empty one fails, so a concurrent writer
        // of the same version cannot be overwritten.
        fs::rename(&tmp, &dir).map_err(|e| {
            if dir.exists() {
                ModelError::BundleExists { version: version.clone(), path: dir.clone() }
            } else {
                ModelError::io(&dir, e)
            }
        })?;
        sync_dir(registry_dir)
    })();
    if result.is_err() {
        let _ = fs::remove_dir_all(&tmp);
    }
    result?;
    Ok(BundleInfo { version, dir, manifest })
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = fs::File::create(path).map_err(|e| ModelError::io(path, e))?;
    f.write_all(bytes).map_err(|e| ModelError::io(path, e))?;
    f.sync_all().map_err(|e| ModelError::io(path, e))
}

fn sync_dir(dir: &Path) -> Result<()> {
    // Directory fsync makes the rename durable; not every filesystem supports it.
    match fs::File::open(dir) {
        Ok(f) => {
            let _ = f.sync_all();
            Ok(())
        }
        Err(e) => Err(ModelError::io(dir, e)),
    }
}

/// Reads at most `limit` bytes of `path`; a larger file is refused, naming it.
fn read_limited(path: &Path, limit: u64) -> Result<Vec<u8>> {
    let f = fs::File::open(path).map_err(|e| ModelError::io(path, e))?;
    let len = f.metadata().map_err(|e| ModelError::io(path, e))?.len();
    if len > limit {
        return Err(ModelError::bundle(path, format!("{len} bytes, more than the {limit} accepted")));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    f.take(limit + 1).read_to_end(&mut bytes).map_err(|e| ModelError::io(path, e))?;
    if bytes.len() as u64 > limit {
        return Err(ModelError::bundle(path, format!("more than the {limit} bytes accepted")));
    }
    Ok(bytes)
}

impl Manifest {
    /// Reads and parses `dir/manifest.json` (no other check).
    pub fn read(dir: &Path) -> Result<Manifest> {
        let path = dir.join(MANIFEST_FILE);
        let bytes = read_limited(&path, MAX_MANIFEST_BYTES)?;
        serde_json::from_slice(&bytes).map_err(|e| ModelError::Json { path, source: e })
    }

    /// Checks the manifest on its own: format, opset, config, the file list the variant needs,
    /// and the graphs' inputs and outputs against the config. Errors name `path`.
    pub fn check(&self, path: &Path) -> Result<()> {
        let fail = |detail: String| Err(ModelError::bundle(path, detail));
        if self.format != MANIFEST_FORMAT {
            return fail(format!("format {} (this build reads format {MANIFEST_FORMAT})", self.format));
        }
        if self.opset != OPSET {
            return fail(format!("opset {} (the graphs are written at opset {OPSET})", self.opset));
        }
        if self.variant != self.config.variant {
            return fail(format!("variant {} but config.variant {}", self.variant, self.config.variant));
        }
        self.config.validate().map_err(|e| ModelError::bundle(path, format!("config: {e}")))?;
        self.normalization.validate().map_err(|e| ModelError::bundle(path, format!("normalization: {e}")))?;
        if !self.beta.is_finite() {
            return fail(format!("beta = {} is not finite", self.beta));
        }
        if let Some(p) = &self.training.preprocess {
            let (w, h) = (self.config.flow_width, self.config.flow_height);
            if p.output_width as usize != w || p.output_height as usize != h || p.bins != self.config.bins {
                return fail(format!(
                    "training.preprocess gives {}x{} flow in {} bins, the network takes {w}x{h} in {}",
                    p.output_width, p.output_height, p.bins, self.config.bins
                ));
            }
        }
        let mut expected = vec![(FUSION_FILE, onnx::fusion_io(&self.config))];
        if let Some(io) = onnx::magnetic_io(&self.config) {
            expected.push((MAGNETIC_FILE, io));
        }
        expected.sort_by_key(|(name, _)| *name);
        let names: Vec<&str> = expected.iter().map(|(n, _)| *n).collect();
        let listed: Vec<&str> = self.files.keys().map(|s| s.as_str()).collect();
        if listed != names {
            return fail(format!("files lists {listed:?}, the {} variant has {names:?}", self.variant));
        }
        let declared: Vec<&str> = self.graphs.keys().map(|s| s.as_str()).collect();
        if declared != names {
            return fail(format!("graphs lists {declared:?}, the {} variant has {names:?}", self.variant));
        }
        for (name, io) in &expected {
            if let Some(graph) = self.graphs.get(*name)
                && let Some(diff) = onnx::io_difference(graph, io)
            {
                return fail(format!("graphs[{name}]: {diff} (from config)"));
            }
        }
        let sha = self.files.get(FUSION_FILE).map(|f| f.sha256.as_str()).unwrap_or("");
        let expected_version = version_string(self.variant, self.created_unix_ns, sha);
        if self.version != expected_version {
            return fail(format!(
                "version {:?} does not match the variant, creation date and fusion.onnx hash ({expected_version:?})",
                self.version
            ));
        }
        Ok(())
    }
}

impl Bundle {
    /// Opens and verifies the bundle in `dir`: the manifest (see [`Manifest::check`]), every
    /// file's size and sha256, each graph's declared inputs and outputs (names and shapes)
    /// against the manifest, and the magnetic graph's hash recorded in `fusion.onnx`. The
    /// error names the file and what differs.
    pub fn open(dir: &Path) -> Result<Bundle> {
        let manifest = Manifest::read(dir)?;
        manifest.check(&dir.join(MANIFEST_FILE))?;
        let mut contents = BTreeMap::new();
        for (name, entry) in &manifest.files {
            let path = dir.join(name);
            let bytes = read_limited(&path, MAX_GRAPH_BYTES)?;
            if bytes.len() as u64 != entry.bytes {
                return Err(ModelError::bundle(
                    &path,
                    format!("{} bytes, the manifest says {}", bytes.len(), entry.bytes),
                ));
            }
            let sha = onnx::sha256_hex(&bytes);
            if sha != entry.sha256 {
                return Err(ModelError::Checksum { file: path, expected: entry.sha256.clone(), actual: sha });
            }
            let onnx::Declared { io, metadata, opset } = onnx::read_io(&path, &bytes)?;
            if opset != manifest.opset {
                return Err(ModelError::bundle(&path, format!("opset {opset}, the manifest says {}", manifest.opset)));
            }
            if let Some(declared) = manifest.graphs.get(name)
                && let Some(diff) = onnx::io_difference(&io, declared)
            {
                return Err(ModelError::bundle(&path, format!("{diff} (from the manifest)")));
            }
            contents.insert(name.clone(), (bytes, metadata));
        }
        let (fusion_onnx, fusion_meta) = contents
            .remove(FUSION_FILE)
            .ok_or_else(|| ModelError::bundle(dir.join(FUSION_FILE), "missing from the manifest"))?;
        let magnetic_onnx = contents.remove(MAGNETIC_FILE).map(|(bytes, _)| bytes);
        if let (Some(entry), Some(_)) = (manifest.files.get(MAGNETIC_FILE), &magnetic_onnx) {
            let recorded = fusion_meta.iter().find(|(k, _)| k == META_MAGNETIC_SHA256).map(|(_, v)| v.as_str());
            if recorded != Some(entry.sha256.as_str()) {
                return Err(ModelError::bundle(
                    dir.join(FUSION_FILE),
                    format!("records magnetic.onnx sha256 {recorded:?}, the bundle's is {}", entry.sha256),
                ));
            }
        }
        Ok(Bundle { dir: dir.to_path_buf(), manifest, fusion_onnx, magnetic_onnx })
    }
}
