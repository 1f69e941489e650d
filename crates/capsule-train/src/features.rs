//! What the network sees of a session, computed with the session cores the services run, and
//! its on-disk cache.
//!
//! - Frames go through `capsule_vision::PreprocessSession` (the preprocessing service's core)
//!   with the default settings (`PreprocessSettings::default()`) except the output size, which is
//!   the network's flow input size, and the keyframe threshold; the pipeline is built from the
//!   complete settings exactly as the service builds it for a stream that sends them.
//! - Hall samples go through `capsule_magnetics::TrackSession` (the magnetic localizer's core)
//!   with the solver defaults (`SolverSettings::default()`, no options), from the session
//!   header's sensor layout, coils and magnet converted by `capsule_wire`, exactly as a `Track`
//!   stream started with that header.
//!
//! The cache holds one file per session (`<cache dir>/<session file stem>.features`): a
//! versioned little-endian binary format (see [`encode`]) that starts with a magic number and
//! the key it was computed for (a hash of the preprocessing and localizer configuration and the
//! session file's size and modification time) and ends with the SHA-256 of everything before
//! it. A file that does not parse, fails its checksum or has another key is recomputed, never
//! trusted.

use std::collections::HashMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use capsule_filter::{FixQuality, FlagReason};
use capsule_geometry::Pose;
use capsule_magnetics::{FitStatus, SolverSettings, TrackSession};
use capsule_model::PreprocessRecord;
use capsule_record::{SessionEvent, SessionReader, pose_from_proto};
use capsule_vision::settings::DEFAULT_MAX_FRAME_PIXELS;
use capsule_vision::{PipelineConfig, PreprocessSession, PreprocessSettings};
use nalgebra::{Matrix5, Translation3, UnitQuaternion, Vector3};
use sha2::{Digest, Sha256};

use crate::TrainError;
use crate::dataset::{Dataset, SessionEntry};

/// Format version of the cache files; bump when the layout changes. Version 3 added each fit's
/// status and covariance; a version-2 file (same extraction, no covariance) is upgraded by
/// refitting its Hall samples alone (about a minute per session, not the frames' ten).
pub const CACHE_FORMAT_VERSION: u32 = 3;
/// The previous format, still read (its magnetic fits are recomputed).
const CACHE_FORMAT_V2: u32 = 2;
/// Version of the extraction itself, part of the cache key; bump when the features computed
/// change (the preprocessing, the localizer, what is kept of them).
pub const FEATURE_KEY_VERSION: u32 = 2;
const CACHE_MAGIC: &[u8; 8] = b"CAPSFEAT";
/// Largest cache file read, bytes (a 100 s session at 80x60 is about 30 MB).
const CACHE_LIMIT: u64 = 1 << 30;
/// Largest number of keyframes or magnetic samples per session accepted from a cache file.
const MAX_ITEMS: usize = 10_000_000;

/// One keyframe: its time, the ground-truth camera pose then, and the quantised flow from the
/// previous keyframe (empty for the session's first keyframe, which has none).
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    pub timestamp_ns: u64,
    /// Camera -> world, from `/camera/groundtruth` at the keyframe's timestamp.
    pub truth: Pose,
    /// Bin indices, channel-planar: `width * height` x values, then as many y values.
    pub flow: Vec<u16>,
}

/// One magnetic pose, as the localizer gave it for one Hall sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagneticFix {
    pub timestamp_ns: u64,
    /// Magnet position, metres, world.
    pub position: [f64; 3],
    /// Unit moment axis, world.
    pub axis: [f64; 3],
    /// Whether the fit's status is OK (else the position and axis are not to be used).
    pub valid: bool,
    /// The solver's verdict (a sample the localizer refused: [`FitKind::Rejected`]).
    pub status: FitKind,
    /// The solver's covariance and tangent basis, when finite (what the filters weigh).
    pub uncertainty: Option<FitUncertainty>,
}

/// A fit's status as the localizer gave it, for filters that weigh flagged fits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitKind {
    Ok,
    HighResidual,
    Ambiguous,
    IllConditioned,
    OutOfWorkspace,
    Diverged,
    NoSignal,
    /// The sample was refused before fitting (no pose).
    Rejected,
}

impl FitKind {
    fn of(status: FitStatus) -> Self {
        match status {
            FitStatus::Ok => FitKind::Ok,
            FitStatus::ResidualTooHigh => FitKind::HighResidual,
            FitStatus::Ambiguous => FitKind::Ambiguous,
            FitStatus::IllConditioned => FitKind::IllConditioned,
            FitStatus::OutOfWorkspace => FitKind::OutOfWorkspace,
            FitStatus::Diverged => FitKind::Diverged,
            FitStatus::NoSignal => FitKind::NoSignal,
        }
    }

    fn code(self) -> u8 {
        match self {
            FitKind::Ok => 0,
            FitKind::HighResidual => 1,
            FitKind::Ambiguous => 2,
            FitKind::IllConditioned => 3,
            FitKind::OutOfWorkspace => 4,
            FitKind::Diverged => 5,
            FitKind::NoSignal => 6,
            FitKind::Rejected => 7,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => FitKind::Ok,
            1 => FitKind::HighResidual,
            2 => FitKind::Ambiguous,
            3 => FitKind::IllConditioned,
            4 => FitKind::OutOfWorkspace,
            5 => FitKind::Diverged,
            6 => FitKind::NoSignal,
            7 => FitKind::Rejected,
            _ => return None,
        })
    }
}

/// The solver's 5x5 covariance of `(x, y, z, a, b)` (metres, radians; row-major) where the true
/// axis is `axis + a t_a + b t_b` with `tangent_basis = [t_a, t_b]`
/// (`capsule_magnetics::Estimate`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitUncertainty {
    pub covariance: [f64; 25],
    pub tangent_basis: [[f64; 3]; 2],
}

impl FitUncertainty {
    /// The top-left 5x5 of an estimate's covariance and its basis, if all finite.
    pub fn of(estimate: &capsule_magnetics::Estimate) -> Option<Self> {
        let c = &estimate.covariance;
        if c.nrows() < 5 || c.ncols() < 5 {
            return None;
        }
        let mut covariance = [0.0; 25];
        for r in 0..5 {
            for k in 0..5 {
                covariance[r * 5 + k] = c[(r, k)];
            }
        }
        let [ta, tb] = estimate.tangent_basis;
        let tangent_basis = [[ta.x, ta.y, ta.z], [tb.x, tb.y, tb.z]];
        let finite = covariance.iter().chain(tangent_basis.iter().flatten()).all(|v| v.is_finite());
        finite.then_some(Self { covariance, tangent_basis })
    }
}

