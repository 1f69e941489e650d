//! The service's typed configuration: clap derive with `env` fallbacks, defaults as constants.
//!
//! [`PipelineDefaults`] are what a stream gets for every field its `PreprocessConfig` leaves out
//! (or for all of them when the stream sends no config).

use capsule_service::ServerArgs;
use capsule_vision::settings as vision;
use capsule_vision::{FarnebackParams, FarnebackSettings, PreprocessSettings};

/// Default per-frame CPU deadline, milliseconds: some 200x the ~10 ms of CPU a default frame
/// costs (BENCHMARKS.md), so that only a pathological frame meets it.
pub const DEFAULT_FRAME_CPU_DEADLINE_MS: u64 = 2_000;
/// Default keyframe threshold on the mean flow magnitude, pixels (the paper's 20 px).
pub const DEFAULT_KEYFRAME_THRESHOLD_PX: f64 = vision::DEFAULT_KEYFRAME_THRESHOLD_PX;
/// Default network input width after reduction, pixels.
pub const DEFAULT_OUTPUT_WIDTH: u32 = vision::DEFAULT_OUTPUT_WIDTH;
/// Default network input height after reduction, pixels.
pub const DEFAULT_OUTPUT_HEIGHT: u32 = vision::DEFAULT_OUTPUT_HEIGHT;
/// Default number of quantization bins (the paper's 1024).
pub const DEFAULT_BINS: u32 = vision::DEFAULT_BINS;
/// Default Frangi scales of the vessel enhancement, full-resolution pixels.
pub const DEFAULT_VESSEL_SIGMAS_PX: [f64; 2] = vision::DEFAULT_VESSEL_SIGMAS_PX;
/// Default resolution of the vessel enhancement: the flow's (reduced frames).
pub const DEFAULT_VESSEL_RESOLUTION: VesselResolution = VesselResolution::Flow;
/// Default strength of the vessel enhancement.
pub const DEFAULT_VESSEL_GAIN: f64 = vision::DEFAULT_VESSEL_GAIN;
/// Default reduction of frames for the keyframe decision.
pub const DEFAULT_DECISION_REDUCTION: u32 = vision::DEFAULT_DECISION_REDUCTION;
/// Default reduction of frames for the keyframe flow.
pub const DEFAULT_FLOW_REDUCTION: u32 = vision::DEFAULT_FLOW_REDUCTION;
/// Default Farneback parameters: OpenCV's class defaults.
pub const DEFAULT_FARNEBACK: FarnebackParams = vision::DEFAULT_FARNEBACK;
/// Default largest frame accepted, pixels (width x height): 1920x1080.
pub const DEFAULT_MAX_FRAME_PIXELS: u64 = vision::DEFAULT_MAX_FRAME_PIXELS;
/// Default cap on concurrent `Process` streams (the whole service); beyond it
/// `RESOURCE_EXHAUSTED`. Each stream keeps its reference keyframe's pyramids (about 10 MB at
/// 640x480).
pub const DEFAULT_MAX_STREAMS: usize = 16;
/// Default capacity of each stream's response queue (results computed but not yet sent). When
/// it is full the stream stops reading frames, so HTTP/2 flow control slows a fast client.
pub const DEFAULT_QUEUE_DEPTH: usize = 4;
/// Default number of frames processed at once over all streams (0: one per core).
pub const DEFAULT_CPU_JOBS: usize = 0;
/// Default time a `Process` stream may go without a message, milliseconds (0: no limit).
pub const DEFAULT_IDLE_TIMEOUT_MS: u64 = capsule_service::stream::DEFAULT_IDLE_TIMEOUT_MS;

/// Largest accepted network input side, pixels.
pub const MAX_OUTPUT_SIDE: u32 = vision::MAX_OUTPUT_SIDE;

/// Where the vessel enhancement runs (`capsule_vision::EnhanceAt`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum VesselResolution {
    /// On each reduced frame the flow is computed on, sigmas divided by the reduction (fast).
    Flow,
    /// On the decoded frame before any reduction (the paper's order; about 10 ms a 640x480
    /// frame with sigmas 1-4).
    Full,
}

