//! The preprocessing a model was trained with, as its manifest records it
//! (`training.preprocess`): a complete `capsule.v1.PreprocessConfig`, every field that shapes
//! the network's input set. The fusion service sends it to the preprocessing service on each
//! session, so that a model is served with its own preprocessing whatever that service's
//! defaults are.

use capsule_proto::v1;
use serde::{Deserialize, Serialize};

/// Farneback parameters, with OpenCV's meanings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FarnebackRecord {
    pub pyr_scale: f64,
    pub levels: u32,
    pub winsize: u32,
    pub iterations: u32,
    pub poly_n: u32,
    pub poly_sigma: f64,
    pub gaussian_window: bool,
}

/// Where the vessel enhancement runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VesselResolutionRecord {
    /// On the reduced frames the flow is computed on.
    Flow,
    /// On the decoded frame (the paper's order).
    Full,
}

/// A complete preprocessing configuration (the fields of `capsule.v1.PreprocessConfig`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreprocessRecord {
    pub keyframe_threshold_px: f64,
    pub output_width: u32,
    pub output_height: u32,
    pub bins: u32,
    pub vessel_sigmas_px: Vec<f64>,
    pub vessel_gain: f64,
    pub vessel_resolution: VesselResolutionRecord,
    pub flow_reduction: u32,
    pub decision_reduction: u32,
    pub farneback: FarnebackRecord,
}

impl PreprocessRecord {
    /// From a configuration with every field set; the error names the first missing one.
    pub fn from_proto(c: &v1::PreprocessConfig) -> Result<Self, String> {
        let need = |v: Option<u32>, name: &str| v.ok_or_else(|| format!("{name} is not set"));
        let f = c.farneback.as_ref().ok_or("farneback is not set")?;
        let vessel_resolution = match v1::VesselResolution::try_from(c.vessel_resolution) {
            Ok(v1::VesselResolution::Flow) => VesselResolutionRecord::Flow,
            Ok(v1::VesselResolution::Full) => VesselResolutionRecord::Full,
            _ => return Err(format!("vessel_resolution {} is not flow (1) or full (2)", c.vessel_resolution)),
        };
        if c.vessel_sigmas_px.is_empty() {
            return Err("vessel_sigmas_px is empty".into());
        }
        Ok(Self {
            keyframe_threshold_px: c.keyframe_threshold_px.ok_or("keyframe_threshold_px is not set")?,
            output_width: need(c.output_width, "output_width")?,
            output_height: need(c.output_height, "output_height")?,
            bins: need(c.bins, "bins")?,
            vessel_sigmas_px: c.vessel_sigmas_px.clone(),
            vessel_gain: c.vessel_gain.ok_or("vessel_gain is not set")?,
            vessel_resolution,
            flow_reduction: need(c.flow_reduction, "flow_reduction")?,
            decision_reduction: need(c.decision_reduction, "decision_reduction")?,
            farneback: FarnebackRecord {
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

    /// The per-stream configuration to send (every field set).
    pub fn to_proto(&self) -> v1::PreprocessConfig {
        let f = &self.farneback;
        v1::PreprocessConfig {
            keyframe_threshold_px: Some(self.keyframe_threshold_px),
            output_width: Some(self.output_width),
            output_height: Some(self.output_height),
            bins: Some(self.bins),
            vessel_sigmas_px: self.vessel_sigmas_px.clone(),
            vessel_gain: Some(self.vessel_gain),
            farneback: Some(v1::FarnebackParams {
                pyr_scale: f.pyr_scale,
                levels: f.levels,
                winsize: f.winsize,
                iterations: f.iterations,
                poly_n: f.poly_n,
                poly_sigma: f.poly_sigma,
                gaussian_window: f.gaussian_window,
            }),
            vessel_resolution: match self.vessel_resolution {
                VesselResolutionRecord::Flow => v1::VesselResolution::Flow,
                VesselResolutionRecord::Full => v1::VesselResolution::Full,
            } as i32,
            flow_reduction: Some(self.flow_reduction),
            decision_reduction: Some(self.decision_reduction),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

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
        }
    }

    #[test]
    fn a_record_round_trips_through_json_and_proto() {
        let record = PreprocessRecord::from_proto(&complete()).unwrap();
        let json = serde_json::to_string(&record).unwrap();
        assert!(json.contains("\"vessel_resolution\":\"flow\""), "{json}");
        let back: PreprocessRecord = serde_json::from_str(&json).unwrap();
        assert_eq!(back, record);
        assert_eq!(back.to_proto(), complete());
    }

    #[test]
    fn an_incomplete_config_names_what_is_missing() {
        let c = v1::PreprocessConfig { flow_reduction: None, ..complete() };
        assert_eq!(PreprocessRecord::from_proto(&c).unwrap_err(), "flow_reduction is not set");
        let c = v1::PreprocessConfig { vessel_resolution: 0, ..complete() };
        assert!(PreprocessRecord::from_proto(&c).unwrap_err().starts_with("vessel_resolution 0"));
    }
}