/// Everything training needs of one session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionFeatures {
    /// The session file's name.
    pub name: String,
    pub flow_width: usize,
    pub flow_height: usize,
    pub bins: u32,
    /// Half-range of the quantisation, pixels (the camera image's diagonal).
    pub range_px: f64,
    /// The hand-eye calibration: the magnet's pose in the camera frame.
    pub camera_from_magnet: Pose,
    pub keyframes: Vec<Keyframe>,
    /// One per Hall sample, in time order.
    pub magnetic: Vec<MagneticFix>,
    /// Frames the preprocessing rejected (answered in-band by the service).
    pub rejected_frames: u64,
}

impl SessionFeatures {
    /// The camera pose a magnetic fit implies through the hand-eye calibration, with the
    /// localizer's roll convention (the shortest rotation taking +z to the axis).
    pub fn camera_pose_of(&self, fix: &MagneticFix) -> Option<Pose> {
        self.camera_pose_near(fix, None)
    }

    /// The camera pose a magnetic fit implies through the hand-eye calibration, the roll closest
    /// to `previous` (a camera orientation) when given ([`capsule_geometry::camera_from_fit`]).
    pub fn camera_pose_near(&self, fix: &MagneticFix, previous: Option<&UnitQuaternion<f64>>) -> Option<Pose> {
        if !fix.valid {
            return None;
        }
        let (position, axis) = (Vector3::from(fix.position), Vector3::from(fix.axis));
        capsule_geometry::camera_from_fit(&position, &axis, &self.camera_from_magnet, previous)
    }

    /// The latest valid magnetic fit at or before `timestamp_ns`, through the hand-eye.
    pub fn magnetic_pose_at(&self, timestamp_ns: u64) -> Option<Pose> {
        let end = self.magnetic.partition_point(|m| m.timestamp_ns <= timestamp_ns);
        self.magnetic[..end].iter().rev().find_map(|m| self.camera_pose_of(m))
    }

    /// The first valid magnetic fit of the session, through the hand-eye (the service's
    /// initial pose when the client gives none).
    pub fn first_magnetic_pose(&self) -> Option<Pose> {
        self.magnetic.iter().find_map(|m| self.camera_pose_of(m))
    }

    /// Number of values of one keyframe's flow.
    pub fn flow_len(&self) -> usize {
        2 * self.flow_width * self.flow_height
    }
}

/// How features are computed and where they are cached.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureConfig {
    /// Network flow input width, pixels (the preprocessing's output size).
    pub flow_width: usize,
    pub flow_height: usize,
    /// Cache directory (default: `<dataset>/.feature-cache`); `None` with `use_cache` false
    /// disables the cache.
    pub cache_dir: Option<PathBuf>,
    pub use_cache: bool,
    /// Sessions processed at once (a thread each).
    pub threads: usize,
    /// Keyframe threshold of the preprocessing, pixels (the service's default: 20).
    pub keyframe_threshold_px: f64,
    /// Only the first this many seconds of each session (`None`: all of it).
    pub session_seconds: Option<f64>,
}

impl FeatureConfig {
    /// The network's default input size, the default cache, two threads.
    pub fn new(flow_width: usize, flow_height: usize) -> Self {
        Self {
            flow_width,
            flow_height,
            cache_dir: None,
            use_cache: true,
            threads: 2,
            keyframe_threshold_px: capsule_vision::DEFAULT_KEYFRAME_THRESHOLD_PX,
            session_seconds: None,
        }
    }

    /// The complete preprocessing configuration the features are computed with, as a bundle's
    /// manifest records it (`training.preprocess`) and the fusion service sends it back.
    pub fn preprocess_record(&self) -> Result<PreprocessRecord, TrainError> {
        let side = |v: usize, name: &str| {
            u32::try_from(v).ok().filter(|&v| v > 0).ok_or_else(|| TrainError::Config {
                field: name.to_owned(),
                reason: format!("{v} is not a valid flow input size"),
            })
        };
        Ok(PreprocessSettings {
            output_width: side(self.flow_width, "flow_width")?,
            output_height: side(self.flow_height, "flow_height")?,
            keyframe_threshold_px: self.keyframe_threshold_px,
            ..PreprocessSettings::default()
        })
    }

    /// The vision pipeline of [`Self::preprocess_record`], as the preprocessing service builds it
    /// for a stream that sends that record (under its default frame-size limit).
    fn pipeline(&self) -> Result<PipelineConfig, TrainError> {
        self.preprocess_record()?
            .pipeline_config(DEFAULT_MAX_FRAME_PIXELS)
            .map_err(|e| TrainError::Config { field: "flow_width".into(), reason: e })
    }

    /// The preprocessing configuration the features are computed with (the vision pipeline's
    /// `Debug` form), for people reading a manifest (`training.preprocessing`).
    pub fn pipeline_description(&self) -> Result<String, TrainError> {
        Ok(format!("{:?}", self.pipeline()?))
    }

    /// SHA-256 over everything that shapes the features: the cache format, the preprocessing
    /// configuration and the localizer defaults.
    pub fn config_hash(&self) -> Result<[u8; 32], TrainError> {
        self.config_hash_with(&SolverSettings::default())
    }

    /// [`FeatureConfig::config_hash`] as it was before the localizer self-calibrated: a cache
    /// file with this key has the frames' features of today and fits of yesterday's solver
    /// (its Hall samples are refitted, its frames kept).
    fn config_hash_before_self_calibration(&self) -> Result<[u8; 32], TrainError> {
        self.config_hash_with(&SolverSettings { self_calibrate: false, ..SolverSettings::default() })
    }

    fn config_hash_with(&self, solver: &SolverSettings) -> Result<[u8; 32], TrainError> {
        let pipeline = self.pipeline_description()?;
        let mut h = Sha256::new();
        h.update(format!(
            "capsule-train features v{FEATURE_KEY_VERSION}\npipeline {pipeline}\nsolver {}\noptions none\nseconds {:?}\n",
            solver_description(solver),
            self.session_seconds
        ));
        Ok(h.finalize().into())
    }

