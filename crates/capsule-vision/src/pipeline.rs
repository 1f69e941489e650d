//! The whole per-frame path of the preprocessing front end, for one stream: decode, vessel
//! enhancement, keyframe decision, flow between keyframes and quantisation.
//!
//! Keyframes follow the paper's five steps ([`crate::keyframe`]) with one speed-up: the
//! decision flow may be computed on frames reduced by [`PipelineConfig::decision_reduction`]
//! (area averaging), its mean magnitude multiplied back to full-resolution pixels; the
//! full-resolution flow is then computed only for keyframes, from the reference keyframe's
//! kept polynomial expansion. With a reduction of 1 the decision uses the full-resolution flow
//! itself, exactly as in the paper.
//!
//! Vessel enhancement may run at the flow's resolution ([`EnhanceAt::FlowResolution`], the
//! default): each frame is reduced first and the Frangi filter runs on the reduced frame, with
//! the sigmas (full-resolution pixels) divided by the reduction. The flow only resolves
//! structures a few reduced pixels wide, and filtering 16x fewer pixels makes the enhancement
//! about as cheap as the decoding; [`EnhanceAt::FullResolution`] enhances the frame as decoded
//! (the paper's order, about 10 ms a 640x480 frame) and then reduces it.
//!
//! The keyframe flow itself may be computed on reduced frames too
//! ([`PipelineConfig::flow_reduction`]; displacements multiplied back to full-resolution
//! pixels): the network sees the flow reduced to 80x60 anyway, and the full-resolution flow
//! (about 80 ms) dominated a keyframe's latency. When both reductions and both parameter sets
//! are equal, the decision flow of a keyframe is its keyframe flow (computed once).

use std::borrow::Cow;
use std::time::{Duration, Instant};

use crate::conv::resize_area;
use crate::error::{Result, VisionError, invalid};
use crate::farneback::{Farneback, FarnebackParams, PreparedFrame};
use crate::flow::FlowField;
use crate::frangi::{EnhanceParams, enhance_vessels};
use crate::image::{FrameBytes, Plane, decode_frame};
use crate::keyframe::DEFAULT_TAU;
use crate::quantize::{QuantizeParams, QuantizedFlow, quantize_flow};

/// Smallest Frangi sigma accepted on a reduced frame, pixels of that frame.
pub const MIN_REDUCED_SIGMA_PX: f64 = 0.5;

/// The resolution the vessel enhancement runs at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EnhanceAt {
    /// On the decoded frame, before any reduction (the paper's order).
    FullResolution,
    /// On each reduced frame the flows are computed on (decision and keyframe flow), with the
    /// sigmas divided by the reduction.
    #[default]
    FlowResolution,
}

/// Configuration of a [`Pipeline`].
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineConfig {
    /// Vessel enhancement before the flow; `None` feeds the grey frame as is. Its sigmas are in
    /// full-resolution pixels whatever [`PipelineConfig::enhance_at`].
    pub enhance: Option<EnhanceParams>,
    /// Where the enhancement runs.
    pub enhance_at: EnhanceAt,
    /// Farneback parameters of the full-resolution flow between keyframes.
    pub flow: FarnebackParams,
    /// Farneback parameters of the keyframe-decision flow.
    pub decision_flow: FarnebackParams,
    /// Integer factor by which frames are reduced for the keyframe decision (1 = none).
    pub decision_reduction: usize,
    /// Integer factor by which frames are reduced for the keyframe flow (1 = none); the
    /// flow's displacements are in full-resolution pixels whatever the reduction.
    pub flow_reduction: usize,
    /// Keyframe threshold on the mean flow magnitude, full-resolution pixels.
    pub tau: f64,
    /// Quantisation of the keyframe flow for the network.
    pub quantize: QuantizeParams,
    /// Largest accepted frame, in pixels (width x height).
    pub max_pixels: usize,
}

