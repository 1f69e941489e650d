//! The network's forward pass in plain Rust, in f64, one step of one session at a time: the
//! specification of `docs/model.md` executed directly on [`Weights`], with no ONNX and no
//! tract. Tests compare the graphs against it; the trainer can compare burn against it.

use crate::error::InputError;
use crate::weights::{ANCHOR_LEN, LstmWeights, MAGNETIC_LEN, POSE_LEN, Tensor, Variant, Weights};
use crate::{ModelError, Result};

/// A session's state for the reference forward.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceState {
    /// Position (3, metres) then unit quaternion (w, x, y, z).
    pub pose: [f64; POSE_LEN],
    pub mag_h: Vec<f64>,
    pub mag_c: Vec<f64>,
    pub core_h: Vec<f64>,
    pub core_c: Vec<f64>,
    /// The core step's `anchor` input (fusion variant): camera position from a magnetic fit
    /// (3) and whether it is fresh (1 or 0). The caller sets it; the steps do not change it.
    pub anchor: [f64; ANCHOR_LEN],
}

impl ReferenceState {
    /// Zero recurrent state at `pose` (its quaternion normalised).
    pub fn new(weights: &Weights, pose: [f64; POSE_LEN]) -> Self {
        let hm = weights.config.magnetic_state_len();
        let hc = weights.config.core_hidden;
        let mut pose = pose;
        let n = (pose[3..7].iter().map(|v| v * v).sum::<f64>()).sqrt();
        if n > 0.0 {
            for v in &mut pose[3..7] {
                *v /= n;
            }
        }
        Self {
            pose,
            mag_h: vec![0.0; hm],
            mag_c: vec![0.0; hm],
            core_h: vec![0.0; hc],
            core_c: vec![0.0; hc],
            anchor: [0.0; ANCHOR_LEN],
        }
    }
}

/// Flow bin index to the CNN's input value: the bin centre in camera pixels, divided by
/// `flow_scale_px`.
pub fn dequantize(weights: &Weights, bin: f64) -> f64 {
    let c = &weights.config;
    let d = (bin + 0.5) * 2.0 * c.range_px / f64::from(c.bins) - c.range_px;
    d / weights.normalization.flow_scale_px
}

/// The 8 features the magnetic LSTM sees for raw input `magnetic` at `pose` (`docs/model.md`).
pub fn magnetic_features(weights: &Weights, magnetic: &[f64; MAGNETIC_LEN], pose: &[f64; POSE_LEN]) -> [f64; 8] {
    let n = &weights.normalization;
    let r = rotation_matrix(&[pose[3], pose[4], pose[5], pose[6]]);
    let valid = magnetic[6];
    let d = [magnetic[0] - pose[0], magnetic[1] - pose[1], magnetic[2] - pose[2]];
    let rd = mul_transpose(&r, &d);
    let ra = mul_transpose(&r, &[magnetic[3], magnetic[4], magnetic[5]]);
    let mut f = [0.0; 8];
    for i in 0..3 {
        f[i] = valid * rd[i] / n.mag_pos_scale_m;
        f[3 + i] = valid * ra[i];
    }
    f[6] = valid;
    f[7] = magnetic[7] / n.dt_scale_s;
    f
}

/// Checks the weights ([`Weights::validate`]) and that the state has their sizes, so that the
/// loops below cannot index out of range.
fn check(weights: &Weights, state: &ReferenceState) -> Result<()> {
    weights.validate()?;
    let c = &weights.config;
    let hm = c.magnetic_state_len();
    let sizes = [
        ("mag_h", state.mag_h.len(), hm),
        ("mag_c", state.mag_c.len(), hm),
        ("core_h", state.core_h.len(), c.core_hidden),
        ("core_c", state.core_c.len(), c.core_hidden),
    ];
    for (what, got, expected) in sizes {
        if got != expected {
            return Err(InputError::StateSize { session: 0, what, got, expected }.into());
        }
    }
    Ok(())
}