    fn cache_dir_for(&self, dataset_root: &Path) -> Option<PathBuf> {
        if !self.use_cache {
            return None;
        }
        Some(self.cache_dir.clone().unwrap_or_else(|| dataset_root.join(".feature-cache")))
    }
}

/// The solver defaults as the cache key has always spelled them (the `Debug` form of the magloc
/// service's former `SolverDefaults`), so that caches computed before the defaults moved into
/// `capsule-magnetics` still hit.
/// The self-calibration is named only when on (so a key without it is the old one).
fn solver_description(s: &SolverSettings) -> String {
    let base = format!(
        "SolverDefaults {{ differentiate: {:?}, max_residual_rms_t: {:?}, workspace_min_m: {:?}, workspace_max_m: {:?}, \
         max_iterations: {:?} }}",
        s.differentiate, s.max_residual_rms_t, s.workspace_min_m, s.workspace_max_m, s.max_iterations
    );
    if s.self_calibrate {
        format!("{base} self_calibrate {:?}", capsule_magnetics::SelfCalConfig::default())
    } else {
        base
    }
}

/// Runs one session file through the preprocessing and the magnetic localizer.
pub fn extract_session(path: &Path, config: &FeatureConfig) -> Result<SessionFeatures, TrainError> {
    let session_err = |m: String| TrainError::Session { path: path.display().to_string(), reason: m };
    let reader = SessionReader::open(path).map_err(|e| session_err(e.to_string()))?;
    let header = reader.header().clone();
    let camera_from_magnet = header
        .camera
        .camera_from_magnet
        .as_ref()
        .and_then(pose_from_proto)
        .ok_or_else(|| session_err("the camera description has no valid camera_from_magnet (hand-eye)".into()))?;
    let pipeline = config.pipeline().map_err(|e| session_err(format!("preprocessing configuration: {e}")))?;
    let mut preprocess = PreprocessSession::new(pipeline).map_err(|e| session_err(e.to_string()))?;
    let start = capsule_magnetics::TrackStart {
        layout: Some(capsule_wire::magnetics::layout_spec(&header.sensor_layout)),
        coils: Some(capsule_wire::magnetics::coil_specs(&header.coil_layout)),
        magnet: Some(capsule_wire::magnetics::magnet_spec(&header.magnet)),
        options: None,
    };
    let mut tracker = TrackSession::from_start(&start, &SolverSettings::default())
        .map_err(|e| session_err(format!("the magnetic localizer refuses the session header: invalid start: {e}")))?;

    let (w, h) = (config.flow_width, config.flow_height);
    let mut keyframes: Vec<Keyframe> = Vec::new();
    let mut pending: HashMap<u64, usize> = HashMap::new();
    let mut magnetic = Vec::new();
    let mut rejected_frames = 0;
    let mut bins = 0u32;
    let mut range_px = 0f64;
    let mut last_truth: Option<(u64, Pose)> = None;
    let limit_ns = config.session_seconds.map(|s| (s * 1e9) as u64);
    let mut first_ns: Option<u64> = None;
    for event in reader {
        let event = event.map_err(|e| session_err(e.to_string()))?;
        if beyond_limit(&event, limit_ns, &mut first_ns) {
            break;
        }
        match event {
            SessionEvent::Frame(frame) => {
                let (features, _) = preprocess.process(&capsule_wire::vision::frame(&frame), Instant::now());
                if features.error.is_some() {
                    rejected_frames += 1;
                    continue;
                }
                if !features.is_keyframe {
                    continue;
                }
                let flow = match &features.flow {
                    None => Vec::new(),
                    Some(q) => {
                        let values = q.as_slice();
                        if (q.width(), q.height()) != (w, h) || values.len() != 2 * w * h {
                            return Err(session_err(format!(
                                "frame {}: flow is {}x{} with {} values, expected {w}x{h}",
                                frame.sequence,
                                q.width(),
                                q.height(),
                                values.len()
                            )));
                        }
                        bins = q.bins();
                        range_px = q.range();
                        let mut planar = vec![0u16; 2 * w * h];
                        for (i, pair) in values.chunks_exact(2).enumerate() {
                            planar[i] = pair[0];
                            planar[w * h + i] = pair[1];
                        }
                        planar
                    }
                };
                if keyframes.is_empty() && !flow.is_empty() {
                    return Err(session_err("the first keyframe carries flow".into()));
                }
                // The ground truth of a frame is recorded right after it, at its timestamp.
                let truth = match last_truth {
                    Some((t, p)) if t == frame.timestamp_ns => Some(p),
                    _ => None,
                };
                if truth.is_none() {
                    pending.insert(frame.timestamp_ns, keyframes.len());
                }
                keyframes.push(Keyframe { timestamp_ns: frame.timestamp_ns, truth: truth.unwrap_or_default(), flow });
            }
            SessionEvent::Hall(sample) => magnetic.push(fit_sample(&mut tracker, &sample)),
            SessionEvent::CameraTruth { timestamp_ns, pose } => {
                if let Some(i) = pending.remove(&timestamp_ns) {
                    keyframes[i].truth = pose;
                }
                last_truth = Some((timestamp_ns, pose));
            }
            _ => {}
        }
    }
    if let Some((&ts, _)) = pending.iter().next() {
        return Err(session_err(format!("keyframe at {ts} ns has no ground truth on /camera/groundtruth")));
    }
    if keyframes.is_empty() {
        return Err(session_err("no frame was accepted by the preprocessing (no keyframe at all)".into()));
    }
    magnetic.sort_by_key(|m: &MagneticFix| m.timestamp_ns);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(SessionFeatures {
        name,
        flow_width: w,
        flow_height: h,
        bins,
        range_px,
        camera_from_magnet,
        keyframes,
        magnetic,
        rejected_frames,
    })
}