impl Default for PipelineConfig {
    /// Enhancement at the flow's resolution with sigmas of 4 and 8 full-resolution pixels
    /// ([`DEFAULT_REDUCED_VESSEL_SIGMAS_PX`]), OpenCV's class-default Farneback for the keyframe
    /// flow, the decision and the keyframe flow on frames reduced 4x with the same parameters
    /// (one flow per keyframe), the paper's `tau` = 20 px and 1024 bins over the frame
    /// diagonal, frames up to 1920x1080.
    fn default() -> Self {
        let base = EnhanceParams::default();
        Self {
            enhance: Some(EnhanceParams {
                frangi: crate::frangi::FrangiParams {
                    sigmas: DEFAULT_REDUCED_VESSEL_SIGMAS_PX.to_vec(),
                    ..base.frangi
                },
                ..base
            }),
            enhance_at: EnhanceAt::FlowResolution,
            flow: FarnebackParams::OPENCV_DEFAULTS,
            decision_flow: FarnebackParams::OPENCV_DEFAULTS,
            decision_reduction: 4,
            flow_reduction: 4,
            tau: DEFAULT_TAU,
            quantize: QuantizeParams::default(),
            max_pixels: 1920 * 1080,
        }
    }
}

/// Default Frangi sigmas for [`EnhanceAt::FlowResolution`], full-resolution pixels: 1 and 2
/// pixels of a frame reduced 4x (vessels about 4 to 16 full-resolution pixels wide).
pub const DEFAULT_REDUCED_VESSEL_SIGMAS_PX: [f64; 2] = [4.0, 8.0];

/// The enhancement parameters for a frame reduced `reduction` times: sigmas divided by it.
fn reduced_enhance(params: &EnhanceParams, reduction: usize) -> Result<EnhanceParams> {
    let r = reduction as f64;
    let mut sigmas = Vec::with_capacity(params.frangi.sigmas.len());
    for &s in &params.frangi.sigmas {
        let reduced = s / r;
        if reduced.is_nan() || reduced < MIN_REDUCED_SIGMA_PX {
            return Err(invalid(
                "enhance.frangi.sigmas",
                format!(
                    "a sigma of {s} px on frames reduced {reduction}x is {reduced} px of the reduced frame, below the \
                     {MIN_REDUCED_SIGMA_PX} px the filter resolves: use sigmas of at least {} px or enhance at full \
                     resolution",
                    MIN_REDUCED_SIGMA_PX * r
                ),
            ));
        }
        sigmas.push(reduced);
    }
    let mut out = params.clone();
    out.frangi.sigmas = sigmas;
    out.frangi.validate()?;
    Ok(out)
}

/// `base` reduced `reduction` times (area averaging), then enhanced with `enhance` if given;
/// the enhancement's wall time is added to `enhance_time`.
fn analysis_frame<'a>(
    base: &'a Plane,
    reduction: usize,
    enhance: Option<&EnhanceParams>,
    enhance_time: &mut Duration,
) -> Result<Cow<'a, Plane>> {
    let reduced = if reduction == 1 {
        Cow::Borrowed(base)
    } else {
        let (w, h) = ((base.width() / reduction).max(1), (base.height() / reduction).max(1));
        Cow::Owned(resize_area(base, w, h)?)
    };
    match enhance {
        Some(p) => {
            let t = Instant::now();
            let enhanced = enhance_vessels(&reduced, p)?.0;
            *enhance_time += t.elapsed();
            Ok(Cow::Owned(enhanced))
        }
        None => Ok(reduced),
    }
}

/// Wall time of each stage for one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    /// Decoding to a grey plane.
    pub decode: Duration,
    /// Vessel enhancement (at either resolution).
    pub enhance: Duration,
    /// Keyframe decision (reduction, expansion and decision flow; not the enhancement).
    pub decide: Duration,
    /// Full-resolution flow (keyframes only).
    pub flow: Duration,
    /// Quantisation (keyframes only).
    pub quantize: Duration,
}

/// What the pipeline produced for one frame.
#[derive(Debug, Clone)]
pub enum FrameOutcome {
    /// The first frame of the stream: the first reference keyframe.
    First,
    /// Not a keyframe.
    Skip {
        /// Mean flow magnitude to the reference keyframe (full-resolution pixels).
        mean_magnitude: f64,
    },
    /// A keyframe: the flow from the previous keyframe, and its quantisation.
    Keyframe {
        /// Mean flow magnitude of the decision flow (full-resolution pixels).
        mean_magnitude: f64,
        /// Full-resolution flow from the previous keyframe.
        flow: FlowField,
        /// The network's input.
        quantized: QuantizedFlow,
    },
}

/// Result of [`Pipeline::process`].
#[derive(Debug, Clone)]
pub struct FrameResult {
    /// The decision and, for keyframes, the flow.
    pub outcome: FrameOutcome,
    /// Per-stage wall time.
    pub timings: StageTimings,
}

