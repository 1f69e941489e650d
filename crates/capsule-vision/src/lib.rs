//! Vision front end of the capsule localisation pipeline (the fusion paper, sections 2.1-2.2):
//! decoding frames into grey `f32` planes, Frangi vesselness and vessel enhancement, Farneback
//! dense optical flow, keyframe selection and flow quantisation for the network.
//!
//! No I/O framework and no gRPC here: the `preprocess` service and the CLI call these functions.

pub mod conv;
pub mod error;
pub mod farneback;
pub mod flow;
pub mod image;
pub mod npy;

pub use error::{Result, VisionError};
pub use farneback::{Farneback, FarnebackParams, PreparedFrame, calc_optical_flow_farneback};
pub use flow::{FlowField, mean_endpoint_error};
pub use image::{FrameBytes, Plane, RawFormat, decode, decode_frame, encoded_dimensions, from_raw};
pub mod frangi;
pub use frangi::{EnhanceParams, FrangiParams, enhance_vessels, frangi, frangi_parallel};
pub mod keyframe;
pub mod quantize;
pub use keyframe::{DEFAULT_TAU, KeyframeDecision, KeyframeSelector};
pub use quantize::{QuantizeParams, QuantizedFlow, quantize_flow, reduce_flow};
pub mod pipeline;
pub use pipeline::{FrameOutcome, FrameResult, Pipeline, PipelineConfig, StageTimings};
