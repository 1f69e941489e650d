//! The service's side of the edge: its clap defaults applied under a stream's wire
//! `PreprocessConfig`. The conversions themselves are `capsule_wire::vision`'s; the checks,
//! with their messages naming the field, are `capsule_vision::PreprocessSettings`'s.

use capsule_proto::v1;
use capsule_vision::PipelineConfig;

use crate::config::PipelineDefaults;

/// The pipeline configuration of one stream: `config`'s fields over `defaults`. Errors are
/// sentences naming the field (`bins 1 is not in 2..=65536`).
pub fn pipeline_config(
    defaults: &PipelineDefaults,
    config: Option<&v1::PreprocessConfig>,
) -> Result<PipelineConfig, String> {
    capsule_wire::vision::settings_over(&defaults.settings(), config)?.pipeline_config(defaults.max_frame_pixels)
}

/// `defaults` as a complete per-stream `PreprocessConfig`: every field that shapes the features
/// set, so that [`pipeline_config`] gives the same pipeline over any service's defaults (only
/// the frame-size limit stays the service's).
pub fn explicit_config(defaults: &PipelineDefaults) -> v1::PreprocessConfig {
    capsule_wire::vision::settings_to_proto(&defaults.settings())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use capsule_vision::{EnhanceAt, FarnebackParams};

    use super::*;
    use crate::config::{DEFAULT_FARNEBACK, VesselResolution};

    #[test]
    fn config_fields_are_named() {
        let d = PipelineDefaults::default();
        let p = pipeline_config(&d, None).unwrap();
        assert_eq!(p.tau, 20.0);
        assert_eq!(p.quantize.output_size, Some((160, 120)));
        let e = pipeline_config(&d, Some(&v1::PreprocessConfig { bins: Some(1), ..Default::default() })).unwrap_err();
        assert!(e.starts_with("bins"), "{e}");
        let small = v1::PreprocessConfig { vessel_sigmas_px: vec![1.0, 2.0, 3.0, 4.0], ..Default::default() };
        assert!(pipeline_config(&d, Some(&small)).is_err());
        let full = PipelineDefaults { vessel_resolution: VesselResolution::Full, ..d.clone() };
        assert_eq!(pipeline_config(&full, Some(&small)).unwrap().enhance_at, EnhanceAt::FullResolution);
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
}