struct Reference {
    full: PreparedFrame,
    decision: PreparedFrame,
}

/// One stream's state: the reference keyframe's expansions.
pub struct Pipeline {
    config: PipelineConfig,
    flow: Farneback,
    decision: Farneback,
    /// Enhancement of the decision's and the keyframe flow's reduced frames
    /// ([`EnhanceAt::FlowResolution`] only).
    decision_enhance: Option<EnhanceParams>,
    flow_enhance: Option<EnhanceParams>,
    reference: Option<Reference>,
    size: Option<(usize, usize)>,
    /// Start each decision flow from the previous frame's (same reference keyframe).
    warm_decision: bool,
    /// The last decision flow since the reference keyframe (with `warm_decision`).
    last_decision: Option<FlowField>,
}

impl std::fmt::Debug for Pipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pipeline")
            .field("config", &self.config)
            .field("has_reference", &self.reference.is_some())
            .field("size", &self.size)
            .field("warm_decision", &self.warm_decision)
            .finish_non_exhaustive()
    }
}

impl PipelineConfig {
    /// Checks every field a [`Pipeline`] would refuse (including the enhancement's sigmas on
    /// the reduced frames), without building one.
    pub fn validate(&self) -> Result<()> {
        self.checked().map(|_| ())
    }

    /// The checks of [`PipelineConfig::validate`]; gives the enhancement parameters of the
    /// decision's and the keyframe flow's reduced frames ([`EnhanceAt::FlowResolution`]).
    fn checked(&self) -> Result<(Option<EnhanceParams>, Option<EnhanceParams>)> {
        if !(self.tau >= 0.0 && self.tau.is_finite()) {
            return Err(invalid("tau", format!("{} must be >= 0 and finite", self.tau)));
        }
        if !(1..=64).contains(&self.flow_reduction) {
            return Err(invalid("flow_reduction", "must be in 1..=64"));
        }
        if !(1..=64).contains(&self.decision_reduction) {
            return Err(invalid("decision_reduction", "must be in 1..=64"));
        }
        if self.max_pixels == 0 {
            return Err(invalid("max_pixels", "must be positive"));
        }
        match (&self.enhance, self.enhance_at) {
            (Some(p), EnhanceAt::FlowResolution) => {
                Ok((Some(reduced_enhance(p, self.decision_reduction)?), Some(reduced_enhance(p, self.flow_reduction)?)))
            }
            (Some(p), EnhanceAt::FullResolution) => {
                p.frangi.validate()?;
                Ok((None, None))
            }
            (None, _) => Ok((None, None)),
        }
    }
}

