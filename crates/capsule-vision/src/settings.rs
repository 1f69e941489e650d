//! The one domain form of a stream's preprocessing: [`PreprocessSettings`], every field that
//! shapes the features (what a model's manifest records as `training.preprocess`, with serde),
//! its defaults as named constants, and [`PreprocessSettings::pipeline_config`], which checks
//! it and builds the [`PipelineConfig`] the [`crate::Pipeline`] runs.
//!
//! The wire's `capsule.v1.PreprocessConfig` (fields absent or present over a service's
//! defaults) maps to it in `capsule-wire`; the preprocessing service's clap flags only wrap
//! these defaults.

use serde::{Deserialize, Serialize};

use crate::error::VisionError;
use crate::farneback::FarnebackParams;
use crate::frangi::{EnhanceParams, FrangiParams};
use crate::pipeline::{EnhanceAt, PipelineConfig};
use crate::quantize::QuantizeParams;

/// Default keyframe threshold on the mean flow magnitude, pixels (the paper's 20 px).
pub const DEFAULT_KEYFRAME_THRESHOLD_PX: f64 = crate::keyframe::DEFAULT_TAU;
/// Default network input width after reduction, pixels (640x480 frames reduced 4x).
pub const DEFAULT_OUTPUT_WIDTH: u32 = 160;
/// Default network input height after reduction, pixels.
pub const DEFAULT_OUTPUT_HEIGHT: u32 = 120;
/// Default number of quantization bins (the paper's 1024).
pub const DEFAULT_BINS: u32 = crate::quantize::DEFAULT_BINS;
/// Default Frangi scales of the vessel enhancement, full-resolution pixels: 1 and 2 pixels of
/// the 4x-reduced frames the enhancement runs on by default ([`DEFAULT_VESSEL_RESOLUTION`]).
/// At full resolution, scikit-image's `range(1, 5)` is the usual choice.
pub const DEFAULT_VESSEL_SIGMAS_PX: [f64; 2] = crate::pipeline::DEFAULT_REDUCED_VESSEL_SIGMAS_PX;
/// Default resolution of the vessel enhancement: the flow's (reduced frames).
pub const DEFAULT_VESSEL_RESOLUTION: VesselResolution = VesselResolution::Flow;
/// Default strength of the vessel enhancement (`k` of [`crate::enhance_vessels`]).
pub const DEFAULT_VESSEL_GAIN: f64 = 0.5;
/// Default reduction of frames for the keyframe decision (see [`crate::pipeline`]).
pub const DEFAULT_DECISION_REDUCTION: u32 = 4;
/// Default reduction of frames for the keyframe flow (equal to the decision's: one flow per
/// keyframe; the network input is 80x60).
pub const DEFAULT_FLOW_REDUCTION: u32 = 4;
/// Default Farneback parameters: OpenCV's class defaults.
pub const DEFAULT_FARNEBACK: FarnebackParams = FarnebackParams::OPENCV_DEFAULTS;
/// Default largest frame accepted, pixels (width x height): 1920x1080.
pub const DEFAULT_MAX_FRAME_PIXELS: u64 = 1920 * 1080;
/// Largest accepted network input side, pixels.
pub const MAX_OUTPUT_SIDE: u32 = 4096;
/// Largest accepted frame reduction.
pub const MAX_REDUCTION: u32 = 64;
/// Most Frangi scales a configuration may list (`vessel_sigmas_px`).
pub const MAX_VESSEL_SIGMAS: usize = 64;
/// Largest estimated Farneback work per frame ([`flow_work`]), in box-window pixel-iterations:
/// about ten times that of OpenCV's default parameters on unreduced 1920x1080 frames (3.7e7),
/// a few seconds of CPU a frame. Each parameter is bounded on its own
/// ([`FarnebackParams::validate`]), but not their product: `pyr_scale` 0.99 with 32 levels and
/// 1000 iterations would take hours a frame.
pub const MAX_FLOW_WORK_PER_FRAME: f64 = 4.0e8;

