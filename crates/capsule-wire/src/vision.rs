//! Frames, per-frame answers, quantized flow and the preprocessing configuration.

use std::time::Duration;

use capsule_proto::v1;
use capsule_vision::{
    FarnebackSettings, Frame, FrameAnswer, FrameEncoding, FrameRejection, PreprocessSettings, QuantizedFlow,
    RejectKind, VesselResolution, VisionError,
};

/// The domain frame of a wire frame (borrowing its bytes); an unknown encoding is kept, so the
/// frame is refused in order with its value.
pub fn frame(f: &v1::Frame) -> Frame<'_> {
    let encoding = match v1::FrameEncoding::try_from(f.encoding) {
        Ok(v1::FrameEncoding::Unspecified) => FrameEncoding::Unspecified,
        Ok(v1::FrameEncoding::Jpeg) => FrameEncoding::Jpeg,
        Ok(v1::FrameEncoding::Png) => FrameEncoding::Png,
        Ok(v1::FrameEncoding::RawRgb8) => FrameEncoding::RawRgb8,
        Ok(v1::FrameEncoding::RawGray8) => FrameEncoding::RawGray8,
        Err(_) => FrameEncoding::Unknown(f.encoding),
    };
    Frame {
        sequence: f.sequence,
        timestamp_ns: f.timestamp_ns,
        encoding,
        width: f.width,
        height: f.height,
        data: f.data.as_slice(),
    }
}

/// The wire code of a per-frame rejection.
pub fn error_code(kind: RejectKind) -> v1::ErrorCode {
    match kind {
        RejectKind::InvalidArgument => v1::ErrorCode::InvalidArgument,
        RejectKind::FailedPrecondition => v1::ErrorCode::FailedPrecondition,
        RejectKind::ResourceExhausted => v1::ErrorCode::ResourceExhausted,
        RejectKind::Internal => v1::ErrorCode::Internal,
    }
}

/// The in-band error of a rejected frame, naming it: "frame 41: declared 640x480 raw RGB8
/// needs 921600 bytes, got 1024".
pub fn in_band(e: &FrameRejection, sequence: u64) -> v1::InBandError {
    v1::InBandError { code: error_code(e.kind) as i32, message: e.message(sequence), sequence }
}