impl VesselResolution {
    /// The domain value.
    pub fn domain(self) -> capsule_vision::VesselResolution {
        match self {
            Self::Flow => capsule_vision::VesselResolution::Flow,
            Self::Full => capsule_vision::VesselResolution::Full,
        }
    }
}

impl std::fmt::Display for VesselResolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Flow => "flow",
            Self::Full => "full",
        })
    }
}

/// Per-stream pipeline defaults: flags over the domain defaults of
/// [`capsule_vision::settings`] ([`PipelineDefaults::settings`] is their domain form), plus the
/// frame-size limit, which stays the service's.
#[derive(Debug, Clone, PartialEq, clap::Args)]
pub struct PipelineDefaults {
    /// Keyframe threshold on the mean flow magnitude to the reference keyframe, pixels.
    #[arg(long, env = "PREPROCESS_KEYFRAME_THRESHOLD_PX", default_value_t = DEFAULT_KEYFRAME_THRESHOLD_PX)]
    pub keyframe_threshold_px: f64,
    /// Network input width after reduction, pixels.
    #[arg(long, env = "PREPROCESS_OUTPUT_WIDTH", default_value_t = DEFAULT_OUTPUT_WIDTH)]
    pub output_width: u32,
    /// Network input height after reduction, pixels.
    #[arg(long, env = "PREPROCESS_OUTPUT_HEIGHT", default_value_t = DEFAULT_OUTPUT_HEIGHT)]
    pub output_height: u32,
    /// Quantization bins over [-diagonal, +diagonal].
    #[arg(long, env = "PREPROCESS_BINS", default_value_t = DEFAULT_BINS)]
    pub bins: u32,
    /// Frangi scales of the vessel enhancement, full-resolution pixels, comma-separated (on
    /// reduced frames each must be at least half a reduced pixel).
    #[arg(long, env = "PREPROCESS_VESSEL_SIGMAS_PX", value_delimiter = ',', num_args = 1..,
          default_values_t = DEFAULT_VESSEL_SIGMAS_PX)]
    pub vessel_sigmas_px: Vec<f64>,
    /// Strength of the vessel enhancement; 0 disables it.
    #[arg(long, env = "PREPROCESS_VESSEL_GAIN", default_value_t = DEFAULT_VESSEL_GAIN)]
    pub vessel_gain: f64,
    /// Where the vessel enhancement runs: `flow` (the reduced frames the flow is computed on)
    /// or `full` (the decoded frame). A model must be served with the value it was trained with.
    #[arg(long, env = "PREPROCESS_VESSEL_RESOLUTION", value_enum, default_value_t = DEFAULT_VESSEL_RESOLUTION)]
    pub vessel_resolution: VesselResolution,
    /// Integer reduction of frames for the keyframe decision (1: the paper's full-resolution
    /// decision).
    #[arg(long, env = "PREPROCESS_DECISION_REDUCTION", default_value_t = DEFAULT_DECISION_REDUCTION)]
    pub decision_reduction: u32,
    /// Integer reduction of frames for the keyframe flow the network sees (1: full
    /// resolution; equal to the decision's: the decision flow is reused). Displacements are in
    /// full-resolution pixels either way. A model must be served with the value it was trained
    /// with.
    #[arg(long, env = "PREPROCESS_FLOW_REDUCTION", default_value_t = DEFAULT_FLOW_REDUCTION)]
    pub flow_reduction: u32,
    /// Largest accepted frame, pixels (width x height); larger frames are rejected in-band.
    #[arg(long, env = "PREPROCESS_MAX_FRAME_PIXELS", default_value_t = DEFAULT_MAX_FRAME_PIXELS)]
    pub max_frame_pixels: u64,
    /// Farneback parameters (not flags: OpenCV's class defaults unless built in code).
    #[arg(skip = DEFAULT_FARNEBACK)]
    pub farneback: FarnebackParams,
    /// The classical VO of streams that ask for it (`classical_vo`, the `ekf-vo` model): track
    /// every N-th frame only, 1..=10 (1: every frame, the default). 2 saves 9-31 % of an
    /// `ekf-vo` session's CPU (measured through the deployment) for a larger rotation error (BENCHMARKS.md,
    /// "The classical VO in the served default": validation split 0.61 -> 0.84 deg, translation
    /// unchanged); an operator's trade of accuracy for sessions per core.
    #[arg(long, env = "PREPROCESS_VO_FRAME_STRIDE", default_value_t = 1)]
    pub vo_frame_stride: u32,
    /// The classical VO: most corners detected at a (re)start, 100..=4000 (default 400; at least
    /// the 100 tracks below which the VO forces a keyframe and detects again).
    #[arg(long, env = "PREPROCESS_VO_MAX_CORNERS", default_value_t = DEFAULT_VO_MAX_CORNERS)]
    pub vo_max_corners: usize,
}