/// One Hall sample through the localizer, as a `Track` stream answers it: a rejected sample has
/// no pose (zeros, not valid).
fn fit_sample(tracker: &mut TrackSession, sample: &capsule_proto::v1::HallSample) -> MagneticFix {
    let (position, axis, status, uncertainty) = match tracker.process(&capsule_wire::magnetics::hall_sample(sample)) {
        Ok(fit) => {
            let (p, a) = (fit.estimate.pose.position, fit.estimate.pose.axis.into_inner());
            (p, a, FitKind::of(fit.estimate.status), FitUncertainty::of(&fit.estimate))
        }
        Err(_) => (Vector3::zeros(), Vector3::zeros(), FitKind::Rejected, None),
    };
    let finite = position.iter().chain(axis.iter()).all(|v| v.is_finite());
    let (position, axis, uncertainty) =
        if finite { (position, axis, uncertainty) } else { (Vector3::zeros(), Vector3::zeros(), None) };
    MagneticFix {
        timestamp_ns: sample.timestamp_ns,
        position: [position.x, position.y, position.z],
        axis: [axis.x, axis.y, axis.z],
        valid: status == FitKind::Ok && finite,
        status,
        uncertainty,
    }
}

/// The magnetic fits of a session file alone (its Hall samples through the localizer, the
/// frames skipped), under the same session-length limit as [`extract_session`].
pub fn extract_magnetic(path: &Path, config: &FeatureConfig) -> Result<Vec<MagneticFix>, TrainError> {
    let session_err = |m: String| TrainError::Session { path: path.display().to_string(), reason: m };
    let reader = SessionReader::open(path).map_err(|e| session_err(e.to_string()))?;
    let header = reader.header().clone();
    let start = capsule_magnetics::TrackStart {
        layout: Some(capsule_wire::magnetics::layout_spec(&header.sensor_layout)),
        coils: Some(capsule_wire::magnetics::coil_specs(&header.coil_layout)),
        magnet: Some(capsule_wire::magnetics::magnet_spec(&header.magnet)),
        options: None,
    };
    let mut tracker = TrackSession::from_start(&start, &SolverSettings::default())
        .map_err(|e| session_err(format!("the magnetic localizer refuses the session header: invalid start: {e}")))?;
    let limit_ns = config.session_seconds.map(|s| (s * 1e9) as u64);
    let mut first_ns: Option<u64> = None;
    let mut magnetic = Vec::new();
    for event in reader {
        let event = event.map_err(|e| session_err(e.to_string()))?;
        if beyond_limit(&event, limit_ns, &mut first_ns) {
            break;
        }
        if let SessionEvent::Hall(sample) = event {
            magnetic.push(fit_sample(&mut tracker, &sample));
        }
    }
    magnetic.sort_by_key(|m: &MagneticFix| m.timestamp_ns);
    Ok(magnetic)
}

/// Seconds of `ts` after `t0` (negative before).
pub fn seconds_since(ts: u64, t0: u64) -> f64 {
    (i128::from(ts) - i128::from(t0)) as f64 * 1e-9
}

/// The filters' fix of a cached fit at `time_s`: `None` when the fit has no pose or no finite
/// covariance (diverged, no signal, refused sample) or the filter crate refuses it.
pub fn filter_fix(m: &MagneticFix, time_s: f64) -> Option<capsule_filter::MagneticFix> {
    let quality = match m.status {
        FitKind::Ok => FixQuality::Ok,
        FitKind::HighResidual => FixQuality::Flagged(FlagReason::HighResidual),
        FitKind::Ambiguous => FixQuality::Flagged(FlagReason::Ambiguous),
        FitKind::IllConditioned => FixQuality::Flagged(FlagReason::IllConditioned),
        FitKind::OutOfWorkspace => FixQuality::Flagged(FlagReason::OutOfWorkspace),
        FitKind::Diverged | FitKind::NoSignal | FitKind::Rejected => return None,
    };
    let u = m.uncertainty.as_ref()?;
    let covariance = Matrix5::from_row_slice(&u.covariance);
    let [ta, tb] = u.tangent_basis;
    capsule_filter::MagneticFix::new(
        time_s,
        Vector3::from(m.position),
        Vector3::from(m.axis),
        [Vector3::from(ta), Vector3::from(tb)],
        covariance,
        quality,
    )
    .ok()
}

/// What a cache file is valid for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CacheKey {
    pub config_hash: [u8; 32],
    pub source_len: u64,
    /// Modification time of the session file, nanoseconds since the Unix epoch (0 if unknown).
    pub source_mtime_ns: u64,
}

impl CacheKey {
    /// The key of `path` under `config`.
    pub fn of(path: &Path, config: &FeatureConfig) -> Result<Self, TrainError> {
        let meta = std::fs::metadata(path)
            .map_err(|e| TrainError::Session { path: path.display().to_string(), reason: e.to_string() })?;
        let source_mtime_ns = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
        Ok(Self { config_hash: config.config_hash()?, source_len: meta.len(), source_mtime_ns })
    }
}

