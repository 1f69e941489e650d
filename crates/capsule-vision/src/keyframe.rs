//! Keyframe selection, exactly the paper's five steps (section 2.1.2):
//!
//! 1. take a candidate frame and compute the Farneback flow between the reference keyframe and
//!    it;
//! 2. compute the magnitude of the flow vector at every pixel;
//! 3. sum the magnitudes;
//! 4. divide by the number of pixels;
//! 5. if that mean is below `tau` go on to the next frame; otherwise the candidate is a keyframe
//!    and becomes the new reference.
//!
//! The first frame of a stream is the first reference keyframe. The reference's polynomial
//! expansion is kept ([`PreparedFrame`]) and reused for every candidate, so each frame is
//! expanded once.

use crate::error::{Result, invalid};
use crate::farneback::{Farneback, PreparedFrame};
use crate::flow::FlowField;
use crate::image::Plane;

/// The paper's threshold: 20 pixels of mean flow magnitude (less than about 75% overlap).
pub const DEFAULT_TAU: f64 = 20.0;

/// What [`KeyframeSelector::push`] decided for one frame.
#[derive(Debug, Clone)]
pub enum KeyframeDecision {
    /// The first frame: it becomes the reference keyframe, there is no flow yet.
    First,
    /// Mean magnitude below `tau`: not a keyframe, the reference stays.
    Skip {
        /// Mean flow magnitude to the reference (pixels).
        mean_magnitude: f64,
    },
    /// Mean magnitude at least `tau`: a new keyframe, now the reference.
    Keyframe {
        /// Mean flow magnitude to the previous reference (pixels).
        mean_magnitude: f64,
        /// Flow from the previous reference keyframe to this one (what the network is fed).
        flow: FlowField,
    },
}

impl KeyframeDecision {
    /// Whether the frame is (now) the reference keyframe.
    pub fn is_keyframe(&self) -> bool {
        !matches!(self, KeyframeDecision::Skip { .. })
    }
}

/// A small state machine over a stream of frames of one size.
#[derive(Debug)]
pub struct KeyframeSelector {
    flow: Farneback,
    tau: f64,
    reference: Option<PreparedFrame>,
}

impl KeyframeSelector {
    /// A selector with threshold `tau` (pixels, `>= 0`, finite).
    pub fn new(flow: Farneback, tau: f64) -> Result<Self> {
        if !(tau >= 0.0 && tau.is_finite()) {
            return Err(invalid("tau", format!("{tau} must be >= 0 and finite")));
        }
        Ok(Self { flow, tau, reference: None })
    }

    /// The threshold.
    pub fn tau(&self) -> f64 {
        self.tau
    }

    /// Whether a reference keyframe is set.
    pub fn has_reference(&self) -> bool {
        self.reference.is_some()
    }

    /// Forgets the reference: the next frame starts a new sequence.
    pub fn reset(&mut self) {
        self.reference = None;
    }

    /// Processes the next frame (grey, 0..255 scale, same size as the reference).
    pub fn push(&mut self, frame: &Plane) -> Result<KeyframeDecision> {
        let candidate = self.flow.prepare(frame)?;
        let Some(reference) = &self.reference else {
            self.reference = Some(candidate);
            return Ok(KeyframeDecision::First);
        };
        let flow = self.flow.flow_prepared(reference, &candidate, None)?;
        let mean_magnitude = flow.mean_magnitude();
        if mean_magnitude < self.tau {
            Ok(KeyframeDecision::Skip { mean_magnitude })
        } else {
            self.reference = Some(candidate);
            Ok(KeyframeDecision::Keyframe { mean_magnitude, flow })
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::farneback::FarnebackParams;

    /// A smooth texture shifted by `dx` pixels.
    fn texture(dx: f32) -> Plane {
        let (w, h) = (96, 72);
        let data = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32 - dx, (i / w) as f32);
                128.0 + 60.0 * (x * 0.21).sin() * (y * 0.17).cos() + 30.0 * (x * 0.07 + y * 0.05).sin()
            })
            .collect();
        Plane::from_vec(w, h, data).unwrap()
    }

    #[test]
    fn five_steps() {
        let fb = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
        let mut sel = KeyframeSelector::new(fb, 2.0).unwrap();
        assert!(matches!(sel.push(&texture(0.0)).unwrap(), KeyframeDecision::First));
        // 1 px from the reference: below tau.
        match sel.push(&texture(1.0)).unwrap() {
            KeyframeDecision::Skip { mean_magnitude } => {
                assert!((mean_magnitude - 1.0).abs() < 0.2, "{mean_magnitude}")
            }
            d => panic!("{d:?}"),
        }
        // 3 px from the (unchanged) reference: a keyframe; the flow is returned.
        match sel.push(&texture(3.0)).unwrap() {
            KeyframeDecision::Keyframe { mean_magnitude, flow } => {
                assert!(mean_magnitude >= 2.0);
                assert!((flow.get(48, 36).unwrap().0 - 3.0).abs() < 0.1);
            }
            d => panic!("{d:?}"),
        }
        // The reference moved to the 3 px frame: 4 px is 1 px away now.
        assert!(matches!(sel.push(&texture(4.0)).unwrap(), KeyframeDecision::Skip { .. }));
        // A frame of another size is an error, and the state survives it.
        assert!(sel.push(&Plane::filled(10, 10, 0.0).unwrap()).is_err());
        assert!(sel.has_reference());
        sel.reset();
        assert!(matches!(sel.push(&texture(9.0)).unwrap(), KeyframeDecision::First));
    }

    #[test]
    fn tau_is_validated_and_mean_is_exact() {
        let fb = Farneback::new(FarnebackParams::OPENCV_DEFAULTS).unwrap();
        assert!(KeyframeSelector::new(fb.clone(), -1.0).is_err());
        assert!(KeyframeSelector::new(fb.clone(), f64::NAN).is_err());
        assert_eq!(KeyframeSelector::new(fb, DEFAULT_TAU).unwrap().tau(), 20.0);
        // Steps 2-4: sum of per-pixel magnitudes over the pixel count.
        let f = FlowField::from_interleaved(2, 1, vec![3.0, 4.0, 0.0, 0.0]).unwrap();
        assert!((f.mean_magnitude() - 2.5).abs() < 1e-12);
    }
}
