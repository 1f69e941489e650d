//! Vision front end of the capsule localisation pipeline (the fusion paper, sections 2.1-2.2):
//! decoding frames into grey `f32` planes, Frangi vesselness and vessel enhancement, Farneback
//! dense optical flow, keyframe selection and flow quantisation for the network.
//!
//! No I/O framework and no gRPC here: the `preprocess` service and the CLI call these functions.
//!
//! | module | what |
//! | --- | --- |
//! | [`image`] | [`Plane`] (grey `f32`, 0..255 scale), PNG/JPEG/raw decoding, BT.601 grey |
//! | [`conv`] | the shared separable-filter engine: borders, row and column passes, box sums |
//! | [`kernel`] | Gaussian kernels (OpenCV's and scipy's) |
//! | [`resize`] | bilinear and area-averaging resizes (OpenCV's geometry) |
//! | [`farneback`] | OpenCV-compatible Farneback flow, with reusable per-frame expansions |
//! | [`mod@frangi`] | scikit-image-compatible Frangi vesselness and the vessel enhancement |
//! | [`keyframe`] | the paper's five-step keyframe selection |
//! | [`quantize`] | 1024-bin flow quantisation and reduction to the network's size |
//! | [`pipeline`] | the whole per-frame path for one stream, with per-stage timings |
//! | [`settings`] | [`PreprocessSettings`]: the one domain form of a preprocessing configuration (serde), its defaults |
//! | [`session`] | [`PreprocessSession`]: one stream's core, frames checked and answered in order |
//! | [`flow`], [`npy`] | `.flo` and `.npy` files, end-point error |

pub mod budget;
pub mod conv;
pub mod error;
pub mod farneback;
pub mod flow;
pub mod frangi;
pub mod image;
pub mod kernel;
pub mod keyframe;
pub mod npy;
pub mod pipeline;
pub mod quantize;
pub mod resize;
pub mod session;
pub mod settings;

pub use error::{Result, VisionError};
pub use farneback::{
    Farneback, FarnebackParams, OPTFLOW_FARNEBACK_GAUSSIAN, OPTFLOW_USE_INITIAL_FLOW, PreparedFrame,
    calc_optical_flow_farneback,
};
pub use flow::{FlowField, mean_endpoint_error};
pub use frangi::{EnhanceParams, FrangiParams, enhance_vessels, frangi, frangi_parallel};
pub use image::{FrameBytes, Plane, RawFormat, decode, decode_frame, encoded_dimensions, from_raw};
pub use keyframe::{DEFAULT_TAU, KeyframeDecision, KeyframeSelector};
pub use pipeline::{
    DEFAULT_REDUCED_VESSEL_SIGMAS_PX, EnhanceAt, FrameOutcome, FrameResult, Pipeline, PipelineConfig, StageTimings,
};
pub use quantize::{QuantizeParams, QuantizedFlow, quantize_flow, reduce_flow};
pub use session::{Frame, FrameAnswer, FrameEncoding, FrameRejection, PreprocessSession, RejectKind};
pub use settings::{
    DEFAULT_KEYFRAME_THRESHOLD_PX, DEFAULT_MAX_FRAME_PIXELS, FarnebackSettings, PreprocessSettings, VesselResolution,
};
