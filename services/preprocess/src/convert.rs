//! Wire types <-> validated domain types, in one place. Nothing past this module sees a prost
//! struct on the way in.
//!
//! - [`pipeline_config`]: a stream's optional `PreprocessConfig` over the service's
//!   [`PipelineDefaults`]; errors name the offending field. A `farneback` message, when
//!   present, is taken whole (proto3 cannot tell an absent scalar from a zero, and a zero
//!   `pyr_scale`, `winsize`, `iterations` or `poly_n` is invalid, so a partial message is
//!   refused with the field named rather than silently completed).
//! - [`frame_bytes`]: checks a `Frame` before anything decodes it (encoding, size, byte count,
//!   signature and header size of JPEG/PNG, the pixel limit).
//! - [`vision_error`]: what the vision pipeline refused, as an in-band error.
//! - [`quantized_to_proto`]: the network input on the wire.

use capsule_proto::v1;
use capsule_vision::{
    EnhanceAt, EnhanceParams, FarnebackParams, FrameBytes, FrangiParams, PipelineConfig, QuantizeParams, QuantizedFlow,
    RawFormat, VisionError,
};

use crate::config::{MAX_OUTPUT_SIDE, PipelineDefaults, VesselResolution};
use crate::error::FrameError;

const JPEG_SIGNATURE: &[u8] = &[0xFF, 0xD8, 0xFF];
const PNG_SIGNATURE: &[u8] = &[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

fn farneback_from_proto(p: &v1::FarnebackParams) -> Result<FarnebackParams, String> {
    let params = FarnebackParams {
        pyr_scale: p.pyr_scale,
        levels: p.levels as usize,
        winsize: p.winsize as usize,
        iterations: p.iterations as usize,
        poly_n: p.poly_n as usize,
        poly_sigma: p.poly_sigma,
        gaussian_window: p.gaussian_window,
    };
    params.validate().map_err(|e| match e {
        VisionError::InvalidParameter { name, reason } => format!(
            "farneback.{name} {reason} (a farneback message is taken whole: give every parameter, \
             e.g. OpenCV's defaults pyr_scale 0.5, levels 5, winsize 13, iterations 10, poly_n 5, poly_sigma 1.1)"
        ),
        other => format!("farneback: {other}"),
    })?;
    Ok(params)
}

fn output_side(name: &str, value: u32) -> Result<usize, String> {
    if value == 0 || value > MAX_OUTPUT_SIDE {
        return Err(format!("{name} {value} is not in 1..={MAX_OUTPUT_SIDE} pixels"));
    }
    Ok(value as usize)
}

/// The pipeline configuration of one stream: `config`'s fields over `defaults`. Errors are
/// sentences naming the field (`bins 1 is not in 2..=65536`).
pub fn pipeline_config(
    defaults: &PipelineDefaults,
    config: Option<&v1::PreprocessConfig>,
) -> Result<PipelineConfig, String> {
    let empty = v1::PreprocessConfig::default();
    let c = config.unwrap_or(&empty);
    let tau = c.keyframe_threshold_px.unwrap_or(defaults.keyframe_threshold_px);
    if !(tau.is_finite() && tau >= 0.0) {
        return Err(format!("keyframe_threshold_px {tau} must be finite and >= 0"));
    }
    let width = output_side("output_width", c.output_width.unwrap_or(defaults.output_width))?;
    let height = output_side("output_height", c.output_height.unwrap_or(defaults.output_height))?;
    let bins = c.bins.unwrap_or(defaults.bins);
    if !(2..=65536).contains(&bins) {
        return Err(format!("bins {bins} is not in 2..=65536"));
    }
    let gain = c.vessel_gain.unwrap_or(defaults.vessel_gain);
    if !(gain.is_finite() && gain >= 0.0) {
        return Err(format!("vessel_gain {gain} must be finite and >= 0 (0 disables the enhancement)"));
    }
    let sigmas =
        if c.vessel_sigmas_px.is_empty() { defaults.vessel_sigmas_px.clone() } else { c.vessel_sigmas_px.clone() };
    let base = EnhanceParams::default();
    let frangi = FrangiParams { sigmas, ..base.frangi };
    frangi.validate().map_err(|e| match e {
        VisionError::InvalidParameter { reason, .. } => {
            format!("vessel_sigmas_px {:?}: {reason} (each in (0, 256] pixels)", frangi.sigmas)
        }
        other => format!("vessel_sigmas_px: {other}"),
    })?;
    // Narrowing to f32 is what the filter computes in; finite and >= 0 survives it.
    let enhance = (gain > 0.0).then_some(EnhanceParams { frangi, strength: gain as f32, ..base });
    let flow = match &c.farneback {
        Some(p) => farneback_from_proto(p)?,
        None => defaults.farneback,
    };
    let reduction = |name: &str, value: Option<u32>, default: usize| -> Result<usize, String> {
        let r = value.map_or(default, |v| v as usize);
        if r == 0 || r > 64 {
            return Err(format!("{name} {r} is not in 1..=64"));
        }
        Ok(r)
    };
    let decision_reduction = reduction("decision_reduction", c.decision_reduction, defaults.decision_reduction)?;
    let flow_reduction = reduction("flow_reduction", c.flow_reduction, defaults.flow_reduction)?;
    if defaults.max_frame_pixels == 0 {
        return Err("max_frame_pixels must be positive".into());
    }
    let resolution = match v1::VesselResolution::try_from(c.vessel_resolution) {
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
    let enhance_at = match resolution {
        VesselResolution::Flow => EnhanceAt::FlowResolution,
        VesselResolution::Full => EnhanceAt::FullResolution,
    };
    let config = PipelineConfig {
        enhance,
        enhance_at,
        flow,
        decision_flow: flow,
        decision_reduction,
        flow_reduction,
        tau,
        quantize: QuantizeParams { bins, range: None, output_size: Some((width, height)) },
        max_pixels: usize::try_from(defaults.max_frame_pixels).unwrap_or(usize::MAX),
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

/// `defaults` as a complete per-stream `PreprocessConfig`: every field that shapes the features
/// set, so that [`pipeline_config`] gives the same pipeline over any service's defaults (only
/// the frame-size limit stays the service's). The trainer records this in a bundle's manifest
/// and the fusion service sends it back.
pub fn explicit_config(defaults: &PipelineDefaults) -> v1::PreprocessConfig {
    let f = &defaults.farneback;
    v1::PreprocessConfig {
        keyframe_threshold_px: Some(defaults.keyframe_threshold_px),
        output_width: Some(defaults.output_width),
        output_height: Some(defaults.output_height),
        bins: Some(defaults.bins),
        vessel_sigmas_px: defaults.vessel_sigmas_px.clone(),
        vessel_gain: Some(defaults.vessel_gain),
        farneback: Some(v1::FarnebackParams {
            pyr_scale: f.pyr_scale,
            levels: u32::try_from(f.levels).unwrap_or(u32::MAX),
            winsize: u32::try_from(f.winsize).unwrap_or(u32::MAX),
            iterations: u32::try_from(f.iterations).unwrap_or(u32::MAX),
            poly_n: u32::try_from(f.poly_n).unwrap_or(u32::MAX),
            poly_sigma: f.poly_sigma,
            gaussian_window: f.gaussian_window,
        }),
        vessel_resolution: match defaults.vessel_resolution {
            VesselResolution::Flow => v1::VesselResolution::Flow,
            VesselResolution::Full => v1::VesselResolution::Full,
        } as i32,
        flow_reduction: Some(u32::try_from(defaults.flow_reduction).unwrap_or(u32::MAX)),
        decision_reduction: Some(u32::try_from(defaults.decision_reduction).unwrap_or(u32::MAX)),
    }
}

fn encoding_name(e: v1::FrameEncoding) -> &'static str {
    match e {
        v1::FrameEncoding::Jpeg => "JPEG",
        v1::FrameEncoding::Png => "PNG",
        v1::FrameEncoding::RawRgb8 => "raw RGB8",
        v1::FrameEncoding::RawGray8 => "raw gray8",
        v1::FrameEncoding::Unspecified => "unspecified",
    }
}

fn sniff(bytes: &[u8]) -> &'static str {
    if bytes.starts_with(JPEG_SIGNATURE) {
        " (they look like JPEG)"
    } else if bytes.starts_with(PNG_SIGNATURE) {
        " (they look like PNG)"
    } else {
        ""
    }
}

/// The frame's bytes as the pipeline takes them, after every check that needs no decoding.
/// `max_pixels` is the stream's limit.
pub fn frame_bytes(frame: &v1::Frame, max_pixels: u64) -> Result<FrameBytes<'_>, FrameError> {
    let encoding = v1::FrameEncoding::try_from(frame.encoding).map_err(|_| {
        FrameError::invalid(
            "encoding",
            format!("encoding {} is not a FrameEncoding (JPEG 1, PNG 2, RAW_RGB8 3, RAW_GRAY8 4)", frame.encoding),
        )
    })?;
    let (w, h) = (frame.width, frame.height);
    if encoding == v1::FrameEncoding::Unspecified {
        return Err(FrameError::invalid(
            "encoding",
            "encoding is FRAME_ENCODING_UNSPECIFIED; set JPEG, PNG, RAW_RGB8 or RAW_GRAY8",
        ));
    }
    let name = encoding_name(encoding);
    if w == 0 || h == 0 {
        return Err(FrameError::invalid("empty", format!("declared size {w}x{h} is empty")));
    }
    let pixels = u64::from(w) * u64::from(h);
    if pixels > max_pixels {
        return Err(FrameError::limit(
            "too_large",
            format!("{w}x{h} is {pixels} pixels, more than the configured maximum of {max_pixels}"),
        ));
    }
    let (width, height) = (w as usize, h as usize);
    let data = frame.data.as_slice();
    let raw = |format: RawFormat, channels: u64| {
        let expected = pixels * channels;
        if data.len() as u64 != expected {
            return Err(FrameError::invalid(
                "byte_count",
                format!("declared {w}x{h} {name} needs {expected} bytes, got {}", data.len()),
            ));
        }
        Ok(FrameBytes::Raw { bytes: data, width, height, format })
    };
    match encoding {
        v1::FrameEncoding::RawRgb8 => raw(RawFormat::Rgb8, 3),
        v1::FrameEncoding::RawGray8 => raw(RawFormat::Gray8, 1),
        v1::FrameEncoding::Jpeg | v1::FrameEncoding::Png => {
            let signature = if encoding == v1::FrameEncoding::Jpeg { JPEG_SIGNATURE } else { PNG_SIGNATURE };
            if data.is_empty() {
                return Err(FrameError::invalid("signature", format!("declared {name} but the frame has no bytes")));
            }
            if !data.starts_with(signature) {
                return Err(FrameError::invalid(
                    "signature",
                    format!("declared {name} but the bytes do not start with a {name} signature{}", sniff(data)),
                ));
            }
            let (hw, hh) = capsule_vision::encoded_dimensions(data)
                .map_err(|e| FrameError::invalid("decode", format!("cannot read the {name} header: {e}")))?;
            if (hw, hh) != (width, height) {
                return Err(FrameError::invalid(
                    "header_size",
                    format!("declared {w}x{h} but the {name} header says {hw}x{hh}"),
                ));
            }
            Ok(FrameBytes::Encoded(data))
        }
        v1::FrameEncoding::Unspecified => Err(FrameError::internal("unspecified encoding passed the check")),
    }
}

/// What the pipeline refused in a frame that passed [`frame_bytes`], as an in-band error.
pub fn vision_error(e: &VisionError) -> FrameError {
    match e {
        VisionError::Decode(m) => FrameError::invalid("decode", format!("cannot decode the image: {m}")),
        VisionError::DimensionMismatch { a_width, a_height, b_width, b_height, .. } => FrameError::precondition(
            "frame_size",
            format!(
                "{a_width}x{a_height} differs from this stream's {b_width}x{b_height} frames \
                 (a stream keeps one frame size; open a new stream for another camera)"
            ),
        ),
        VisionError::SizeMismatch { .. } | VisionError::EmptyImage { .. } => {
            FrameError::invalid("byte_count", e.to_string())
        }
        VisionError::TooLarge { .. } => FrameError::limit("too_large", e.to_string()),
        VisionError::InvalidParameter { name: "frame", reason } => FrameError::limit("too_large", reason.clone()),
        other => FrameError::internal(format!("processing failed: {other}")),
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::config::DEFAULT_FARNEBACK;

    fn frame(encoding: v1::FrameEncoding, w: u32, h: u32, data: Vec<u8>) -> v1::Frame {
        v1::Frame { sequence: 1, timestamp_ns: 0, encoding: encoding as i32, width: w, height: h, data }
    }

    #[test]
    fn config_fields_are_named() {
        let d = PipelineDefaults::default();
        let p = pipeline_config(&d, None).unwrap();
        assert_eq!(p.tau, 20.0);
        assert_eq!(p.quantize.output_size, Some((160, 120)));
        let bad = |c: v1::PreprocessConfig, field: &str| {
            let e = pipeline_config(&d, Some(&c)).unwrap_err();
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
        let e = pipeline_config(&d, Some(&small)).unwrap_err();
        assert!(e.starts_with("vessel_sigmas_px [1.0, 2.0, 3.0, 4.0]") && e.contains("at least 2 px"), "{e}");
        let full = PipelineDefaults { vessel_resolution: VesselResolution::Full, ..d.clone() };
        assert_eq!(pipeline_config(&full, Some(&small)).unwrap().enhance_at, EnhanceAt::FullResolution);
        let c = v1::PreprocessConfig { vessel_gain: Some(0.0), bins: Some(256), ..Default::default() };
        let p = pipeline_config(&d, Some(&c)).unwrap();
        assert!(p.enhance.is_none());
        assert_eq!(p.quantize.bins, 256);
    }

    #[test]
    fn an_explicit_config_overrides_every_default_that_shapes_features() {
        let trained = PipelineDefaults {
            vessel_resolution: VesselResolution::Full,
            vessel_sigmas_px: vec![1.0, 2.0],
            keyframe_threshold_px: 8.0,
            flow_reduction: 2,
            decision_reduction: 8,
            bins: 512,
            ..PipelineDefaults::default()
        };
        let expected = pipeline_config(&trained, None).unwrap();
        let explicit = explicit_config(&trained);
        // Served by a service started with different defaults, the stream gets what it asks for.
        let other =
            PipelineDefaults { farneback: FarnebackParams { levels: 2, ..DEFAULT_FARNEBACK }, ..Default::default() };
        assert_ne!(pipeline_config(&other, None).unwrap(), expected);
        assert_eq!(pipeline_config(&other, Some(&explicit)).unwrap(), expected);
        assert_eq!(pipeline_config(&trained, Some(&explicit)).unwrap(), expected);
        let bad = v1::PreprocessConfig { vessel_resolution: 7, ..explicit.clone() };
        assert!(pipeline_config(&other, Some(&bad)).unwrap_err().starts_with("vessel_resolution 7"));
        let bad = v1::PreprocessConfig { flow_reduction: Some(0), ..explicit };
        assert!(pipeline_config(&other, Some(&bad)).unwrap_err().starts_with("flow_reduction 0"));
    }

    #[test]
    fn frames_are_checked_before_decoding() {
        let e = frame_bytes(&frame(v1::FrameEncoding::RawRgb8, 640, 480, vec![0; 1024]), 1 << 30).unwrap_err();
        assert_eq!(e.in_band(41).message, "frame 41: declared 640x480 raw RGB8 needs 921600 bytes, got 1024");
        assert_eq!(e.code, v1::ErrorCode::InvalidArgument);
        let e = frame_bytes(&frame(v1::FrameEncoding::RawGray8, 100, 100, vec![0; 10_000]), 9_999).unwrap_err();
        assert_eq!(e.code, v1::ErrorCode::ResourceExhausted);
        let e = frame_bytes(&frame(v1::FrameEncoding::Png, 2, 2, JPEG_SIGNATURE.to_vec()), 100).unwrap_err();
        assert!(e.detail.contains("look like JPEG"), "{}", e.detail);
        let mut f = frame(v1::FrameEncoding::Jpeg, 2, 2, vec![]);
        f.encoding = 17;
        assert_eq!(frame_bytes(&f, 100).unwrap_err().reason, "encoding");
        assert!(frame_bytes(&frame(v1::FrameEncoding::RawGray8, 2, 2, vec![0; 4]), 100).is_ok());
    }
}