/// The estimated work of one Farneback flow between frames of `pixels` pixels, in box-window
/// pixel-iterations (one pixel through one iteration with a box window, about 20 ns here):
/// every pyramid level's area (`pixels * pyr_scale^(2k)`, `k = 0..=levels`; an upper bound, the
/// pyramid may stop earlier at 32 pixels) times the iterations, each costing one unit with a
/// box window and `1 + winsize / 4` with a Gaussian one (a separable blur of five planes), plus
/// the polynomial expansion of each level (nine separable passes of `2 poly_n + 1` taps).
pub fn flow_work(p: &FarnebackParams, pixels: f64) -> f64 {
    let s2 = p.pyr_scale * p.pyr_scale;
    let mut area = 0.0;
    let mut level = 1.0;
    for _ in 0..=p.levels {
        area += level;
        level *= s2;
    }
    let window = if p.gaussian_window { 1.0 + p.winsize as f64 / 4.0 } else { 1.0 };
    let expansion = 9.0 * (2 * p.poly_n + 1) as f64 / 40.0;
    pixels * area * (p.iterations as f64 * window + expansion)
}

/// Where the vessel enhancement runs ([`EnhanceAt`]); serialized `"flow"` / `"full"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VesselResolution {
    /// On each reduced frame the flow is computed on, sigmas divided by the reduction (fast).
    Flow,
    /// On the decoded frame before any reduction (the paper's order).
    Full,
}

