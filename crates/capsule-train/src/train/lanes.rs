//! Sessions ready for tensors ([`Prepared`]), lanes of consecutive core steps and their
//! batches, and running a batch of lanes through the network (training and prediction).

use burn::tensor::{Device, Tensor};
use capsule_model::weights::{ANCHOR_LEN, MAGNETIC_LEN, POSE_LEN};

use super::config::InitialPose;
use super::loss::pose_loss;
use crate::TrainError;
use crate::features::{SessionFeatures, pose_to_array};
use crate::net::{FusionNet, NetState, matrix, read};
use crate::rng::Rng;

/// A session ready for tensors: its features, truth as f32 arrays, the magnetic inputs and which
/// of them precede each keyframe.
#[derive(Debug)]
pub struct Prepared {
    pub features: SessionFeatures,
    /// Per keyframe, `[x, y, z, w, qx, qy, qz]`.
    pub truth: Vec<[f32; POSE_LEN]>,
    /// Per magnetic pose, the network's raw input (`docs/model.md`).
    pub magnetic: Vec<[f32; MAGNETIC_LEN]>,
    /// Per keyframe `k >= 1`, the magnetic poses applied before its core step.
    pub mag_range: Vec<(usize, usize)>,
    /// Per magnetic pose, the camera position it implies through the hand-eye calibration
    /// (`None` for an invalid fit): what the fusion service puts in `MagneticInput`.
    pub camera: Vec<Option<[f32; 3]>>,
    /// Per keyframe, the core step's magnetic anchor (`docs/model.md` step 9): the camera
    /// position of the latest valid fit among the poses applied before it, fresh flag 1, or
    /// the previous anchor with fresh flag 0 when there is none (as `capsule_model::State`).
    pub anchor: Vec<[f32; ANCHOR_LEN]>,
}

impl Prepared {
    pub fn new(features: SessionFeatures) -> Self {
        let truth = features.keyframes.iter().map(|k| pose_to_array(&k.truth).map(|v| v as f32)).collect();
        let mut magnetic = Vec::with_capacity(features.magnetic.len());
        let mut previous: Option<u64> = None;
        for m in &features.magnetic {
            let dt = previous.map_or(0.0, |p| (m.timestamp_ns.saturating_sub(p) as f64 * 1e-9).clamp(0.0, 1.0));
            previous = Some(m.timestamp_ns);
            let mut raw = [0f32; MAGNETIC_LEN];
            if m.valid {
                for i in 0..3 {
                    raw[i] = m.position[i] as f32;
                    raw[3 + i] = m.axis[i] as f32;
                }
                raw[6] = 1.0;
            }
            raw[7] = dt as f32;
            magnetic.push(raw);
        }
        let times: Vec<u64> = features.magnetic.iter().map(|m| m.timestamp_ns).collect();
        let upto = |t: u64| times.partition_point(|&x| x <= t);
        let mut mag_range = vec![(0, 0)];
        for k in 1..features.keyframes.len() {
            let lo = if k == 1 { 0 } else { upto(features.keyframes[k - 1].timestamp_ns) };
            let hi = upto(features.keyframes[k].timestamp_ns);
            mag_range.push((lo, hi.max(lo)));
        }
        let camera: Vec<Option<[f32; 3]>> = features
            .magnetic
            .iter()
            .map(|m| features.camera_pose_of(m).map(|p| p.translation.vector.map(|v| v as f32).into()))
            .collect();
        let mut anchor = Vec::with_capacity(mag_range.len());
        let mut current = [0f32; ANCHOR_LEN];
        for &(lo, hi) in &mag_range {
            current[3] = 0.0;
            if let Some(p) = camera[lo..hi].iter().rev().find_map(|c| *c) {
                current = [p[0], p[1], p[2], 1.0];
            }
            anchor.push(current);
        }
        Self { features, truth, magnetic, mag_range, camera, anchor }
    }

    pub fn keyframes(&self) -> usize {
        self.truth.len()
    }
}

/// A run of consecutive core steps of one session: it starts at keyframe `start` (initial
/// pose, zero state) and steps keyframes `start + 1 ..= last`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Lane {
    pub session: usize,
    pub start: usize,
    pub last: usize,
}