/// One magnetic step: updates `state.mag_h`, `state.mag_c` from the raw input (`docs/model.md`:
/// position 3, axis 3, valid, dt). The pose is unchanged. The weights are validated first.
pub fn magnetic_step(weights: &Weights, magnetic: &[f64; MAGNETIC_LEN], state: &mut ReferenceState) -> Result<()> {
    let lstm = weights.magnetic.as_ref().ok_or(InputError::NoMagneticGraph { variant: weights.config.variant })?;
    check(weights, state)?;
    let x = magnetic_features(weights, magnetic, &state.pose);
    let (h, c) = lstm_cell(lstm, &x, &state.mag_h, &state.mag_c);
    state.mag_h = h;
    state.mag_c = c;
    Ok(())
}

/// One core step on planar flow bin indices (`2 * H * W`, x plane then y plane): updates
/// `state.pose`, `state.core_h`, `state.core_c` (reading `state.anchor` for the fusion
/// variant). The weights are validated first.
pub fn core_step(weights: &Weights, flow_bins: &[f64], state: &mut ReferenceState) -> Result<()> {
    check(weights, state)?;
    let c = &weights.config;
    let n = &weights.normalization;
    if flow_bins.len() != c.flow_len() {
        return Err(ModelError::Input(InputError::FlowLength {
            session: 0,
            got: flow_bins.len(),
            expected: c.flow_len(),
            width: c.flow_width,
            height: c.flow_height,
        }));
    }
    // 1-2. De-quantisation, CNN, feature layer.
    let mut x: Vec<f64> = flow_bins.iter().map(|&b| dequantize(weights, b)).collect();
    let (mut ch, mut h, mut w) = (2, c.flow_height, c.flow_width);
    for conv in &weights.convs {
        let (y, oh, ow) = conv3x3_s2(&x, ch, h, w, &conv.weight, &conv.bias);
        x = y.into_iter().map(relu).collect();
        ch = conv.bias.data.len();
        h = oh;
        w = ow;
    }
    let feature: Vec<f64> = linear(&weights.feature.weight, &weights.feature.bias, &x).into_iter().map(relu).collect();

    // 3-4. Core input: [feature, mag_h (fusion), (p - center) / scale, q].
    let mut input = feature;
    if c.variant == Variant::Fusion {
        input.extend_from_slice(&state.mag_h);
    }
    for i in 0..3 {
        input.push((state.pose[i] - n.pos_center_m[i]) / n.pos_scale_m);
    }
    input.extend_from_slice(&state.pose[3..7]);

    // 5. Core LSTM, 6. head.
    let (hn, cn) = lstm_cell(&weights.core, &input, &state.core_h, &state.core_c);
    let u = linear(&weights.head.weight, &weights.head.bias, &hn);
    let rho = [u[0] * n.t_scale_m, u[1] * n.t_scale_m, u[2] * n.t_scale_m];
    let omega = [u[3] * n.r_scale_rad, u[4] * n.r_scale_rad, u[5] * n.r_scale_rad];

    // 7-8. Exponential and composition.
    let (t, q_inc) = exp_se3(&rho, &omega);
    let mut pose = compose(&state.pose, &t, &q_inc);
    // 9. Magnetic anchor (fusion variant).
    if let (Variant::Fusion, Some(gain)) = (c.variant, &weights.gain) {
        let k = sigmoid(linear(&gain.weight, &gain.bias, &hn)[0]) * state.anchor[3];
        for (p, a) in pose.iter_mut().zip(&state.anchor).take(3) {
            *p += k * (a - *p);
        }
    }
    state.pose = pose;
    state.core_h = hn;
    state.core_c = cn;
    Ok(())
}

/// SE(3) exponential as the graph computes it (`docs/model.md` step 7), in f64: returns the
/// translation `V rho` and the rotation quaternion `(w, x, y, z)`.
pub fn exp_se3(rho: &[f64; 3], omega: &[f64; 3]) -> ([f64; 3], [f64; 4]) {
    let theta = (dot(omega, omega) + crate::onnx::THETA_EPSILON_SQ).sqrt();
    let half = 0.5 * theta;
    let k = half.sin() / theta;
    let q = [half.cos(), k * omega[0], k * omega[1], k * omega[2]];
    let sinc = half.sin() / half;
    let a = 0.5 * sinc * sinc;
    let b = if theta < crate::onnx::SERIES_THRESHOLD {
        1.0 / 6.0 - theta * theta / 120.0
    } else {
        (theta - theta.sin()) / (theta * theta * theta)
    };
    let wr = cross(omega, rho);
    let wwr = cross(omega, &wr);
    let t = [0, 1, 2].map(|i| rho[i] + a * wr[i] + b * wwr[i]);
    (t, q)
}