/// The classical VO's corner budget (capsule-vo's `VoConfig` default).
pub const DEFAULT_VO_MAX_CORNERS: usize = 400;

impl Default for PipelineDefaults {
    fn default() -> Self {
        Self {
            keyframe_threshold_px: DEFAULT_KEYFRAME_THRESHOLD_PX,
            output_width: DEFAULT_OUTPUT_WIDTH,
            output_height: DEFAULT_OUTPUT_HEIGHT,
            bins: DEFAULT_BINS,
            vessel_sigmas_px: DEFAULT_VESSEL_SIGMAS_PX.to_vec(),
            vessel_gain: DEFAULT_VESSEL_GAIN,
            vessel_resolution: DEFAULT_VESSEL_RESOLUTION,
            decision_reduction: DEFAULT_DECISION_REDUCTION,
            flow_reduction: DEFAULT_FLOW_REDUCTION,
            max_frame_pixels: DEFAULT_MAX_FRAME_PIXELS,
            farneback: DEFAULT_FARNEBACK,
            vo_frame_stride: 1,
            vo_max_corners: DEFAULT_VO_MAX_CORNERS,
        }
    }
}

impl PipelineDefaults {
    /// The classical VO's configuration these flags give, checked (an error names the flag).
    pub fn vo_config(&self) -> Result<capsule_vo::VoConfig, String> {
        let mut vo = capsule_vo::VoConfig::default();
        if !(1..=10).contains(&self.vo_frame_stride) {
            return Err(format!("--vo-frame-stride {} is not in 1..=10", self.vo_frame_stride));
        }
        let least = vo.min_tracks.max(8);
        if !(least..=4000).contains(&self.vo_max_corners) {
            return Err(format!(
                "--vo-max-corners {} is not in {least}..=4000 (fewer corners than the VO's {} tracks would make \
                 every frame a keyframe)",
                self.vo_max_corners, vo.min_tracks
            ));
        }
        vo.frame_stride = self.vo_frame_stride;
        vo.corners.max_corners = self.vo_max_corners;
        vo.validate().map_err(|e| format!("classical VO: {e}"))?;
        Ok(vo)
    }

    /// The domain settings these flags give (not yet checked: see
    /// [`PreprocessSettings::pipeline_config`]).
    pub fn settings(&self) -> PreprocessSettings {
        PreprocessSettings {
            keyframe_threshold_px: self.keyframe_threshold_px,
            output_width: self.output_width,
            output_height: self.output_height,
            bins: self.bins,
            vessel_sigmas_px: self.vessel_sigmas_px.clone(),
            vessel_gain: self.vessel_gain,
            vessel_resolution: self.vessel_resolution.domain(),
            flow_reduction: self.flow_reduction,
            decision_reduction: self.decision_reduction,
            farneback: FarnebackSettings::from_params(&self.farneback),
        }
    }
}