impl VesselResolution {
    /// The pipeline's form.
    pub fn enhance_at(self) -> EnhanceAt {
        match self {
            Self::Flow => EnhanceAt::FlowResolution,
            Self::Full => EnhanceAt::FullResolution,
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

/// Farneback parameters as recorded (OpenCV's meanings; integers as on the wire).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FarnebackSettings {
    pub pyr_scale: f64,
    pub levels: u32,
    pub winsize: u32,
    pub iterations: u32,
    pub poly_n: u32,
    pub poly_sigma: f64,
    pub gaussian_window: bool,
}

impl FarnebackSettings {
    /// The recorded form of `p` (sizes beyond `u32` saturate; validation refuses them anyway).
    pub fn from_params(p: &FarnebackParams) -> Self {
        let n = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        Self {
            pyr_scale: p.pyr_scale,
            levels: n(p.levels),
            winsize: n(p.winsize),
            iterations: n(p.iterations),
            poly_n: n(p.poly_n),
            poly_sigma: p.poly_sigma,
            gaussian_window: p.gaussian_window,
        }
    }

    /// The flow's parameters (not validated).
    pub fn params(&self) -> FarnebackParams {
        FarnebackParams {
            pyr_scale: self.pyr_scale,
            levels: self.levels as usize,
            winsize: self.winsize as usize,
            iterations: self.iterations as usize,
            poly_n: self.poly_n as usize,
            poly_sigma: self.poly_sigma,
            gaussian_window: self.gaussian_window,
        }
    }
}

impl Default for FarnebackSettings {
    fn default() -> Self {
        Self::from_params(&DEFAULT_FARNEBACK)
    }
}

/// A complete preprocessing configuration: every field that shapes the features. The field
/// order and names are the manifest's `training.preprocess` (do not reorder).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreprocessSettings {
    /// Keyframe threshold on the mean flow magnitude to the reference keyframe, pixels.
    pub keyframe_threshold_px: f64,
    /// Network input width after reduction, pixels.
    pub output_width: u32,
    /// Network input height after reduction, pixels.
    pub output_height: u32,
    /// Quantization bins over [-diagonal, +diagonal].
    pub bins: u32,
    /// Frangi scales of the vessel enhancement, full-resolution pixels.
    pub vessel_sigmas_px: Vec<f64>,
    /// Strength of the vessel enhancement; 0 disables it.
    pub vessel_gain: f64,
    /// Where the vessel enhancement runs.
    pub vessel_resolution: VesselResolution,
    /// Integer reduction of frames for the keyframe flow.
    pub flow_reduction: u32,
    /// Integer reduction of frames for the keyframe decision.
    pub decision_reduction: u32,
    /// Farneback parameters of both flows.
    pub farneback: FarnebackSettings,
}

impl Default for PreprocessSettings {
    fn default() -> Self {
        Self {
            keyframe_threshold_px: DEFAULT_KEYFRAME_THRESHOLD_PX,
            output_width: DEFAULT_OUTPUT_WIDTH,
            output_height: DEFAULT_OUTPUT_HEIGHT,
            bins: DEFAULT_BINS,
            vessel_sigmas_px: DEFAULT_VESSEL_SIGMAS_PX.to_vec(),
            vessel_gain: DEFAULT_VESSEL_GAIN,
            vessel_resolution: DEFAULT_VESSEL_RESOLUTION,
            flow_reduction: DEFAULT_FLOW_REDUCTION,
            decision_reduction: DEFAULT_DECISION_REDUCTION,
            farneback: FarnebackSettings::default(),
        }
    }
}

fn output_side(name: &str, value: u32) -> Result<usize, String> {
    if value == 0 || value > MAX_OUTPUT_SIDE {
        return Err(format!("{name} {value} is not in 1..={MAX_OUTPUT_SIDE} pixels"));
    }
    Ok(value as usize)
}

fn reduction(name: &str, value: u32) -> Result<usize, String> {
    if value == 0 || value > MAX_REDUCTION {
        return Err(format!("{name} {value} is not in 1..={MAX_REDUCTION}"));
    }
    Ok(value as usize)
}

impl PreprocessSettings {
    /// Checks every field and builds the pipeline (frames up to `max_frame_pixels`). Errors are
    /// sentences naming the field (`bins 1 is not in 2..=65536`).
    pub fn pipeline_config(&self, max_frame_pixels: u64) -> Result<PipelineConfig, String> {
        let tau = self.keyframe_threshold_px;
        if !(tau.is_finite() && tau >= 0.0) {
            return Err(format!("keyframe_threshold_px {tau} must be finite and >= 0"));
        }
        let width = output_side("output_width", self.output_width)?;
        let height = output_side("output_height", self.output_height)?;
        let bins = self.bins;
        if !(2..=65536).contains(&bins) {
            return Err(format!("bins {bins} is not in 2..=65536"));
        }
        let gain = self.vessel_gain;
        if !(gain.is_finite() && gain >= 0.0) {
            return Err(format!("vessel_gain {gain} must be finite and >= 0 (0 disables the enhancement)"));
        }
        let sigmas = self.vessel_sigmas_px.len();
        if sigmas > MAX_VESSEL_SIGMAS {
            // Checked first: the message must not repeat a list this long.
            return Err(format!("vessel_sigmas_px lists {sigmas} scales; the limit is {MAX_VESSEL_SIGMAS}"));
        }
        let base = EnhanceParams::default();
        let frangi = FrangiParams { sigmas: self.vessel_sigmas_px.clone(), ..base.frangi };
        frangi.validate().map_err(|e| match e {
            VisionError::InvalidParameter { reason, .. } => {
                format!("vessel_sigmas_px {:?}: {reason} (each in (0, 256] pixels)", frangi.sigmas)
            }
            other => format!("vessel_sigmas_px: {other}"),
        })?;
        // Narrowing to f32 is what the filter computes in; finite and >= 0 survives it.
        let enhance = (gain > 0.0).then_some(EnhanceParams { frangi, strength: gain as f32, ..base });
        let flow = self.farneback.params();
        flow.validate().map_err(|e| match e {
            VisionError::InvalidParameter { name, reason } => format!("farneback.{name} {reason}"),
            other => format!("farneback: {other}"),
        })?;
        let decision_reduction = reduction("decision_reduction", self.decision_reduction)?;
        let flow_reduction = reduction("flow_reduction", self.flow_reduction)?;
        if max_frame_pixels == 0 {
            return Err("max_frame_pixels must be positive".into());
        }
        // The combination: every frame gets a decision flow on frames reduced by
        // `decision_reduction`, a keyframe a second flow unless the reductions are equal (then
        // the decision's is reused); a stream may send frames of up to `max_frame_pixels`.
        let pixels = max_frame_pixels as f64;
        let reduced = |r: usize| pixels / (r * r) as f64;
        let mut work = flow_work(&flow, reduced(decision_reduction));
        if flow_reduction != decision_reduction {
            work += flow_work(&flow, reduced(flow_reduction));
        }
        if work > MAX_FLOW_WORK_PER_FRAME {
            let f = &self.farneback;
            return Err(format!(
                "farneback parameters pyr_scale {}, levels {}, iterations {}, winsize {}{}, poly_n {} with \
                 decision_reduction {decision_reduction} and flow_reduction {flow_reduction} on frames of up to \
                 {max_frame_pixels} pixels cost about {work:.1e} pixel-iterations a frame, more than the budget of \
                 {MAX_FLOW_WORK_PER_FRAME:.1e}: lower levels, pyr_scale or iterations (or winsize with a Gaussian \
                 window), or reduce the frames more",
                f.pyr_scale,
                f.levels,
                f.iterations,
                f.winsize,
                if f.gaussian_window { " (Gaussian window)" } else { "" },
                f.poly_n,
            ));
        }
        let config = PipelineConfig {
            enhance,
            enhance_at: self.vessel_resolution.enhance_at(),
            flow,
            decision_flow: flow,
            decision_reduction,
            flow_reduction,
            tau,
            quantize: QuantizeParams { bins, range: None, output_size: Some((width, height)) },
            max_pixels: usize::try_from(max_frame_pixels).unwrap_or(usize::MAX),
        };
        // What only the combination refuses (sigmas too small for the reduced frames the
        // enhancement runs on), named by the field that can fix it.
        config.validate().map_err(|e| match e {
            VisionError::InvalidParameter { name: "enhance.frangi.sigmas", reason } => {
                let sigmas = config.enhance.as_ref().map(|p| p.frangi.sigmas.clone()).unwrap_or_default();
                format!("vessel_sigmas_px {sigmas:?}: {reason}")
            }
            other => other.to_string(),
        })?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn defaults_build_the_pipelines_default() {
        let p = PreprocessSettings::default().pipeline_config(DEFAULT_MAX_FRAME_PIXELS).unwrap();
        assert_eq!(p.tau, 20.0);
        assert_eq!(p.quantize.output_size, Some((160, 120)));
        let d = PipelineConfig::default();
        assert_eq!((p.enhance, p.enhance_at, p.flow, p.decision_reduction), (d.enhance, d.enhance_at, d.flow, 4));
    }

    #[test]
    fn the_flow_work_of_a_combination_is_bounded() {
        let default = PreprocessSettings::default();
        // OpenCV's defaults on unreduced 1080p frames are within the budget, ten times over.
        let full = PreprocessSettings { decision_reduction: 1, flow_reduction: 1, ..default.clone() };
        let pixels = DEFAULT_MAX_FRAME_PIXELS as f64;
        let work = flow_work(&DEFAULT_FARNEBACK, pixels);
        assert!((3.0e7..4.0e7).contains(&work), "{work:e}");
        assert!(full.pipeline_config(DEFAULT_MAX_FRAME_PIXELS).is_ok());
        // Each parameter within its own range, the combination hours a frame.
        let farneback = FarnebackSettings { pyr_scale: 0.99, levels: 32, iterations: 1000, ..Default::default() };
        let costly = PreprocessSettings { farneback: farneback.clone(), ..default.clone() };
        assert!(farneback.params().validate().is_ok());
        let e = costly.pipeline_config(DEFAULT_MAX_FRAME_PIXELS).unwrap_err();
        assert!(e.starts_with("farneback parameters pyr_scale 0.99, levels 32, iterations 1000, winsize 13"), "{e}");
        assert!(e.contains("on frames of up to 2073600 pixels cost about 3.2e9"), "{e}");
        assert!(e.contains("more than the budget of 4.0e8"), "{e}");
        // The same on tiny frames is cheap, and so allowed.
        assert!(costly.pipeline_config(64 * 48).is_ok());
        // A Gaussian window's cost grows with its size.
        let wide = FarnebackSettings { winsize: 255, gaussian_window: true, iterations: 100, ..Default::default() };
        let e = PreprocessSettings { farneback: wide, ..default }.pipeline_config(DEFAULT_MAX_FRAME_PIXELS);
        assert!(e.unwrap_err().contains("winsize 255 (Gaussian window)"));
    }

    #[test]
    fn settings_serialize_as_manifests_record_them() {
        let json = serde_json::to_string(&PreprocessSettings::default()).unwrap();
        assert_eq!(
            json,
            "{\"keyframe_threshold_px\":20.0,\"output_width\":160,\"output_height\":120,\"bins\":1024,\
             \"vessel_sigmas_px\":[4.0,8.0],\"vessel_gain\":0.5,\"vessel_resolution\":\"flow\",\
             \"flow_reduction\":4,\"decision_reduction\":4,\"farneback\":{\"pyr_scale\":0.5,\"levels\":5,\
             \"winsize\":13,\"iterations\":10,\"poly_n\":5,\"poly_sigma\":1.1,\"gaussian_window\":false}}"
        );
    }
}