/// `p' = p + R(q) t`, `q' = normalise(q q_inc)`.
pub fn compose(pose: &[f64; POSE_LEN], t: &[f64; 3], q_inc: &[f64; 4]) -> [f64; POSE_LEN] {
    let q = [pose[3], pose[4], pose[5], pose[6]];
    let r = rotation_matrix(&q);
    let rt = mul(&r, t);
    let qn = quat_mul(&q, q_inc);
    let norm = qn.iter().map(|v| v * v).sum::<f64>().sqrt();
    [pose[0] + rt[0], pose[1] + rt[1], pose[2] + rt[2], qn[0] / norm, qn[1] / norm, qn[2] / norm, qn[3] / norm]
}

/// Hamilton product of `(w, x, y, z)` quaternions.
pub fn quat_mul(a: &[f64; 4], b: &[f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

/// Rotation matrix (row-major) of a unit quaternion `(w, x, y, z)`.
pub fn rotation_matrix(q: &[f64; 4]) -> [[f64; 3]; 3] {
    let [w, x, y, z] = *q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

fn mul(r: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

fn mul_transpose(r: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2])
}

fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn relu(v: f64) -> f64 {
    v.max(0.0)
}

fn sigmoid(v: f64) -> f64 {
    1.0 / (1.0 + (-v).exp())
}

/// `y = W x + b` with `W` `[out, in]`.
fn linear(weight: &Tensor, bias: &Tensor, x: &[f64]) -> Vec<f64> {
    let out = bias.data.len();
    let input = x.len();
    (0..out)
        .map(|o| {
            let row = &weight.data[o * input..(o + 1) * input];
            f64::from(bias.data[o]) + row.iter().zip(x).map(|(&w, &v)| f64::from(w) * v).sum::<f64>()
        })
        .collect()
}

/// LSTM cell, gates i, f, g, o.
fn lstm_cell(w: &LstmWeights, x: &[f64], h: &[f64], c: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let hidden = h.len();
    let input = x.len();
    let z: Vec<f64> = (0..4 * hidden)
        .map(|r| {
            let wi = &w.w_ih.data[r * input..(r + 1) * input];
            let wh = &w.w_hh.data[r * hidden..(r + 1) * hidden];
            f64::from(w.bias.data[r])
                + wi.iter().zip(x).map(|(&a, &b)| f64::from(a) * b).sum::<f64>()
                + wh.iter().zip(h).map(|(&a, &b)| f64::from(a) * b).sum::<f64>()
        })
        .collect();
    let mut hn = vec![0.0; hidden];
    let mut cn = vec![0.0; hidden];
    for j in 0..hidden {
        let i = sigmoid(z[j]);
        let f = sigmoid(z[hidden + j]);
        let g = z[2 * hidden + j].tanh();
        let o = sigmoid(z[3 * hidden + j]);
        cn[j] = f * c[j] + i * g;
        hn[j] = o * cn[j].tanh();
    }
    (hn, cn)
}

/// 3x3, stride 2, padding 1 convolution of a `[ch, h, w]` map; returns the map and its size.
fn conv3x3_s2(x: &[f64], ch: usize, h: usize, w: usize, weight: &Tensor, bias: &Tensor) -> (Vec<f64>, usize, usize) {
    let out = bias.data.len();
    let (oh, ow) = (h.div_ceil(2), w.div_ceil(2));
    let mut y = vec![0.0; out * oh * ow];
    for o in 0..out {
        for r in 0..oh {
            for col in 0..ow {
                let mut s = f64::from(bias.data[o]);
                for i in 0..ch {
                    for ky in 0..3 {
                        let yy = (2 * r + ky) as isize - 1;
                        if yy < 0 || yy >= h as isize {
                            continue;
                        }
                        for kx in 0..3 {
                            let xx = (2 * col + kx) as isize - 1;
                            if xx < 0 || xx >= w as isize {
                                continue;
                            }
                            let wv = weight.data[((o * ch + i) * 3 + ky) * 3 + kx];
                            s += f64::from(wv) * x[(i * h + yy as usize) * w + xx as usize];
                        }
                    }
                }
                y[(o * oh + r) * ow + col] = s;
            }
        }
    }
    (y, oh, ow)
}