impl Pipeline {
    /// Validates the configuration ([`PipelineConfig::validate`] and the Farneback parameters).
    pub fn new(config: PipelineConfig) -> Result<Self> {
        let (decision_enhance, flow_enhance) = config.checked()?;
        let flow = Farneback::new(config.flow)?;
        let decision = Farneback::new(config.decision_flow)?;
        Ok(Self {
            config,
            flow,
            decision,
            decision_enhance,
            flow_enhance,
            reference: None,
            size: None,
            warm_decision: false,
            last_decision: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PipelineConfig {
        &self.config
    }

    /// Forgets the reference keyframe (and the frame size): the next frame starts over.
    pub fn reset(&mut self) {
        self.reference = None;
        self.size = None;
        self.last_decision = None;
    }

    /// Starts each frame's decision flow from the previous frame's flow to the same reference
    /// keyframe (`OPTFLOW_USE_INITIAL_FLOW`) instead of from zero; the keyframe flow is then
    /// always computed on its own, from zero, with [`PipelineConfig::flow`].
    pub fn set_warm_decision(&mut self, on: bool) {
        self.warm_decision = on;
        self.last_decision = None;
    }

    /// Decodes and processes one frame. A bad frame (undecodable, wrong size, zero size, too
    /// large, or not the stream's size) is an error and leaves the state unchanged.
    pub fn process(&mut self, frame: FrameBytes<'_>) -> Result<FrameResult> {
        self.process_visit(frame, &mut |_| {})
    }

    /// [`Self::process`], then `visit` on the decoded grey frame when it was accepted (a
    /// consumer of the full frame beside the pipeline, such as a visual odometry, without a
    /// second decode).
    pub fn process_visit(&mut self, frame: FrameBytes<'_>, visit: &mut dyn FnMut(&Plane)) -> Result<FrameResult> {
        let t = Instant::now();
        // Refuse oversized frames before decoding them.
        let (width, height) = match frame {
            FrameBytes::Raw { width, height, .. } => (width, height),
            FrameBytes::Encoded(bytes) => crate::image::encoded_dimensions(bytes)?,
        };
        self.check_size(width, height)?;
        let gray = decode_frame(frame)?;
        self.check_size(gray.width(), gray.height())?;
        let decode = t.elapsed();
        let mut result = self.process_gray(&gray)?;
        result.timings.decode = decode;
        visit(&gray);
        Ok(result)
    }

    fn check_size(&self, width: usize, height: usize) -> Result<()> {
        if width.saturating_mul(height) > self.config.max_pixels {
            return Err(invalid(
                "frame",
                format!("{width}x{height} exceeds the maximum of {} pixels", self.config.max_pixels),
            ));
        }
        if let Some((w, h)) = self.size
            && (w, h) != (width, height)
        {
            return Err(VisionError::DimensionMismatch {
                what: "frame",
                a_width: width,
                a_height: height,
                b_width: w,
                b_height: h,
            });
        }
        Ok(())
    }

    /// Processes an already decoded grey frame (0..255 scale).
    pub fn process_gray(&mut self, gray: &Plane) -> Result<FrameResult> {
        self.check_size(gray.width(), gray.height())?;
        let mut timings = StageTimings::default();
        let t = Instant::now();
        let full_enhanced;
        let base: &Plane = match (&self.config.enhance, self.config.enhance_at) {
            (Some(p), EnhanceAt::FullResolution) => {
                full_enhanced = enhance_vessels(gray, p)?.0;
                &full_enhanced
            }
            _ => gray,
        };
        timings.enhance = t.elapsed();

        let t = Instant::now();
        let mut enhance_time = Duration::ZERO;
        let k = self.config.decision_reduction;
        let decision_plane = analysis_frame(base, k, self.decision_enhance.as_ref(), &mut enhance_time)?;
        let decision_frame = self.decision.prepare(&decision_plane)?;
        let r = self.config.flow_reduction;
        let shared = r == k && self.config.flow == self.config.decision_flow && !self.warm_decision;
        let flow_enhance = self.flow_enhance.as_ref();
        let prepare_flow_frame = |flow: &Farneback, enhance_time: &mut Duration| -> Result<PreparedFrame> {
            if r == k {
                // The decision's reduced (and enhanced) frame, other parameters only.
                flow.prepare(&decision_plane)
            } else {
                flow.prepare(&*analysis_frame(base, r, flow_enhance, enhance_time)?)
            }
        };
        let Some(reference) = &self.reference else {
            let full = if shared { decision_frame.clone() } else { prepare_flow_frame(&self.flow, &mut enhance_time)? };
            self.reference = Some(Reference { full, decision: decision_frame });
            self.size = Some((gray.width(), gray.height()));
            timings.decide = t.elapsed().saturating_sub(enhance_time);
            timings.enhance += enhance_time;
            return Ok(FrameResult { outcome: FrameOutcome::First, timings });
        };
        let initial = if self.warm_decision { self.last_decision.as_ref() } else { None };
        let decision_flow = self.decision.flow_prepared(&reference.decision, &decision_frame, initial)?;
        let mean_magnitude = if k == 1 {
            decision_flow.mean_magnitude()
        } else {
            // Reduced frames: displacements are `1 / scale` times smaller.
            let scale = decision_frame.width() as f64 / gray.width() as f64;
            decision_flow.mean_magnitude() / scale
        };
        timings.decide = t.elapsed().saturating_sub(enhance_time);
        timings.enhance += enhance_time;
        if mean_magnitude < self.config.tau {
            if self.warm_decision {
                self.last_decision = Some(decision_flow);
            }
            return Ok(FrameResult { outcome: FrameOutcome::Skip { mean_magnitude }, timings });
        }
        self.last_decision = None;
        let t = Instant::now();
        let mut enhance_time = Duration::ZERO;
        let (full, mut flow) = if shared {
            // The decision flow is the keyframe flow (with no reduction: the paper's procedure
            // as is).
            (decision_frame.clone(), decision_flow)
        } else {
            let full = prepare_flow_frame(&self.flow, &mut enhance_time)?;
            let flow = self.flow.flow_prepared(&reference.full, &full, None)?;
            (full, flow)
        };
        if flow.width() != gray.width() {
            // Reduced frames: back to full-resolution pixels.
            flow.scale_vectors(gray.width() as f32 / flow.width() as f32);
        }
        timings.flow = t.elapsed().saturating_sub(enhance_time);
        timings.enhance += enhance_time;
        let t = Instant::now();
        let mut quantize = self.config.quantize;
        // The range defaults to the frame's diagonal, not the reduced flow's.
        quantize.range = quantize.range.or(Some((gray.width() as f64).hypot(gray.height() as f64)));
        let quantized = quantize_flow(&flow, &quantize)?;
        timings.quantize = t.elapsed();
        self.reference = Some(Reference { full, decision: decision_frame });
        Ok(FrameResult { outcome: FrameOutcome::Keyframe { mean_magnitude, flow, quantized }, timings })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::image::RawFormat;

    fn texture(w: usize, h: usize, dx: f32) -> Vec<u8> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - dx, (i / w) as f32);
                (128.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos() + 30.0 * (x * 0.07 + y * 0.05).sin()) as u8
            })
            .collect()
    }

