//! The preprocessing a model was trained with, as its manifest records it
//! (`training.preprocess`): the complete domain configuration
//! [`capsule_vision::PreprocessSettings`], every field that shapes the network's input. The
//! fusion service sends it to the preprocessing service on each session (converted at the edge
//! by `capsule_wire::vision::settings_to_proto`), so that a model is served with its own
//! preprocessing whatever that service's defaults are.
//!
//! The names below are the manifest's; the types are the vision crate's (one domain form).

/// A complete preprocessing configuration.
pub type PreprocessRecord = capsule_vision::PreprocessSettings;
/// Farneback parameters, with OpenCV's meanings.
pub type FarnebackRecord = capsule_vision::FarnebackSettings;
/// Where the vessel enhancement runs.
pub type VesselResolutionRecord = capsule_vision::VesselResolution;

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_record_round_trips_through_json() {
        let record = PreprocessRecord { keyframe_threshold_px: 8.0, vessel_gain: 1.0, ..Default::default() };
        let json = serde_json::to_string(&record).unwrap();
        assert!(json.contains("\"vessel_resolution\":\"flow\""), "{json}");
        let back: PreprocessRecord = serde_json::from_str(&json).unwrap();
        assert_eq!(back, record);
    }
}