/// Everything `capsule-preprocess` is configured with.
#[derive(Debug, Clone, PartialEq, clap::Parser)]
#[command(name = "capsule-preprocess", version, about = "Preprocessing gRPC service (capsule.v1.Preprocess)")]
pub struct Config {
    #[command(flatten)]
    pub server: ServerArgs,
    /// Concurrent `Process` streams allowed; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "PREPROCESS_MAX_STREAMS", default_value_t = DEFAULT_MAX_STREAMS)]
    pub max_streams: usize,
    /// Results queued per stream before the stream stops reading frames.
    #[arg(long, env = "PREPROCESS_QUEUE_DEPTH", default_value_t = DEFAULT_QUEUE_DEPTH)]
    pub queue_depth: usize,
    /// Frames processed at once over all streams (0: one per core).
    #[arg(long, env = "PREPROCESS_CPU_JOBS", default_value_t = DEFAULT_CPU_JOBS)]
    pub cpu_jobs: usize,
    /// Time a `Process` stream may go without a message (the first one included), milliseconds;
    /// then it ends with DEADLINE_EXCEEDED and frees its slot (0: no limit).
    #[arg(long, env = "PREPROCESS_IDLE_TIMEOUT_MS", default_value_t = DEFAULT_IDLE_TIMEOUT_MS)]
    pub idle_timeout_ms: u64,
    /// CPU time one frame's work may take, milliseconds: past it the work stops and the frame is
    /// answered in-band with RESOURCE_EXHAUSTED `cpu_deadline`, the stream unchanged (0: none).
    #[arg(long, env = "PREPROCESS_FRAME_CPU_DEADLINE_MS", default_value_t = DEFAULT_FRAME_CPU_DEADLINE_MS)]
    pub frame_cpu_deadline_ms: u64,
    #[command(flatten)]
    pub pipeline: PipelineDefaults,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            server: ServerArgs::default(),
            max_streams: DEFAULT_MAX_STREAMS,
            queue_depth: DEFAULT_QUEUE_DEPTH,
            cpu_jobs: DEFAULT_CPU_JOBS,
            idle_timeout_ms: DEFAULT_IDLE_TIMEOUT_MS,
            frame_cpu_deadline_ms: DEFAULT_FRAME_CPU_DEADLINE_MS,
            pipeline: PipelineDefaults::default(),
        }
    }
}

impl Config {
    /// Loopback, any free port, metrics on: what tests use.
    pub fn for_tests() -> Self {
        Self { server: ServerArgs::loopback_any_port(true), ..Self::default() }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use clap::Parser as _;

    use super::*;

    #[test]
    fn the_vo_flags_configure_the_classical_vo_and_bad_values_are_refused_by_name() {
        let c = Config::try_parse_from(["capsule-preprocess", "--vo-frame-stride", "2", "--vo-max-corners", "200"])
            .unwrap();
        let vo = c.pipeline.vo_config().unwrap();
        assert_eq!((vo.frame_stride, vo.corners.max_corners), (2, 200));
        assert_eq!(PipelineDefaults::default().vo_config().unwrap(), capsule_vo::VoConfig::default());
        for (flag, value) in [
            ("--vo-frame-stride", "0"),
            ("--vo-frame-stride", "11"),
            ("--vo-max-corners", "4"),
            ("--vo-max-corners", "99"),
        ] {
            let c = Config::try_parse_from(["capsule-preprocess", flag, value]).unwrap();
            assert!(c.pipeline.vo_config().unwrap_err().contains(flag), "{flag} {value}");
        }
    }

    #[test]
    fn defaults_match_the_constants() {
        let parsed = Config::try_parse_from(["capsule-preprocess"]).unwrap();
        assert_eq!(parsed, Config::default());
        assert_eq!(parsed.pipeline.settings(), PreprocessSettings::default());
        let parsed = Config::try_parse_from([
            "capsule-preprocess",
            "--keyframe-threshold-px",
            "12.5",
            "--vessel-sigmas-px",
            "1,2",
            "--max-streams",
            "3",
            "--vessel-resolution",
            "full",
            "--idle-timeout-ms",
            "250",
        ])
        .unwrap();
        assert_eq!(parsed.idle_timeout_ms, 250);
        assert_eq!(parsed.pipeline.vessel_resolution, VesselResolution::Full);
        assert_eq!(parsed.pipeline.keyframe_threshold_px, 12.5);
        assert_eq!(parsed.pipeline.vessel_sigmas_px, vec![1.0, 2.0]);
        assert_eq!(parsed.max_streams, 3);
    }
}