fn nanos(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// The wire answer to a frame. A rejected frame carries only its total latency.
pub fn features_to_proto(a: &FrameAnswer) -> v1::FrameFeatures {
    let latency = match &a.error {
        Some(_) => v1::StageLatency { total_ns: nanos(a.total), ..Default::default() },
        None => v1::StageLatency {
            decode_ns: nanos(a.decode),
            preprocess_ns: nanos(a.preprocess),
            total_ns: nanos(a.total),
            ..Default::default()
        },
    };
    v1::FrameFeatures {
        sequence: a.sequence,
        timestamp_ns: a.timestamp_ns,
        is_keyframe: a.is_keyframe,
        mean_flow_magnitude_px: a.mean_flow_magnitude_px,
        keyframe_index: a.keyframe_index,
        reference_sequence: a.reference_sequence,
        flow: a.flow.as_ref().map(quantized_to_proto),
        latency: Some(latency),
        error: a.error.as_ref().map(|e| in_band(e, a.sequence)),
        vo_events: Vec::new(),
    }
}

/// The quantized flow on the wire (`values` x then y per pixel, as `common.proto` documents;
/// `capsule_vision::quantize` maps a component `c` to `floor((c + d) / 2d * bins)`, clamped,
/// which is the proto's mapping).
pub fn quantized_to_proto(q: &QuantizedFlow) -> v1::QuantizedFlow {
    v1::QuantizedFlow {
        width: u32::try_from(q.width()).unwrap_or(u32::MAX),
        height: u32::try_from(q.height()).unwrap_or(u32::MAX),
        bins: q.bins(),
        values: q.as_slice().iter().map(|&v| u32::from(v)).collect(),
        range_px: q.range(),
    }
}

/// A wire flow as the network's channel-planar input (`width * height` x values, then the y
/// values) for a model taking `width` x `height`, `bins` bins over `range_px`: bins as they are
/// when the range is the model's, else each bin's centre re-binned into the model's range (so a
/// camera of another size still feeds displacements in pixels). Errors say why the flow cannot
/// feed the network.
pub fn flow_to_planar(
    flow: &v1::QuantizedFlow,
    width: usize,
    height: usize,
    bins: u32,
    range_px: f64,
) -> Result<Vec<f32>, String> {
    if flow.width as usize != width || flow.height as usize != height {
        return Err(format!("flow is {}x{}, the model takes {width}x{height}", flow.width, flow.height));
    }
    if flow.bins != bins {
        return Err(format!("flow has {} bins, the model takes {bins}", flow.bins));
    }
    let n = width * height;
    if flow.values.len() != 2 * n {
        return Err(format!("flow has {} values, {width}x{height} needs {}", flow.values.len(), 2 * n));
    }
    if !(flow.range_px.is_finite() && flow.range_px > 0.0) {
        return Err(format!("flow range_px must be positive, got {}", flow.range_px));
    }
    if let Some(v) = flow.values.iter().find(|v| **v >= bins) {
        return Err(format!("flow bin {v} is out of range (bins {bins})"));
    }
    let mut planar = vec![0.0f32; 2 * n];
    let same = ((flow.range_px - range_px) / range_px).abs() < 1e-9;
    let b = f64::from(bins);
    let rebin = |v: u32| -> f32 {
        if same {
            return v as f32;
        }
        let d = (f64::from(v) + 0.5) * 2.0 * flow.range_px / b - flow.range_px;
        ((d + range_px) / (2.0 * range_px) * b).floor().clamp(0.0, b - 1.0) as f32
    };
    for (i, pair) in flow.values.chunks_exact(2).enumerate() {
        planar[i] = rebin(pair[0]);
        planar[n + i] = rebin(pair[1]);
    }
    Ok(planar)
}

fn farneback_from_proto(p: &v1::FarnebackParams) -> Result<FarnebackSettings, String> {
    let settings = FarnebackSettings {
        pyr_scale: p.pyr_scale,
        levels: p.levels,
        winsize: p.winsize,
        iterations: p.iterations,
        poly_n: p.poly_n,
        poly_sigma: p.poly_sigma,
        gaussian_window: p.gaussian_window,
    };
    settings.params().validate().map_err(|e| match e {
        VisionError::InvalidParameter { name, reason } => format!(
            "farneback.{name} {reason} (a farneback message is taken whole: give every parameter, \
             e.g. OpenCV's defaults pyr_scale 0.5, levels 5, winsize 13, iterations 10, poly_n 5, poly_sigma 1.1)"
        ),
        other => format!("farneback: {other}"),
    })?;
    Ok(settings)
}

fn farneback_to_proto(f: &FarnebackSettings) -> v1::FarnebackParams {
    v1::FarnebackParams {
        pyr_scale: f.pyr_scale,
        levels: f.levels,
        winsize: f.winsize,
        iterations: f.iterations,
        poly_n: f.poly_n,
        poly_sigma: f.poly_sigma,
        gaussian_window: f.gaussian_window,
    }
}

/// A stream's settings: the fields `config` sets over `defaults` (all of them when it is
/// `None`). A `farneback` message, when present, is taken whole (proto3 cannot tell an absent
/// scalar from a zero, and a zero `pyr_scale`, `winsize`, `iterations` or `poly_n` is invalid,
/// so a partial message is refused with the field named rather than silently completed); an
/// unknown `vessel_resolution` is refused. The values themselves are checked by
/// [`PreprocessSettings::pipeline_config`].
pub fn settings_over(
    defaults: &PreprocessSettings,
    config: Option<&v1::PreprocessConfig>,
) -> Result<PreprocessSettings, String> {
    let Some(c) = config else { return Ok(defaults.clone()) };
    let farneback = match &c.farneback {
        Some(p) => farneback_from_proto(p)?,
        None => defaults.farneback.clone(),
    };
    let vessel_resolution = match v1::VesselResolution::try_from(c.vessel_resolution) {
        Ok(v1::VesselResolution::Unspecified) => defaults.vessel_resolution,
        Ok(v1::VesselResolution::Flow) => VesselResolution::Flow,
        Ok(v1::VesselResolution::Full) => VesselResolution::Full,
        Err(_) => {
            return Err(format!(
                "vessel_resolution {} is not a VesselResolution (1: flow, 2: full, 0: the service's default)",
                c.vessel_resolution
            ));
        }
    };
    Ok(PreprocessSettings {
        keyframe_threshold_px: c.keyframe_threshold_px.unwrap_or(defaults.keyframe_threshold_px),
        output_width: c.output_width.unwrap_or(defaults.output_width),
        output_height: c.output_height.unwrap_or(defaults.output_height),
        bins: c.bins.unwrap_or(defaults.bins),
        vessel_sigmas_px: if c.vessel_sigmas_px.is_empty() {
            defaults.vessel_sigmas_px.clone()
        } else {
            c.vessel_sigmas_px.clone()
        },
        vessel_gain: c.vessel_gain.unwrap_or(defaults.vessel_gain),
        vessel_resolution,
        flow_reduction: c.flow_reduction.unwrap_or(defaults.flow_reduction),
        decision_reduction: c.decision_reduction.unwrap_or(defaults.decision_reduction),
        farneback,
    })
}

/// `settings` as a complete per-stream `PreprocessConfig` (every field set), so that a stream
/// sending it gets the same pipeline over any service's defaults (only the frame-size limit
/// stays the service's). The fusion service sends a model's recorded settings this way.
pub fn settings_to_proto(s: &PreprocessSettings) -> v1::PreprocessConfig {
    v1::PreprocessConfig {
        keyframe_threshold_px: Some(s.keyframe_threshold_px),
        output_width: Some(s.output_width),
        output_height: Some(s.output_height),
        bins: Some(s.bins),
        vessel_sigmas_px: s.vessel_sigmas_px.clone(),
        vessel_gain: Some(s.vessel_gain),
        farneback: Some(farneback_to_proto(&s.farneback)),
        vessel_resolution: match s.vessel_resolution {
            VesselResolution::Flow => v1::VesselResolution::Flow,
            VesselResolution::Full => v1::VesselResolution::Full,
        } as i32,
        flow_reduction: Some(s.flow_reduction),
        decision_reduction: Some(s.decision_reduction),
        classical_vo: false,
        camera: None,
    }
}

/// The settings of a complete `PreprocessConfig` (every field set, as [`settings_to_proto`]
/// writes it); the error names the first missing field. Values are taken as they are.
pub fn settings_from_proto(c: &v1::PreprocessConfig) -> Result<PreprocessSettings, String> {
    let need = |v: Option<u32>, name: &str| v.ok_or_else(|| format!("{name} is not set"));
    let f = c.farneback.as_ref().ok_or("farneback is not set")?;
    let vessel_resolution = match v1::VesselResolution::try_from(c.vessel_resolution) {
        Ok(v1::VesselResolution::Flow) => VesselResolution::Flow,
        Ok(v1::VesselResolution::Full) => VesselResolution::Full,
        _ => return Err(format!("vessel_resolution {} is not flow (1) or full (2)", c.vessel_resolution)),
    };
    if c.vessel_sigmas_px.is_empty() {
        return Err("vessel_sigmas_px is empty".into());
    }
    Ok(PreprocessSettings {
        keyframe_threshold_px: c.keyframe_threshold_px.ok_or("keyframe_threshold_px is not set")?,
        output_width: need(c.output_width, "output_width")?,
        output_height: need(c.output_height, "output_height")?,
        bins: need(c.bins, "bins")?,
        vessel_sigmas_px: c.vessel_sigmas_px.clone(),
        vessel_gain: c.vessel_gain.ok_or("vessel_gain is not set")?,
        vessel_resolution,
        flow_reduction: need(c.flow_reduction, "flow_reduction")?,
        decision_reduction: need(c.decision_reduction, "decision_reduction")?,
        farneback: FarnebackSettings {
            pyr_scale: f.pyr_scale,
            levels: f.levels,
            winsize: f.winsize,
            iterations: f.iterations,
            poly_n: f.poly_n,
            poly_sigma: f.poly_sigma,
            gaussian_window: f.gaussian_window,
        },
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use capsule_vision::settings::DEFAULT_MAX_FRAME_PIXELS;
    use capsule_vision::{EnhanceAt, FarnebackParams};

    use super::*;

    /// A stream's config over `defaults`, as the preprocessing service builds its pipeline.
    fn pipeline(
        defaults: &PreprocessSettings,
        config: Option<&v1::PreprocessConfig>,
    ) -> Result<capsule_vision::PipelineConfig, String> {
        settings_over(defaults, config)?.pipeline_config(DEFAULT_MAX_FRAME_PIXELS)
    }

    fn wire_frame(encoding: v1::FrameEncoding, w: u32, h: u32, data: Vec<u8>) -> v1::Frame {
        v1::Frame { sequence: 1, timestamp_ns: 0, encoding: encoding as i32, width: w, height: h, data }
    }

    #[test]
    fn config_fields_are_named() {
        let d = PreprocessSettings::default();
        let p = pipeline(&d, None).unwrap();
        assert_eq!(p.tau, 20.0);
        assert_eq!(p.quantize.output_size, Some((160, 120)));
        let bad = |c: v1::PreprocessConfig, field: &str| {
            let e = pipeline(&d, Some(&c)).unwrap_err();
            assert!(e.starts_with(field), "{e}");
        };
        bad(v1::PreprocessConfig { bins: Some(1), ..Default::default() }, "bins");
        bad(
            v1::PreprocessConfig { keyframe_threshold_px: Some(f64::NAN), ..Default::default() },
            "keyframe_threshold_px",
        );
        bad(v1::PreprocessConfig { output_width: Some(0), ..Default::default() }, "output_width");
        bad(v1::PreprocessConfig { vessel_gain: Some(-1.0), ..Default::default() }, "vessel_gain");
        bad(v1::PreprocessConfig { vessel_sigmas_px: vec![1.0, -2.0], ..Default::default() }, "vessel_sigmas_px");
        bad(
            v1::PreprocessConfig {
                farneback: Some(v1::FarnebackParams { levels: 3, ..Default::default() }),
                ..Default::default()
            },
            "farneback.pyr_scale",
        );
        // Scikit-image's sigmas 1-4 are below half a pixel of the 4x-reduced frames the
        // enhancement runs on by default, and fine at full resolution.
        let small = v1::PreprocessConfig { vessel_sigmas_px: vec![1.0, 2.0, 3.0, 4.0], ..Default::default() };
        let e = pipeline(&d, Some(&small)).unwrap_err();
        assert!(e.starts_with("vessel_sigmas_px [1.0, 2.0, 3.0, 4.0]") && e.contains("at least 2 px"), "{e}");
        let full = PreprocessSettings { vessel_resolution: VesselResolution::Full, ..d.clone() };
        assert_eq!(pipeline(&full, Some(&small)).unwrap().enhance_at, EnhanceAt::FullResolution);
        let c = v1::PreprocessConfig { vessel_gain: Some(0.0), bins: Some(256), ..Default::default() };
        let p = pipeline(&d, Some(&c)).unwrap();
        assert!(p.enhance.is_none());
        assert_eq!(p.quantize.bins, 256);
    }

    #[test]
    fn an_explicit_config_overrides_every_default_that_shapes_features() {
        let trained = PreprocessSettings {
            vessel_resolution: VesselResolution::Full,
            vessel_sigmas_px: vec![1.0, 2.0],
            keyframe_threshold_px: 8.0,
            flow_reduction: 2,
            decision_reduction: 8,
            bins: 512,
            ..PreprocessSettings::default()
        };
        let expected = pipeline(&trained, None).unwrap();
        let explicit = settings_to_proto(&trained);
        // Served by a service started with different defaults, the stream gets what it asks for.
        let other = PreprocessSettings {
            farneback: FarnebackSettings::from_params(&FarnebackParams {
                levels: 2,
                ..FarnebackParams::OPENCV_DEFAULTS
            }),
            ..Default::default()
        };
        assert_ne!(pipeline(&other, None).unwrap(), expected);
        assert_eq!(pipeline(&other, Some(&explicit)).unwrap(), expected);
        assert_eq!(pipeline(&trained, Some(&explicit)).unwrap(), expected);
        let bad = v1::PreprocessConfig { vessel_resolution: 7, ..explicit.clone() };
        assert!(pipeline(&other, Some(&bad)).unwrap_err().starts_with("vessel_resolution 7"));
        let bad = v1::PreprocessConfig { flow_reduction: Some(0), ..explicit };
        assert!(pipeline(&other, Some(&bad)).unwrap_err().starts_with("flow_reduction 0"));
    }

    fn complete() -> v1::PreprocessConfig {
        v1::PreprocessConfig {
            keyframe_threshold_px: Some(8.0),
            output_width: Some(160),
            output_height: Some(120),
            bins: Some(1024),
            vessel_sigmas_px: vec![4.0, 8.0],
            vessel_gain: Some(1.0),
            farneback: Some(v1::FarnebackParams {
                pyr_scale: 0.5,
                levels: 5,
                winsize: 13,
                iterations: 10,
                poly_n: 5,
                poly_sigma: 1.1,
                gaussian_window: false,
            }),
            vessel_resolution: v1::VesselResolution::Flow as i32,
            flow_reduction: Some(4),
            decision_reduction: Some(4),
            classical_vo: false,
            camera: None,
        }
    }

    #[test]
    fn a_record_round_trips_through_proto() {
        let record = settings_from_proto(&complete()).unwrap();
        assert_eq!(settings_to_proto(&record), complete());
    }

    #[test]
    fn an_incomplete_config_names_what_is_missing() {
        let c = v1::PreprocessConfig { flow_reduction: None, ..complete() };
        assert_eq!(settings_from_proto(&c).unwrap_err(), "flow_reduction is not set");
        let c = v1::PreprocessConfig { vessel_resolution: 0, ..complete() };
        assert!(settings_from_proto(&c).unwrap_err().starts_with("vessel_resolution 0"));
    }

    #[test]
    fn frames_are_checked_before_decoding() {
        let f = wire_frame(v1::FrameEncoding::RawRgb8, 640, 480, vec![0; 1024]);
        let e = capsule_vision::session::frame_bytes(&frame(&f), 1 << 30).unwrap_err();
        assert_eq!(in_band(&e, 41).message, "frame 41: declared 640x480 raw RGB8 needs 921600 bytes, got 1024");
        assert_eq!(in_band(&e, 41).code, v1::ErrorCode::InvalidArgument as i32);
        let f = wire_frame(v1::FrameEncoding::RawGray8, 100, 100, vec![0; 10_000]);
        let e = capsule_vision::session::frame_bytes(&frame(&f), 9_999).unwrap_err();
        assert_eq!(error_code(e.kind), v1::ErrorCode::ResourceExhausted);
        let mut f = wire_frame(v1::FrameEncoding::Jpeg, 2, 2, vec![]);
        f.encoding = 17;
        assert_eq!(frame(&f).encoding, FrameEncoding::Unknown(17));
        assert_eq!(capsule_vision::session::frame_bytes(&frame(&f), 100).unwrap_err().reason, "encoding");
    }

    #[test]
    fn flow_is_deinterleaved_and_rebinned() {
        let flow = v1::QuantizedFlow { width: 2, height: 1, bins: 4, values: vec![0, 1, 2, 3], range_px: 8.0 };
        assert_eq!(flow_to_planar(&flow, 2, 1, 4, 8.0).unwrap(), vec![0.0, 2.0, 1.0, 3.0]);
        // Bin centres -6, -2, 2, 6 px in a range of 8; in a range of 16 (bins of 8 px): 0, 1, 2, 3 -> 1, 1, 2, 2.
        assert_eq!(flow_to_planar(&flow, 2, 1, 4, 16.0).unwrap(), vec![1.0, 2.0, 1.0, 2.0]);
        assert!(flow_to_planar(&flow, 3, 1, 4, 8.0).unwrap_err().contains("2x1"));
        assert!(flow_to_planar(&flow, 2, 1, 8, 8.0).unwrap_err().contains("bins"));
        let bad = v1::QuantizedFlow { values: vec![0, 1, 2, 9], ..flow };
        assert!(flow_to_planar(&bad, 2, 1, 4, 8.0).unwrap_err().contains("out of range"));
    }
}