fn put_pose(out: &mut Vec<u8>, p: &Pose) {
    let t = p.translation.vector;
    let q = p.rotation;
    for v in [t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// The cache file's bytes:
///
/// ```text
/// magic "CAPSFEAT" | version u32 | config_hash [32] | source_len u64 | source_mtime_ns u64
/// name_len u32 | name utf-8 | flow_width u32 | flow_height u32 | bins u32 | range_px f64
/// rejected_frames u64 | camera_from_magnet 7 x f64 (x y z qw qx qy qz)
/// keyframes u32 | per keyframe: timestamp_ns u64, truth 7 x f64, has_flow u8, [2*W*H x u16]
/// magnetic u32 | per fix: timestamp_ns u64, position 3 x f64, axis 3 x f64, valid u8,
///   status u8 (FitKind), has_uncertainty u8, [covariance 25 x f64 row-major, tangent basis 6 x f64]
///   (version 2 stopped after valid)
/// sha256 [32] of everything before
/// ```
pub fn encode(features: &SessionFeatures, key: &CacheKey) -> Vec<u8> {
    let mut out = Vec::with_capacity(features.keyframes.len() * (features.flow_len() * 2 + 72) + 1024);
    out.extend_from_slice(CACHE_MAGIC);
    out.extend_from_slice(&CACHE_FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&key.config_hash);
    out.extend_from_slice(&key.source_len.to_le_bytes());
    out.extend_from_slice(&key.source_mtime_ns.to_le_bytes());
    let name = features.name.as_bytes();
    out.extend_from_slice(&(name.len() as u32).to_le_bytes());
    out.extend_from_slice(name);
    for v in [features.flow_width as u32, features.flow_height as u32, features.bins] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&features.range_px.to_le_bytes());
    out.extend_from_slice(&features.rejected_frames.to_le_bytes());
    put_pose(&mut out, &features.camera_from_magnet);
    out.extend_from_slice(&(features.keyframes.len() as u32).to_le_bytes());
    for k in &features.keyframes {
        out.extend_from_slice(&k.timestamp_ns.to_le_bytes());
        put_pose(&mut out, &k.truth);
        out.push(u8::from(!k.flow.is_empty()));
        for v in &k.flow {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out.extend_from_slice(&(features.magnetic.len() as u32).to_le_bytes());
    for m in &features.magnetic {
        out.extend_from_slice(&m.timestamp_ns.to_le_bytes());
        for v in m.position.iter().chain(&m.axis) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.push(u8::from(m.valid));
        out.push(m.status.code());
        match &m.uncertainty {
            None => out.push(0),
            Some(u) => {
                out.push(1);
                for v in u.covariance.iter().chain(u.tangent_basis.iter().flatten()) {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
        }
    }
    let digest: [u8; 32] = Sha256::digest(&out).into();
    out.extend_from_slice(&digest);
    out
}

struct Cursor<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.data.len()).ok_or("truncated")?;
        let s = &self.data[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    fn f64(&mut self) -> Result<f64, String> {
        let v = f64::from_le_bytes(self.array()?);
        if v.is_finite() { Ok(v) } else { Err("a value is not finite".into()) }
    }
    fn count(&mut self) -> Result<usize, String> {
        let n = self.u32()? as usize;
        if n > MAX_ITEMS {
            return Err(format!("count {n} is implausible"));
        }
        Ok(n)
    }
    fn pose(&mut self) -> Result<Pose, String> {
        let v: Vec<f64> = (0..7).map(|_| self.f64()).collect::<Result<_, _>>()?;
        // Stored unit quaternions are taken as they are (renormalising would change the last bit).
        let q = nalgebra::Quaternion::new(v[3], v[4], v[5], v[6]);
        if (q.norm() - 1.0).abs() > 1e-6 {
            return Err("a quaternion is not unit".into());
        }
        Ok(Pose::from_parts(Translation3::new(v[0], v[1], v[2]), UnitQuaternion::new_unchecked(q)))
    }
}

/// Parses a cache file written by [`encode`] for `key`; any defect is an error (the caller
/// recomputes).
pub fn decode(data: &[u8], key: &CacheKey) -> Result<SessionFeatures, String> {
    match decode_any(data, key)? {
        (f, CACHE_FORMAT_VERSION) => Ok(f),
        (_, v) => Err(format!("format version {v}, expected {CACHE_FORMAT_VERSION}")),
    }
}

/// [`decode`], also of a version-2 file (fits without status beyond valid, no covariance);
/// answers the version read.
fn decode_any(data: &[u8], key: &CacheKey) -> Result<(SessionFeatures, u32), String> {
    decode_either(data, key, None).map(|(f, v, _)| (f, v))
}

/// [`decode_any`] accepting also the key `refit` (its frames stand, its fits are to be
/// recomputed); answers the version read and whether `refit` matched.
fn decode_either(
    data: &[u8],
    key: &CacheKey,
    refit: Option<&CacheKey>,
) -> Result<(SessionFeatures, u32, bool), String> {
    if data.len() < CACHE_MAGIC.len() + 4 + 32 {
        return Err("too short".into());
    }
    let (body, digest) = data.split_at(data.len() - 32);
    let actual: [u8; 32] = Sha256::digest(body).into();
    if actual.as_slice() != digest {
        return Err("checksum mismatch (the file is corrupt)".into());
    }
    let mut c = Cursor { data: body, at: 0 };
    if c.take(CACHE_MAGIC.len())? != CACHE_MAGIC {
        return Err("not a feature cache file (bad magic)".into());
    }
    let version = c.u32()?;
    if version != CACHE_FORMAT_VERSION && version != CACHE_FORMAT_V2 {
        return Err(format!("format version {version}, expected {CACHE_FORMAT_VERSION}"));
    }
    let stored = CacheKey { config_hash: c.array()?, source_len: c.u64()?, source_mtime_ns: c.u64()? };
    let stale_fits = refit.is_some_and(|r| stored == *r) && stored != *key;
    if stored != *key && !stale_fits {
        return Err("stale (computed for another session file or configuration)".into());
    }
    let name_len = c.count()?;
    let name = String::from_utf8(c.take(name_len)?.to_vec()).map_err(|_| "name is not UTF-8")?;
    let flow_width = c.u32()? as usize;
    let flow_height = c.u32()? as usize;
    let bins = c.u32()?;
    let range_px = c.f64()?;
    let rejected_frames = c.u64()?;
    let camera_from_magnet = c.pose()?;
    let flow_len = 2usize.checked_mul(flow_width).and_then(|v| v.checked_mul(flow_height)).ok_or("flow size")?;
    let n = c.count()?;
    if n == 0 {
        return Err("no keyframes".into());
    }
    let mut keyframes = Vec::with_capacity(n.min(100_000));
    for i in 0..n {
        let timestamp_ns = c.u64()?;
        let truth = c.pose()?;
        let flow = match c.u8()? {
            0 => Vec::new(),
            1 => {
                let bytes = c.take(flow_len.checked_mul(2).ok_or("flow size")?)?;
                bytes.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect()
            }
            other => return Err(format!("keyframe {i}: flag {other}")),
        };
        if n == 0 || (i == 0) != flow.is_empty() {
            return Err(format!("keyframe {i}: flow presence is wrong"));
        }
        keyframes.push(Keyframe { timestamp_ns, truth, flow });
    }
    let n = c.count()?;
    let mut magnetic = Vec::with_capacity(n.min(1_000_000));
    for _ in 0..n {
        let timestamp_ns = c.u64()?;
        let position = [c.f64()?, c.f64()?, c.f64()?];
        let axis = [c.f64()?, c.f64()?, c.f64()?];
        let valid = c.u8()? != 0;
        let (status, uncertainty) = if version == CACHE_FORMAT_V2 {
            (if valid { FitKind::Ok } else { FitKind::Rejected }, None)
        } else {
            let status = FitKind::from_code(c.u8()?).ok_or("unknown fit status")?;
            let uncertainty = match c.u8()? {
                0 => None,
                1 => {
                    let mut covariance = [0.0; 25];
                    for v in &mut covariance {
                        *v = c.f64()?;
                    }
                    let mut tangent_basis = [[0.0; 3]; 2];
                    for v in tangent_basis.iter_mut().flatten() {
                        *v = c.f64()?;
                    }
                    Some(FitUncertainty { covariance, tangent_basis })
                }
                other => return Err(format!("uncertainty flag {other}")),
            };
            (status, uncertainty)
        };
        magnetic.push(MagneticFix { timestamp_ns, position, axis, valid, status, uncertainty });
    }
    if c.at != body.len() {
        return Err("trailing bytes".into());
    }
    Ok((
        SessionFeatures {
            name,
            flow_width,
            flow_height,
            bins,
            range_px,
            camera_from_magnet,
            keyframes,
            magnetic,
            rejected_frames,
        },
        version,
        stale_fits,
    ))
}

/// Where a session's cache file lives.
pub fn cache_path(cache_dir: &Path, session_file: &str) -> PathBuf {
    let stem = Path::new(session_file).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    cache_dir.join(format!("{stem}.features"))
}

/// How a session's features were obtained.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CacheOutcome {
    /// Read from a valid cache file.
    Hit,
    /// Computed (no cache file, or the cache is off).
    Computed,
    /// Computed because the cache file was unusable (the reason).
    Recomputed(String),
    /// Read from a version-2 file, its magnetic fits recomputed for their covariance, rewritten.
    Upgraded,
}

fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

/// The features of one session file: from the cache when it is valid, else computed (and the
/// cache file rewritten; a cache that cannot be written is not an error, the features are).
pub fn load_session(
    path: &Path,
    cache_dir: Option<&Path>,
    config: &FeatureConfig,
) -> Result<(SessionFeatures, CacheOutcome), TrainError> {
    let Some(dir) = cache_dir else { return Ok((extract_session(path, config)?, CacheOutcome::Computed)) };
    let key = CacheKey::of(path, config)?;
    let before_self_calibration = CacheKey { config_hash: config.config_hash_before_self_calibration()?, ..key };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let file = cache_path(dir, &name);
    let outcome = match std::fs::metadata(&file) {
        Err(_) => CacheOutcome::Computed,
        Ok(m) if m.len() > CACHE_LIMIT => CacheOutcome::Recomputed(format!("{} bytes is too large", m.len())),
        Ok(_) => match std::fs::read(&file) {
            Err(e) => CacheOutcome::Recomputed(e.to_string()),
            Ok(bytes) => match decode_either(&bytes, &key, Some(&before_self_calibration)) {
                Ok((f, CACHE_FORMAT_VERSION, false)) => return Ok((f, CacheOutcome::Hit)),
                Ok((mut f, _, true)) => {
                    // Computed before the localizer self-calibrated: the frames' features
                    // stand; the Hall samples are refitted by today's localizer.
                    f.magnetic = extract_magnetic(path, config)?;
                    let _ = write_atomic(&file, &encode(&f, &key));
                    return Ok((f, CacheOutcome::Upgraded));
                }
                Ok((mut f, _, false)) => {
                    // Version 2: the frames' features stand; refit the Hall samples for the
                    // status and covariance, and check they are the same fits.
                    let refit = extract_magnetic(path, config)?;
                    let same = refit.len() == f.magnetic.len()
                        && refit.iter().zip(&f.magnetic).all(|(a, b)| {
                            a.timestamp_ns == b.timestamp_ns
                                && a.valid == b.valid
                                && a.position == b.position
                                && a.axis == b.axis
                        });
                    if same {
                        f.magnetic = refit;
                        let _ = write_atomic(&file, &encode(&f, &key));
                        return Ok((f, CacheOutcome::Upgraded));
                    }
                    CacheOutcome::Recomputed("a version-2 file whose fits differ from a refit".into())
                }
                Err(reason) => CacheOutcome::Recomputed(reason),
            },
        },
    };
    let features = extract_session(path, config)?;
    // Best effort: a read-only dataset still trains, only without the cache.
    let _ = write_atomic(&file, &encode(&features, &key));
    Ok((features, outcome))
}

/// The features of `entries`, in their order, computed on up to `config.threads` threads (a
/// session each). `on_done` is called as each session finishes (name, outcome).
pub fn load_sessions(
    dataset: &Dataset,
    entries: &[&SessionEntry],
    config: &FeatureConfig,
    on_done: &(dyn Fn(&str, &CacheOutcome) + Sync),
) -> Result<Vec<SessionFeatures>, TrainError> {
    let cache_dir = config.cache_dir_for(dataset.root());
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<SessionFeatures, TrainError>>>> =
        Mutex::new((0..entries.len()).map(|_| None).collect());
    let threads = config.threads.clamp(1, entries.len().max(1));
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    let Some(entry) = entries.get(i) else { break };
                    let r = load_session(&dataset.path_of(entry), cache_dir.as_deref(), config);
                    if let Ok((_, outcome)) = &r {
                        on_done(&entry.file, outcome);
                    }
                    if let Ok(mut all) = results.lock() {
                        all[i] = Some(r.map(|(f, _)| f));
                    }
                }
            });
        }
    });
    let all = results.into_inner().map_err(|_| TrainError::Internal("a feature thread panicked".into()))?;
    all.into_iter().map(|r| r.unwrap_or_else(|| Err(TrainError::Internal("a feature thread stopped".into())))).collect()
}