impl Lane {
    pub fn steps(&self) -> usize {
        self.last - self.start
    }
}

/// Cuts every session into lanes of `len` steps from a random offset.
pub(crate) fn make_lanes(sessions: &[Prepared], len: usize, rng: &mut Rng) -> Vec<Lane> {
    let mut lanes = Vec::new();
    for (i, s) in sessions.iter().enumerate() {
        let last = s.keyframes() - 1;
        let offset = rng.below(len);
        let mut start = 0;
        let mut end = if offset == 0 { len } else { offset };
        while start < last {
            let stop = end.min(last);
            lanes.push(Lane { session: i, start, last: stop });
            start = stop;
            end = start + len;
        }
    }
    lanes
}

/// Inputs of one core step for a batch of lanes.
struct StepBatch {
    flow: Vec<f32>,
    truth: Vec<f32>,
    mask: Vec<f32>,
    magnetic: Vec<f32>,
    mag_mask: Vec<f32>,
    anchor: Vec<f32>,
    samples: usize,
}

/// Step `j` (0-based) of each lane. Lanes past their end get mask 0 and neutral inputs.
fn step_batch(sessions: &[Prepared], lanes: &[Lane], j: usize, flow_len: usize, neutral_bin: f32) -> StepBatch {
    let n = lanes.len();
    let key = |l: &Lane| {
        let k = l.start + 1 + j;
        (k <= l.last).then_some(k)
    };
    let samples = lanes
        .iter()
        .filter_map(|l| key(l).map(|k| sessions[l.session].mag_range[k]))
        .map(|(lo, hi)| hi - lo)
        .max()
        .unwrap_or(0);
    let mut b = StepBatch {
        flow: Vec::with_capacity(n * flow_len),
        truth: Vec::with_capacity(n * POSE_LEN),
        mask: Vec::with_capacity(n),
        magnetic: vec![0.0; n * samples * MAGNETIC_LEN],
        mag_mask: vec![0.0; n * samples],
        anchor: Vec::with_capacity(n * ANCHOR_LEN),
        samples,
    };
    for (row, l) in lanes.iter().enumerate() {
        let s = &sessions[l.session];
        match key(l) {
            Some(k) => {
                b.flow.extend(s.features.keyframes[k].flow.iter().map(|&v| f32::from(v)));
                b.truth.extend_from_slice(&s.truth[k]);
                b.mask.push(1.0);
                b.anchor.extend_from_slice(&s.anchor[k]);
                let (lo, hi) = s.mag_range[k];
                for (i, raw) in s.magnetic[lo..hi].iter().enumerate() {
                    let at = (row * samples + i) * MAGNETIC_LEN;
                    b.magnetic[at..at + MAGNETIC_LEN].copy_from_slice(raw);
                    b.mag_mask[row * samples + i] = 1.0;
                }
            }
            None => {
                b.flow.extend(std::iter::repeat_n(neutral_bin, flow_len));
                b.truth.extend_from_slice(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
                b.mask.push(0.0);
                b.anchor.extend_from_slice(&[0.0; ANCHOR_LEN]);
            }
        }
    }
    b
}

pub(crate) fn initial_poses(sessions: &[Prepared], lanes: &[Lane], policy: InitialPose, device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(lanes.len() * POSE_LEN);
    for l in lanes {
        let p = policy.pose(&sessions[l.session].features, l.start);
        v.extend(pose_to_array(&p).map(|x| x as f32));
    }
    matrix(v, lanes.len(), POSE_LEN, device)
}

/// Runs steps `from..from + count` of `lanes` from `state`. With `train`, returns the summed
/// masked loss (a graph to back-propagate) and the number of keyframes in it; `poses`
/// receives each step's predicted poses (`[N * 7]`) when given.
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_steps(
    net: &FusionNet,
    sessions: &[Prepared],
    lanes: &[Lane],
    from: usize,
    count: usize,
    mut state: NetState,
    beta: f32,
    dropout: Option<(&mut Rng, f64)>,
    mut poses: Option<&mut Vec<Vec<f32>>>,
) -> Result<(NetState, Option<Tensor<2>>, f64), TrainError> {
    let cfg = &net.config;
    let device = state.pose.device();
    let n = lanes.len();
    let flow_len = 2 * cfg.flow_width * cfg.flow_height;
    let neutral_bin = (cfg.bins / 2) as f32;
    let mut total: Option<Tensor<2>> = None;
    let mut keyframes = 0.0;
    let mut dropout = dropout;
    for j in from..from + count {
        let b = step_batch(sessions, lanes, j, flow_len, neutral_bin);
        let active: f64 = b.mask.iter().map(|&m| f64::from(m)).sum();
        if active == 0.0 {
            break;
        }
        if let (Some(h), Some(c)) = (state.mag_h.take(), state.mag_c.take()) {
            let (h, c) = if b.samples > 0 {
                let raw = Tensor::<3>::from_data(
                    burn::tensor::TensorData::new(b.magnetic, vec![n, b.samples, MAGNETIC_LEN]),
                    &device,
                );
                let mask = matrix(b.mag_mask, n, b.samples, &device);
                net.magnetic_sequence(raw, mask, &state.pose, h, c)
            } else {
                (h, c)
            };
            state.mag_h = Some(h);
            state.mag_c = Some(c);
        }
        let flow = Tensor::<4>::from_data(
            burn::tensor::TensorData::new(b.flow, vec![n, 2, cfg.flow_height, cfg.flow_width]),
            &device,
        );
        let mask_tensor = match dropout.as_mut() {
            Some((rng, p)) if *p > 0.0 => {
                let keep = 1.0 - *p;
                let values =
                    (0..n * cfg.feature).map(|_| if rng.unit() < keep { (1.0 / keep) as f32 } else { 0.0 }).collect();
                Some(matrix(values, n, cfg.feature, &device))
            }
            _ => None,
        };
        let anchor = matrix(b.anchor, n, ANCHOR_LEN, &device);
        let (pose, h, c) = net.core_step(
            flow,
            &state.pose,
            state.mag_h.as_ref(),
            Some(&anchor),
            state.core_h,
            state.core_c,
            mask_tensor,
        );
        if let Some(out) = poses.as_deref_mut() {
            out.push(read(pose.clone())?);
        }
        if dropout.is_some() {
            let truth = matrix(b.truth, n, POSE_LEN, &device);
            let mask = matrix(b.mask, n, 1, &device);
            let l = (pose_loss(&pose, &truth, beta) * mask).sum_dim(0);
            total = Some(match total {
                None => l,
                Some(t) => t + l,
            });
            keyframes += active;
        }
        state = NetState { pose, mag_h: state.mag_h, mag_c: state.mag_c, core_h: h, core_c: c };
    }
    Ok((state, total, keyframes))
}

/// Poses predicted for every keyframe after the first of each session, run from its start as
/// the service would (no dropout). `net` should be on a plain device.
pub(crate) fn predict_sessions(
    net: &FusionNet,
    sessions: &[Prepared],
    policy: InitialPose,
    device: &Device,
) -> Result<Vec<Vec<[f64; 7]>>, TrainError> {
    let lanes: Vec<Lane> =
        sessions.iter().enumerate().map(|(i, s)| Lane { session: i, start: 0, last: s.keyframes() - 1 }).collect();
    let longest = lanes.iter().map(Lane::steps).max().unwrap_or(0);
    let state = NetState::zeros(net, initial_poses(sessions, &lanes, policy, device));
    let mut steps = Vec::with_capacity(longest);
    run_steps(net, sessions, &lanes, 0, longest, state, 1.0, None, Some(&mut steps))?;
    let mut out: Vec<Vec<[f64; 7]>> = lanes.iter().map(|l| Vec::with_capacity(l.steps())).collect();
    for (j, values) in steps.iter().enumerate() {
        for (row, l) in lanes.iter().enumerate() {
            if j < l.steps() {
                let mut p = [0f64; 7];
                for (i, v) in p.iter_mut().enumerate() {
                    *v = f64::from(values[row * POSE_LEN + i]);
                }
                out[row].push(p);
            }
        }
    }
    Ok(out)
}