    fn raw(bytes: &[u8], w: usize, h: usize) -> FrameBytes<'_> {
        FrameBytes::Raw { bytes, width: w, height: h, format: RawFormat::Gray8 }
    }

    #[test]
    fn keyframes_and_bad_frames() {
        let (w, h) = (160, 120);
        for (reduction, flow_reduction) in [(1, 1), (2, 1), (2, 2), (1, 4)] {
            let config = PipelineConfig {
                enhance: None,
                tau: 2.5,
                decision_reduction: reduction,
                flow_reduction,
                quantize: QuantizeParams { output_size: Some((40, 30)), ..QuantizeParams::default() },
                ..PipelineConfig::default()
            };
            let mut p = Pipeline::new(config).unwrap();
            let f0 = texture(w, h, 0.0);
            assert!(matches!(p.process(raw(&f0, w, h)).unwrap().outcome, FrameOutcome::First));
            let f1 = texture(w, h, 1.0);
            match p.process(raw(&f1, w, h)).unwrap().outcome {
                FrameOutcome::Skip { mean_magnitude } => assert!((mean_magnitude - 1.0).abs() < 0.3),
                o => panic!("{o:?}"),
            }
            // Bad frames in between do not disturb the stream.
            assert!(p.process(raw(&f1[..10], w, h)).is_err());
            assert!(p.process(raw(&f1[..w * (h / 2)], w, h / 2)).is_err());
            assert!(p.process(FrameBytes::Encoded(b"garbage")).is_err());
            assert!(p.process(raw(&[], 0, 0)).is_err());
            let f3 = texture(w, h, 3.0);
            match p.process(raw(&f3, w, h)).unwrap().outcome {
                FrameOutcome::Keyframe { mean_magnitude, flow, quantized } => {
                    assert!(mean_magnitude >= 2.5);
                    // The flow is on the reduced grid, its displacements in full-resolution
                    // pixels; the quantisation range is the full frame's diagonal.
                    assert_eq!(flow.width(), w / flow_reduction);
                    let (u, _) = flow.get(80 / flow_reduction, 60 / flow_reduction).unwrap();
                    assert!((u - 3.0).abs() < 0.15, "{reduction} {flow_reduction}: {u}");
                    assert_eq!((quantized.width(), quantized.height()), (40, 30));
                    assert_eq!(quantized.range(), 200.0);
                }
                o => panic!("{o:?}"),
            }
        }
    }

    #[test]
    fn a_warm_decision_tracks_the_served_one_and_keeps_the_keyframe_flow() {
        let (w, h) = (160, 120);
        let config = PipelineConfig {
            enhance: None,
            tau: 7.5,
            decision_reduction: 1,
            flow_reduction: 1,
            quantize: QuantizeParams { output_size: Some((40, 30)), ..QuantizeParams::default() },
            ..PipelineConfig::default()
        };
        // A cheap warm decision, and a warm decision with the served parameters (whose flow
        // must not be reused as the keyframe flow: it started from the previous frame's).
        for decision in [FarnebackParams { levels: 0, iterations: 2, ..config.decision_flow }, config.decision_flow] {
            let mut served = Pipeline::new(config.clone()).unwrap();
            let mut warm = Pipeline::new(PipelineConfig { decision_flow: decision, ..config.clone() }).unwrap();
            warm.set_warm_decision(true);
            // One pixel a frame (this texture repeats every 30 px: larger shifts are ambiguous).
            for step in 0..=8 {
                let f = texture(w, h, step as f32);
                let (a, b) = (served.process(raw(&f, w, h)).unwrap(), warm.process(raw(&f, w, h)).unwrap());
                match (a.outcome, b.outcome) {
                    (FrameOutcome::First, FrameOutcome::First) => {}
                    (FrameOutcome::Skip { mean_magnitude: m }, FrameOutcome::Skip { mean_magnitude: n }) => {
                        assert!((m - n).abs() < 0.1, "shift {step}: served {m}, warm {n}");
                    }
                    (
                        FrameOutcome::Keyframe { flow: fa, quantized: qa, .. },
                        FrameOutcome::Keyframe { flow: fb, quantized: qb, .. },
                    ) => {
                        assert_eq!(step, 8);
                        // The keyframe flow is computed on its own with the served parameters.
                        assert!(fa.as_interleaved() == fb.as_interleaved(), "{decision:?}");
                        assert_eq!(qa, qb);
                    }
                    (a, b) => panic!("shift {step}: served {a:?}, warm {b:?}"),
                }
            }
        }
    }

    #[test]
    fn enhancement_at_flow_resolution_filters_the_reduced_frames() {
        let (w, h) = (160, 120);
        let enhance = EnhanceParams {
            frangi: crate::frangi::FrangiParams { sigmas: vec![4.0, 8.0], ..EnhanceParams::default().frangi },
            ..EnhanceParams::default()
        };
        let config = PipelineConfig {
            enhance: Some(enhance.clone()),
            enhance_at: EnhanceAt::FlowResolution,
            tau: 0.5,
            quantize: QuantizeParams { output_size: Some((40, 30)), ..QuantizeParams::default() },
            ..PipelineConfig::default()
        };
        let mut p = Pipeline::new(config).unwrap();
        let (f0, f1) = (texture(w, h, 0.0), texture(w, h, 2.0));
        p.process(raw(&f0, w, h)).unwrap();
        let FrameOutcome::Keyframe { flow, .. } = p.process(raw(&f1, w, h)).unwrap().outcome else {
            panic!("not a keyframe")
        };
        // The same by hand: reduce 4x, enhance with sigmas 1 and 2 (reduced pixels), flow,
        // displacements back to full-resolution pixels.
        let reduced_params = EnhanceParams {
            frangi: crate::frangi::FrangiParams { sigmas: vec![1.0, 2.0], ..enhance.frangi.clone() },
            ..enhance
        };
        let by_hand = |bytes: &[u8]| {
            let gray = crate::image::decode_frame(raw(bytes, w, h)).unwrap();
            enhance_vessels(&resize_area(&gray, w / 4, h / 4).unwrap(), &reduced_params).unwrap().0
        };
        let fb = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
        let mut expected = fb.flow(&by_hand(&f0), &by_hand(&f1), None).unwrap();
        expected.scale_vectors(4.0);
        assert_eq!(flow, expected);

        // Sigmas under half a reduced pixel are refused, naming the fix.
        let small = PipelineConfig { enhance: Some(EnhanceParams::default()), ..PipelineConfig::default() };
        let err = Pipeline::new(small).unwrap_err().to_string();
        assert!(err.contains("at least 2 px"), "{err}");
        // At full resolution the same sigmas are fine.
        let full = PipelineConfig {
            enhance: Some(EnhanceParams::default()),
            enhance_at: EnhanceAt::FullResolution,
            ..PipelineConfig::default()
        };
        assert!(Pipeline::new(full).is_ok());
    }

    #[test]
    fn limits_are_enforced() {
        let config = PipelineConfig { max_pixels: 100, ..PipelineConfig::default() };
        let mut p = Pipeline::new(config).unwrap();
        let f = vec![0u8; 200];
        assert!(p.process(raw(&f, 20, 10)).is_err());
        assert!(Pipeline::new(PipelineConfig { tau: f64::NAN, ..PipelineConfig::default() }).is_err());
        assert!(Pipeline::new(PipelineConfig { decision_reduction: 0, ..PipelineConfig::default() }).is_err());
    }
}