/// The ground-truth rotation as a quaternion `[w, x, y, z]` and position of a pose, for tensors.
pub fn pose_to_array(p: &Pose) -> [f64; 7] {
    let t = p.translation.vector;
    let q: &UnitQuaternion<f64> = &p.rotation;
    [t.x, t.y, t.z, q.w, q.i, q.j, q.k]
}

/// The pose of a 7-vector `[x, y, z, w, qx, qy, qz]` (quaternion normalised); `None` if it is
/// not finite or the quaternion is zero.
pub fn pose_from_array(v: &[f64]) -> Option<Pose> {
    if v.len() < 7 || !v.iter().all(|x| x.is_finite()) {
        return None;
    }
    let q = capsule_geometry::quat_from_wxyz(v[3], v[4], v[5], v[6])?;
    Some(Pose::from_parts(Translation3::new(v[0], v[1], v[2]), q))
}

/// Whether `event` lies beyond `limit_ns` after the first timed event (`first_ns`, set on the
/// first call): how a `--seconds` limit cuts a session, the same for extraction and cache upgrade.
pub(crate) fn beyond_limit(event: &SessionEvent, limit_ns: Option<u64>, first_ns: &mut Option<u64>) -> bool {
    let ts = match event {
        SessionEvent::Frame(f) => Some(f.timestamp_ns),
        SessionEvent::Hall(h) => Some(h.timestamp_ns),
        SessionEvent::CameraTruth { timestamp_ns, .. } => Some(*timestamp_ns),
        _ => None,
    };
    match (limit_ns, ts) {
        (Some(limit), Some(ts)) => ts.saturating_sub(*first_ns.get_or_insert(ts)) > limit,
        _ => false,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used)]
    use std::collections::BTreeMap;

    use capsule_proto::v1;
    use capsule_record::{SessionHeader, SessionWriter, pose_to_proto};

    use super::*;

    fn texture(w: u32, h: u32, dx: f64) -> Vec<u8> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - dx, (i / w) as f64);
                (128.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos() + 30.0 * (x * 0.07 + y * 0.05).sin()) as u8
            })
            .collect()
    }

    /// A small session file: a texture sliding 6 px per frame (a keyframe every few frames),
    /// ground truth per frame, and Hall samples of a 4x4 grid (all zero: the fits fail).
    pub(crate) fn write_session(path: &Path, frames: u64) {
        let sensors = (0..16)
            .map(|i| v1::Sensor {
                id: format!("s{i}"),
                position_m: Some(v1::Vector3 {
                    x: (i % 4) as f64 * 0.02 - 0.03,
                    y: (i / 4) as f64 * 0.02 - 0.03,
                    z: 0.0,
                }),
                orientation: None,
                axes: vec![v1::SensorAxis::Z as i32],
                gain: vec![],
                offset_t: vec![],
            })
            .collect();
        let hand_eye = Pose::from_parts(Translation3::new(0.0, 0.0, -0.012), UnitQuaternion::identity());
        let header = SessionHeader {
            camera: v1::CameraDescription {
                name: "test".into(),
                width: 160,
                height: 120,
                frame_rate_hz: 30.0,
                camera_from_magnet: Some(pose_to_proto(0, &hand_eye)),
                ..Default::default()
            },
            sensor_layout: v1::SensorLayout { name: "grid".into(), sensors, ..Default::default() },
            coil_layout: v1::CoilLayout::default(),
            magnet: v1::MagnetDescription { moment_am2: 0.1, fit_moment: false },
            metadata: BTreeMap::new(),
        };
        let mut w = SessionWriter::create(path, &header).unwrap();
        for i in 0..frames {
            let ts = i * 33_333_333;
            for k in 0..3 {
                let hs = ts + k * 11_111_111;
                w.write_hall(&v1::HallSample {
                    sequence: i * 3 + k,
                    timestamp_ns: hs,
                    values_t: vec![0.0; 16],
                    coil_currents_a: vec![],
                    layout: None,
                })
                .unwrap();
                if k == 0 {
                    w.write_frame(&v1::Frame {
                        sequence: i,
                        timestamp_ns: ts,
                        encoding: v1::FrameEncoding::RawGray8 as i32,
                        width: 160,
                        height: 120,
                        data: texture(160, 120, 6.0 * i as f64),
                    })
                    .unwrap();
                }
                let pose = Pose::from_parts(
                    Translation3::new(0.001 * hs as f64 * 1e-9, 0.0, 0.05),
                    UnitQuaternion::identity(),
                );
                w.write_camera_truth(hs, &pose).unwrap();
            }
        }
        w.finish().unwrap();
    }

    #[test]
    fn corrupt_or_stale_cache_files_are_recomputed() {
        let dir = std::env::temp_dir().join(format!("capsule-train-cache-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let session = dir.join("s.mcap");
        write_session(&session, 16);
        let config = FeatureConfig::new(16, 12);
        let cache = dir.join("cache");
        let (first, outcome) = load_session(&session, Some(&cache), &config).unwrap();
        assert_eq!(outcome, CacheOutcome::Computed);
        assert!(first.keyframes.len() >= 3, "{} keyframes", first.keyframes.len());
        assert!(first.keyframes[1..].iter().all(|k| k.flow.len() == 2 * 16 * 12));
        assert_eq!(first.magnetic.len(), 48);
        assert!(
            (first.keyframes[1].truth.translation.x - 0.001 * first.keyframes[1].timestamp_ns as f64 * 1e-9).abs()
                < 1e-12
        );
        let (again, outcome) = load_session(&session, Some(&cache), &config).unwrap();
        assert_eq!((outcome, &again), (CacheOutcome::Hit, &first));

        // Flip one byte in the middle of the file: the checksum catches it.
        let file = cache_path(&cache, "s.mcap");
        let mut bytes = std::fs::read(&file).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x40;
        std::fs::write(&file, &bytes).unwrap();
        let (recomputed, outcome) = load_session(&session, Some(&cache), &config).unwrap();
        assert!(matches!(&outcome, CacheOutcome::Recomputed(r) if r.contains("checksum")), "{outcome:?}");
        assert_eq!(recomputed, first);
        // Truncated and garbage files too.
        std::fs::write(&file, &bytes[..100]).unwrap();
        assert!(matches!(load_session(&session, Some(&cache), &config).unwrap().1, CacheOutcome::Recomputed(_)));
        std::fs::write(&file, b"not a cache").unwrap();
        assert!(matches!(load_session(&session, Some(&cache), &config).unwrap().1, CacheOutcome::Recomputed(_)));
        assert_eq!(load_session(&session, Some(&cache), &config).unwrap().1, CacheOutcome::Hit);

        // A session file with a new modification time makes the entry stale.
        let f = std::fs::File::options().write(true).open(&session).unwrap();
        f.set_modified(std::time::SystemTime::now() + std::time::Duration::from_secs(5)).unwrap();
        drop(f);
        let (_, outcome) = load_session(&session, Some(&cache), &config).unwrap();
        assert!(matches!(&outcome, CacheOutcome::Recomputed(r) if r.contains("stale")), "{outcome:?}");
        // Another network input size is another configuration.
        let other = FeatureConfig::new(8, 6);
        assert_ne!(other.config_hash().unwrap(), config.config_hash().unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The cache key of the default bundles' configuration (80x60, threshold 8 px, whole
    /// sessions), as computed before the preprocessing and solver defaults moved into the domain
    /// crates: a cache made before still hits, and one made before the localizer self-calibrated
    /// is recognised (its fits are redone, its frames kept).
    #[test]
    fn the_cache_key_without_self_calibration_is_unchanged() {
        let config = FeatureConfig { keyframe_threshold_px: 8.0, ..FeatureConfig::new(80, 60) };
        assert_eq!(
            config.pipeline_description().unwrap(),
            "PipelineConfig { enhance: Some(EnhanceParams { frangi: FrangiParams { sigmas: [4.0, 8.0], alpha: 0.5, beta: 0.5, gamma: None, black_ridges: true, border: Reflect, downsample_from: Some(2.0) }, strength: 0.5, threads: 1 }), enhance_at: FlowResolution, flow: FarnebackParams { pyr_scale: 0.5, levels: 5, winsize: 13, iterations: 10, poly_n: 5, poly_sigma: 1.1, gaussian_window: false }, decision_flow: FarnebackParams { pyr_scale: 0.5, levels: 5, winsize: 13, iterations: 10, poly_n: 5, poly_sigma: 1.1, gaussian_window: false }, decision_reduction: 4, flow_reduction: 4, tau: 8.0, quantize: QuantizeParams { bins: 1024, range: None, output_size: Some((80, 60)) }, max_pixels: 2073600 }"
        );
        let before = SolverSettings { self_calibrate: false, ..SolverSettings::default() };
        assert_eq!(
            solver_description(&before),
            "SolverDefaults { differentiate: false, max_residual_rms_t: None, workspace_min_m: [-0.05, -0.05, 0.03], workspace_max_m: [0.05, 0.05, 0.09], max_iterations: 300 }"
        );
        assert!(solver_description(&SolverSettings::default()).contains("self_calibrate"));
        let hex: String =
            config.config_hash_before_self_calibration().unwrap().iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(hex, "ff1245c89995095e1c5e81829b2abf1c024ac6a04271b8882e6f27342a896287");
    }

    #[test]
    fn encode_decode_round_trip() {
        let s = crate::synthetic::session("x.mcap", 5, 4, 3, 7);
        let key = CacheKey { config_hash: [7; 32], source_len: 10, source_mtime_ns: 11 };
        let bytes = encode(&s, &key);
        assert_eq!(decode(&bytes, &key).unwrap(), s);
        let other = CacheKey { source_len: 12, ..key };
        assert!(decode(&bytes, &other).unwrap_err().contains("stale"));
        assert!(s.magnetic.iter().all(|m| m.uncertainty.is_some()));
    }

    /// A version-2 file (fits without status or covariance) keeps its frames' features and gets
    /// its fits recomputed from the Hall samples, then hits as version 3.
    #[test]
    fn a_version_2_cache_file_is_upgraded() {
        let dir = std::env::temp_dir().join(format!("capsule-train-cache-v2-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let session = dir.join("s.mcap");
        write_session(&session, 8);
        let config = FeatureConfig::new(16, 12);
        let cache = dir.join("cache");
        let (first, _) = load_session(&session, Some(&cache), &config).unwrap();
        // Write it as version 2 did: the fits' last two fields absent.
        let key = CacheKey::of(&session, &config).unwrap();
        let v3 = encode(&first, &key);
        let body = &v3[..v3.len() - 32];
        let magnetic_at =
            body.len() - first.magnetic.iter().map(|m| 57 + 2 + m.uncertainty.map_or(0, |_| 31 * 8)).sum::<usize>();
        let mut v2 = body[..magnetic_at].to_vec();
        v2[8..12].copy_from_slice(&CACHE_FORMAT_V2.to_le_bytes());
        let mut at = magnetic_at;
        for m in &first.magnetic {
            v2.extend_from_slice(&body[at..at + 57]);
            at += 57 + 2 + m.uncertainty.map_or(0, |_| 31 * 8);
        }
        let digest: [u8; 32] = Sha256::digest(&v2).into();
        v2.extend_from_slice(&digest);
        let file = cache_path(&cache, "s.mcap");
        std::fs::write(&file, &v2).unwrap();
        let (upgraded, outcome) = load_session(&session, Some(&cache), &config).unwrap();
        assert_eq!((outcome, &upgraded), (CacheOutcome::Upgraded, &first));
        assert_eq!(load_session(&session, Some(&cache), &config).unwrap().1, CacheOutcome::Hit);
        std::fs::remove_dir_all(&dir).unwrap();
    }
    /// A file written before the localizer self-calibrated keeps its frames' features and gets
    /// today's fits; a file of another configuration is recomputed whole.
    #[test]
    fn a_cache_file_from_before_self_calibration_gets_todays_fits() {
        let dir = std::env::temp_dir().join(format!("capsule-train-cache-selfcal-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let session = dir.join("s.mcap");
        write_session(&session, 8);
        let config = FeatureConfig::new(16, 12);
        let cache = dir.join("cache");
        let (today, _) = load_session(&session, Some(&cache), &config).unwrap();
        let key = CacheKey::of(&session, &config).unwrap();
        let old_key = CacheKey { config_hash: config.config_hash_before_self_calibration().unwrap(), ..key };
        assert_ne!(old_key, key, "the self-calibration is part of the key");
        // Yesterday's file: same frames, fits marked so that a kept fit would show.
        let mut old = today.clone();
        for m in &mut old.magnetic {
            m.position[0] += 1.0;
        }
        let file = cache_path(&cache, "s.mcap");
        std::fs::write(&file, encode(&old, &old_key)).unwrap();
        let (upgraded, outcome) = load_session(&session, Some(&cache), &config).unwrap();
        assert_eq!((outcome, &upgraded), (CacheOutcome::Upgraded, &today));
        assert_eq!(load_session(&session, Some(&cache), &config).unwrap().1, CacheOutcome::Hit);
        // Another configuration altogether is not taken for yesterday's.
        let other = CacheKey { config_hash: [7; 32], ..key };
        std::fs::write(&file, encode(&old, &other)).unwrap();
        assert!(matches!(load_session(&session, Some(&cache), &config).unwrap().1, CacheOutcome::Recomputed(_)));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
