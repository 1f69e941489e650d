//! The fusion network in burn, exactly as `docs/model.md` specifies it, and its conversion to
//! and from `capsule_model::Weights` (the hand-off to the ONNX writer).
//!
//! Parameters are stored as burn multiplies them (`x W` with `W` `[in, out]`); the conversion
//! transposes to the contract's `[out, in]`. The same functions serve training (on an autodiff
//! device, with a dropout mask) and inference (on a plain device, no mask): there is one
//! forward pass.

use burn::module::{Module, Param};
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Tensor, TensorData};
use capsule_model::weights::{MAGNETIC_FEATURES, MAGNETIC_LEN, POSE_LEN};
use capsule_model::{Conv, Linear, LstmWeights, NetConfig, Normalization, Variant, Weights};

use crate::TrainError;
use crate::rng::Rng;

/// Below this rotation angle the `(theta - sin theta) / theta^3` coefficient uses its series.
pub const SERIES_THETA: f32 = 0.05;

/// `y = x W + b`, `W` `[in, out]`.
#[derive(Module, Debug)]
pub struct Dense {
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl Dense {
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight.val()) + self.bias.val().unsqueeze::<2>()
    }
}

/// A 3x3, stride-2, padding-1 convolution with bias.
#[derive(Module, Debug)]
pub struct ConvLayer {
    /// `[out, in, 3, 3]`.
    pub weight: Param<Tensor<4>>,
    pub bias: Param<Tensor<1>>,
}

impl ConvLayer {
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        conv2d(x, self.weight.val(), Some(self.bias.val()), ConvOptions::new([2, 2], [1, 1], [1, 1], 1))
    }
}

/// An LSTM cell with gates in the order input, forget, cell, output: `w_ih` `[in, 4H]`,
/// `w_hh` `[H, 4H]`, `bias` `[4H]` (one bias: the contract sums the two).
#[derive(Module, Debug)]
pub struct LstmCell {
    pub w_ih: Param<Tensor<2>>,
    pub w_hh: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl LstmCell {
    pub fn hidden(&self) -> usize {
        self.w_hh.val().dims()[0]
    }

    /// One step given the input projection `x W_ih` (computed ahead for a whole sequence).
    pub fn step_projected(&self, xw: Tensor<2>, h: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let n = self.hidden();
        let z = xw + h.matmul(self.w_hh.val()) + self.bias.val().unsqueeze::<2>();
        let i = sigmoid(z.clone().narrow(1, 0, n));
        let f = sigmoid(z.clone().narrow(1, n, n));
        let g = tanh(z.clone().narrow(1, 2 * n, n));
        let o = sigmoid(z.narrow(1, 3 * n, n));
        let c = f * c + i * g;
        let h = o * tanh(c.clone());
        (h, c)
    }

    pub fn step(&self, x: Tensor<2>, h: Tensor<2>, c: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        self.step_projected(x.matmul(self.w_ih.val()), h, c)
    }
}

/// The network. `config` and `normalization` are constants of the graph, not parameters.
#[derive(Module, Debug)]
pub struct FusionNet {
    pub convs: Vec<ConvLayer>,
    pub feature: Dense,
    pub magnetic: Option<LstmCell>,
    pub core: LstmCell,
    pub head: Dense,
    /// Core hidden state to the magnetic anchor's gain logit (fusion variant only).
    pub gain: Option<Dense>,
    #[module(skip)]
    pub config: NetConfig,
    #[module(skip)]
    pub normalization: Normalization,
}

/// Recurrent state of a batch of sessions.
#[derive(Debug, Clone)]
pub struct NetState {
    /// `[N, 7]`: position then quaternion `w, x, y, z`.
    pub pose: Tensor<2>,
    pub mag_h: Option<Tensor<2>>,
    pub mag_c: Option<Tensor<2>>,
    pub core_h: Tensor<2>,
    pub core_c: Tensor<2>,
}

impl NetState {
    /// Zero state at `pose` (`[N, 7]`).
    pub fn zeros(net: &FusionNet, pose: Tensor<2>) -> Self {
        let n = pose.dims()[0];
        let device = pose.device();
        let hm = net.magnetic.as_ref().map(|m| m.hidden());
        let hc = net.config.core_hidden;
        Self {
            mag_h: hm.map(|h| Tensor::zeros([n, h], &device)),
            mag_c: hm.map(|h| Tensor::zeros([n, h], &device)),
            core_h: Tensor::zeros([n, hc], &device),
            core_c: Tensor::zeros([n, hc], &device),
            pose,
        }
    }

    /// The same values, cut from the autodiff graph (truncated back-propagation).
    pub fn detach(self) -> Self {
        Self {
            pose: self.pose.detach(),
            mag_h: self.mag_h.map(Tensor::detach),
            mag_c: self.mag_c.map(Tensor::detach),
            core_h: self.core_h.detach(),
            core_c: self.core_c.detach(),
        }
    }
}

fn col(t: &Tensor<2>, i: usize) -> Tensor<2> {
    t.clone().narrow(1, i, 1)
}

fn cross(a: &[Tensor<2>; 3], b: &[Tensor<2>; 3]) -> [Tensor<2>; 3] {
    [
        a[1].clone() * b[2].clone() - a[2].clone() * b[1].clone(),
        a[2].clone() * b[0].clone() - a[0].clone() * b[2].clone(),
        a[0].clone() * b[1].clone() - a[1].clone() * b[0].clone(),
    ]
}

/// `R(q) v` for a unit quaternion `(w, u)`: `v + 2 w (u x v) + 2 u x (u x v)`; columns `[N, 1]`.
fn rotate(w: &Tensor<2>, u: &[Tensor<2>; 3], v: &[Tensor<2>; 3]) -> [Tensor<2>; 3] {
    let uv = cross(u, v);
    let uuv = cross(u, &uv);
    [0, 1, 2].map(|k| v[k].clone() + w.clone() * uv[k].clone() * 2.0 + uuv[k].clone() * 2.0)
}

/// `R(q)^T v`: rotation by the conjugate.
fn rotate_inverse(w: &Tensor<2>, u: &[Tensor<2>; 3], v: &[Tensor<2>; 3]) -> [Tensor<2>; 3] {
    let neg = [u[0].clone().neg(), u[1].clone().neg(), u[2].clone().neg()];
    rotate(w, &neg, v)
}

fn columns3(t: &Tensor<2>, start: usize) -> [Tensor<2>; 3] {
    [col(t, start), col(t, start + 1), col(t, start + 2)]
}

fn tensor_from(values: Vec<f32>, shape: &[usize], device: &Device) -> Result<TensorData, TrainError> {
    let expected: usize = shape.iter().product();
    if values.len() != expected {
        return Err(TrainError::Weights(format!("{} values for shape {shape:?}", values.len())));
    }
    let _ = device;
    Ok(TensorData::new(values, shape.to_vec()))
}

fn param1(values: Vec<f32>, device: &Device) -> Result<Param<Tensor<1>>, TrainError> {
    let n = values.len();
    Ok(Param::from_tensor(Tensor::from_data(tensor_from(values, &[n], device)?, device)))
}

fn param2(values: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Result<Param<Tensor<2>>, TrainError> {
    Ok(Param::from_tensor(Tensor::from_data(tensor_from(values, &[rows, cols], device)?, device)))
}

fn param4(values: Vec<f32>, shape: [usize; 4], device: &Device) -> Result<Param<Tensor<4>>, TrainError> {
    Ok(Param::from_tensor(Tensor::from_data(tensor_from(values, &shape, device)?, device)))
}

/// Row-major `[rows, cols]` -> row-major `[cols, rows]`.
fn transpose(values: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0f32; values.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = values[r * cols + c];
        }
    }
    out
}

fn values_of<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, TrainError> {
    t.into_data().try_to_vec::<f32>().map_err(|e| TrainError::Internal(format!("reading a tensor: {e:?}")))
}

fn check_tensor(t: &capsule_model::Tensor, shape: &[usize], what: &str) -> Result<(), TrainError> {
    if t.shape != shape || t.data.len() != t.expected_len() {
        return Err(TrainError::Weights(format!(
            "{what} has shape {:?} with {} values, expected {shape:?}",
            t.shape,
            t.data.len()
        )));
    }
    if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
        return Err(TrainError::Weights(format!("{what} value {i} is not finite")));
    }
    Ok(())
}

fn dense_from(l: &Linear, inputs: usize, outputs: usize, what: &str, device: &Device) -> Result<Dense, TrainError> {
    check_tensor(&l.weight, &[outputs, inputs], &format!("{what}.weight"))?;
    check_tensor(&l.bias, &[outputs], &format!("{what}.bias"))?;
    Ok(Dense {
        weight: param2(transpose(&l.weight.data, outputs, inputs), inputs, outputs, device)?,
        bias: param1(l.bias.data.clone(), device)?,
    })
}

fn lstm_from(
    l: &LstmWeights,
    inputs: usize,
    hidden: usize,
    what: &str,
    device: &Device,
) -> Result<LstmCell, TrainError> {
    let g = 4 * hidden;
    check_tensor(&l.w_ih, &[g, inputs], &format!("{what}.w_ih"))?;
    check_tensor(&l.w_hh, &[g, hidden], &format!("{what}.w_hh"))?;
    check_tensor(&l.bias, &[g], &format!("{what}.bias"))?;
    Ok(LstmCell {
        w_ih: param2(transpose(&l.w_ih.data, g, inputs), inputs, g, device)?,
        w_hh: param2(transpose(&l.w_hh.data, g, hidden), hidden, g, device)?,
        bias: param1(l.bias.data.clone(), device)?,
    })
}

fn dense_to(d: &Dense) -> Result<Linear, TrainError> {
    let [inputs, outputs] = d.weight.val().dims();
    let w = values_of(d.weight.val())?;
    Ok(Linear {
        weight: capsule_model::Tensor { shape: vec![outputs, inputs], data: transpose(&w, inputs, outputs) },
        bias: capsule_model::Tensor { shape: vec![outputs], data: values_of(d.bias.val())? },
    })
}

fn lstm_to(l: &LstmCell) -> Result<LstmWeights, TrainError> {
    let [inputs, g] = l.w_ih.val().dims();
    let hidden = g / 4;
    Ok(LstmWeights {
        w_ih: capsule_model::Tensor { shape: vec![g, inputs], data: transpose(&values_of(l.w_ih.val())?, inputs, g) },
        w_hh: capsule_model::Tensor { shape: vec![g, hidden], data: transpose(&values_of(l.w_hh.val())?, hidden, g) },
        bias: capsule_model::Tensor { shape: vec![g], data: values_of(l.bias.val())? },
    })
}

/// Checks the sizes of a network configuration; errors name the field.
pub fn validate_config(c: &NetConfig) -> Result<(), TrainError> {
    let bad = |field: &str, reason: String| Err(TrainError::Config { field: field.into(), reason });
    if c.flow_width == 0 || c.flow_height == 0 || c.flow_width > 4096 || c.flow_height > 4096 {
        return bad("flow_width", format!("flow input {}x{} must be 1..=4096 per side", c.flow_width, c.flow_height));
    }
    if !(2..=65536).contains(&c.bins) {
        return bad("bins", format!("{} is not in 2..=65536", c.bins));
    }
    if !(c.range_px.is_finite() && c.range_px > 0.0) {
        return bad("range_px", format!("{} must be positive", c.range_px));
    }
    if c.conv_channels.is_empty() || c.conv_channels.len() > 8 || c.conv_channels.iter().any(|&n| n == 0 || n > 1024) {
        return bad("conv_channels", format!("{:?}: 1-8 layers of 1-1024 channels", c.conv_channels));
    }
    for (field, v) in [("feature", c.feature), ("magnetic_hidden", c.magnetic_hidden), ("core_hidden", c.core_hidden)] {
        if v == 0 || v > 4096 {
            return bad(field, format!("{v} is not in 1..=4096"));
        }
    }
    Ok(())
}

/// Checks normalisation constants (all positive and finite where they divide or scale).
pub fn validate_normalization(n: &Normalization) -> Result<(), TrainError> {
    for (field, v) in [
        ("flow_scale_px", n.flow_scale_px),
        ("pos_scale_m", n.pos_scale_m),
        ("mag_pos_scale_m", n.mag_pos_scale_m),
        ("dt_scale_s", n.dt_scale_s),
        ("t_scale_m", n.t_scale_m),
        ("r_scale_rad", n.r_scale_rad),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(TrainError::Config { field: field.into(), reason: format!("{v} must be positive and finite") });
        }
    }
    if !n.pos_center_m.iter().all(|v| v.is_finite()) {
        return Err(TrainError::Config { field: "pos_center_m".into(), reason: "must be finite".into() });
    }
    Ok(())
}

impl FusionNet {
    /// A freshly initialised network (seeded): convolutions He-uniform, linear layers and LSTMs
    /// uniform in `+-1/sqrt(fan_in)`, forget-gate biases 1, the head small so the first poses
    /// barely move.
    pub fn init(
        config: &NetConfig,
        normalization: &Normalization,
        seed: u64,
        device: &Device,
    ) -> Result<Self, TrainError> {
        validate_config(config)?;
        validate_normalization(normalization)?;
        let mut rng = Rng::new(seed);
        let mut uniform = |n: usize, k: f64| -> Vec<f32> { (0..n).map(|_| rng.symmetric(k)).collect() };
        let mut convs = Vec::new();
        let mut inputs = 2;
        for &out in &config.conv_channels {
            let fan_in = (inputs * 9) as f64;
            convs.push(ConvLayer {
                weight: param4(uniform(out * inputs * 9, (6.0 / fan_in).sqrt()), [out, inputs, 3, 3], device)?,
                bias: param1(vec![0.0; out], device)?,
            });
            inputs = out;
        }
        let flat = config.flattened();
        let k = 1.0 / (flat as f64).sqrt();
        let feature = Dense {
            weight: param2(uniform(flat * config.feature, (6.0f64).sqrt() * k), flat, config.feature, device)?,
            bias: param1(vec![0.0; config.feature], device)?,
        };
        let lstm = |inputs: usize, hidden: usize, uniform: &mut dyn FnMut(usize, f64) -> Vec<f32>| {
            let k = 1.0 / (hidden as f64).sqrt();
            let g = 4 * hidden;
            let mut bias = vec![0f32; g];
            for b in &mut bias[hidden..2 * hidden] {
                *b = 1.0;
            }
            Ok::<_, TrainError>(LstmCell {
                w_ih: param2(uniform(inputs * g, k), inputs, g, device)?,
                w_hh: param2(uniform(hidden * g, k), hidden, g, device)?,
                bias: param1(bias, device)?,
            })
        };
        let magnetic = match config.variant {
            Variant::Fusion => Some(lstm(MAGNETIC_FEATURES, config.magnetic_hidden, &mut uniform)?),
            Variant::Dvo => None,
        };
        let core = lstm(config.core_input(), config.core_hidden, &mut uniform)?;
        let head = Dense {
            weight: param2(uniform(config.core_hidden * 6, 0.01), config.core_hidden, 6, device)?,
            bias: param1(vec![0.0; 6], device)?,
        };
        let gain = match config.variant {
            Variant::Fusion => Some(Dense {
                weight: param2(uniform(config.core_hidden, 0.01), config.core_hidden, 1, device)?,
                bias: param1(vec![0.0], device)?,
            }),
            Variant::Dvo => None,
        };
        Ok(Self {
            convs,
            feature,
            magnetic,
            core,
            head,
            gain,
            config: config.clone(),
            normalization: normalization.clone(),
        })
    }

    /// The network holding `weights` (shapes checked against its config).
    pub fn from_weights(weights: &Weights, device: &Device) -> Result<Self, TrainError> {
        let c = &weights.config;
        validate_config(c)?;
        validate_normalization(&weights.normalization)?;
        if weights.convs.len() != c.conv_channels.len() {
            return Err(TrainError::Weights(format!(
                "{} convolutions for {} conv_channels",
                weights.convs.len(),
                c.conv_channels.len()
            )));
        }
        let mut convs = Vec::new();
        let mut inputs = 2;
        for (i, (conv, &out)) in weights.convs.iter().zip(&c.conv_channels).enumerate() {
            check_tensor(&conv.weight, &[out, inputs, 3, 3], &format!("convs[{i}].weight"))?;
            check_tensor(&conv.bias, &[out], &format!("convs[{i}].bias"))?;
            convs.push(ConvLayer {
                weight: param4(conv.weight.data.clone(), [out, inputs, 3, 3], device)?,
                bias: param1(conv.bias.data.clone(), device)?,
            });
            inputs = out;
        }
        let feature = dense_from(&weights.feature, c.flattened(), c.feature, "feature", device)?;
        let magnetic = match (c.variant, &weights.magnetic) {
            (Variant::Fusion, Some(m)) => Some(lstm_from(m, MAGNETIC_FEATURES, c.magnetic_hidden, "magnetic", device)?),
            (Variant::Fusion, None) => {
                return Err(TrainError::Weights("a fusion network needs magnetic weights".into()));
            }
            (Variant::Dvo, None) => None,
            (Variant::Dvo, Some(_)) => return Err(TrainError::Weights("a DVO network has no magnetic weights".into())),
        };
        let core = lstm_from(&weights.core, c.core_input(), c.core_hidden, "core", device)?;
        let head = dense_from(&weights.head, c.core_hidden, 6, "head", device)?;
        let gain = match (c.variant, &weights.gain) {
            (Variant::Fusion, Some(g)) => Some(dense_from(g, c.core_hidden, 1, "gain", device)?),
            (Variant::Fusion, None) => {
                return Err(TrainError::Weights("a fusion network needs the anchor gain".into()));
            }
            (Variant::Dvo, None) => None,
            (Variant::Dvo, Some(_)) => return Err(TrainError::Weights("a DVO network has no anchor gain".into())),
        };
        Ok(Self {
            convs,
            feature,
            magnetic,
            core,
            head,
            gain,
            config: c.clone(),
            normalization: weights.normalization.clone(),
        })
    }

    /// The trained parameters as the ONNX writer takes them.
    pub fn to_weights(&self) -> Result<Weights, TrainError> {
        let convs = self
            .convs
            .iter()
            .map(|l| {
                Ok(Conv {
                    weight: capsule_model::Tensor {
                        shape: l.weight.val().dims().to_vec(),
                        data: values_of(l.weight.val())?,
                    },
                    bias: capsule_model::Tensor { shape: l.bias.val().dims().to_vec(), data: values_of(l.bias.val())? },
                })
            })
            .collect::<Result<Vec<_>, TrainError>>()?;
        Ok(Weights {
            config: self.config.clone(),
            normalization: self.normalization.clone(),
            convs,
            feature: dense_to(&self.feature)?,
            magnetic: self.magnetic.as_ref().map(lstm_to).transpose()?,
            core: lstm_to(&self.core)?,
            head: dense_to(&self.head)?,
            gain: self.gain.as_ref().map(dense_to).transpose()?,
        })
    }

    /// The 8 features of raw magnetic inputs `[M, 8]` relative to poses `[M, 7]`.
    pub fn magnetic_features(&self, raw: Tensor<2>, pose: &Tensor<2>) -> Tensor<2> {
        let n = &self.normalization;
        let valid = col(&raw, 6);
        let dt = col(&raw, 7);
        let p = columns3(pose, 0);
        let w = col(pose, 3);
        let u = columns3(pose, 4);
        let pm = columns3(&raw, 0);
        let axis = columns3(&raw, 3);
        let d = [0, 1, 2].map(|k| pm[k].clone() - p[k].clone());
        let local = rotate_inverse(&w, &u, &d);
        let local_axis = rotate_inverse(&w, &u, &axis);
        let s = (1.0 / n.mag_pos_scale_m) as f32;
        let mut cols = Vec::with_capacity(MAGNETIC_FEATURES);
        for v in local {
            cols.push(valid.clone() * v * s);
        }
        for v in local_axis {
            cols.push(valid.clone() * v);
        }
        cols.push(valid);
        cols.push(dt / n.dt_scale_s as f32);
        Tensor::cat(cols, 1)
    }

    /// One magnetic step: raw input `[N, 8]` at the current pose `[N, 7]`.
    pub fn magnetic_step(
        &self,
        raw: Tensor<2>,
        pose: &Tensor<2>,
        h: Tensor<2>,
        c: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>) {
        match &self.magnetic {
            Some(m) => m.step(self.magnetic_features(raw, pose), h, c),
            None => (h, c),
        }
    }

    /// Several magnetic steps at one current pose: `raw` `[N, S, 8]`, `mask` `[N, S]` (1 where a
    /// sample exists; a padded step leaves that row's state unchanged).
    pub fn magnetic_sequence(
        &self,
        raw: Tensor<3>,
        mask: Tensor<2>,
        pose: &Tensor<2>,
        mut h: Tensor<2>,
        mut c: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>) {
        let Some(m) = &self.magnetic else { return (h, c) };
        let [n, s, _] = raw.dims();
        if s == 0 {
            return (h, c);
        }
        let poses = pose.clone().unsqueeze_dim::<3>(1).repeat_dim(1, s).reshape([n * s, POSE_LEN]);
        let feats = self.magnetic_features(raw.reshape([n * s, MAGNETIC_LEN]), &poses);
        let g = 4 * m.hidden();
        let xw = feats.matmul(m.w_ih.val()).reshape([n, s, g]);
        for k in 0..s {
            let x = xw.clone().narrow(1, k, 1).reshape([n, g]);
            let (h2, c2) = m.step_projected(x, h.clone(), c.clone());
            let mk = mask.clone().narrow(1, k, 1);
            let keep = mk.clone().neg() + 1.0;
            h = h2 * mk.clone() + h * keep.clone();
            c = c2 * mk + c * keep;
        }
        (h, c)
    }

    /// One core step: flow bins `[N, 2, H, W]` (as f32), current pose `[N, 7]`, magnetic hidden
    /// state and anchor `[N, 4]` (fusion only), core state; `dropout` is the mask (kept values
    /// scaled) on the feature layer, training only. Returns the new pose and core state.
    #[allow(clippy::too_many_arguments)]
    pub fn core_step(
        &self,
        flow: Tensor<4>,
        pose: &Tensor<2>,
        mag_h: Option<&Tensor<2>>,
        anchor: Option<&Tensor<2>>,
        h: Tensor<2>,
        c: Tensor<2>,
        dropout: Option<Tensor<2>>,
    ) -> (Tensor<2>, Tensor<2>, Tensor<2>) {
        let cfg = &self.config;
        let nrm = &self.normalization;
        let n = flow.dims()[0];
        // Bin centres in camera pixels, then the network's scale.
        let width = (2.0 * cfg.range_px / f64::from(cfg.bins)) as f32;
        let mut x = ((flow + 0.5) * width - cfg.range_px as f32) / nrm.flow_scale_px as f32;
        for conv in &self.convs {
            x = relu(conv.forward(x));
        }
        let flat: Tensor<2> = x.reshape([n, cfg.flattened()]);
        let mut feature = relu(self.feature.forward(flat));
        if let Some(mask) = dropout {
            feature = feature * mask;
        }
        let c0 = nrm.pos_center_m;
        let s = nrm.pos_scale_m as f32;
        let pos = columns3(pose, 0);
        let posef: Vec<Tensor<2>> = vec![
            (pos[0].clone() - c0[0] as f32) / s,
            (pos[1].clone() - c0[1] as f32) / s,
            (pos[2].clone() - c0[2] as f32) / s,
            pose.clone().narrow(1, 3, 4),
        ];
        let mut inputs = vec![feature];
        if cfg.variant == Variant::Fusion
            && let Some(mh) = mag_h
        {
            inputs.push(mh.clone());
        }
        inputs.extend(posef);
        let input = Tensor::cat(inputs, 1);
        let (h, c) = self.core.step(input, h, c);
        let u = self.head.forward(h.clone());
        let rho = u.clone().narrow(1, 0, 3) * nrm.t_scale_m as f32;
        let omega = u.narrow(1, 3, 3) * nrm.r_scale_rad as f32;
        let mut new_pose = compose_exp(pose, &rho, &omega);
        // 9. Magnetic anchor: p' += sigmoid(gain(h')) * fresh * (anchor - p').
        if let (Variant::Fusion, Some(gain), Some(anchor)) = (cfg.variant, &self.gain, anchor) {
            let k = sigmoid(gain.forward(h.clone())) * anchor.clone().narrow(1, 3, 1);
            let p = new_pose.clone().narrow(1, 0, 3);
            let p = p.clone() + k * (anchor.clone().narrow(1, 0, 3) - p);
            new_pose = Tensor::cat(vec![p, new_pose.narrow(1, 3, 4)], 1);
        }
        (new_pose, h, c)
    }
}

/// SE(3) exponential of `(rho, omega)` (`[N, 3]` each) composed onto `pose` (`[N, 7]`), in the
/// current camera frame, quaternion normalised (`docs/model.md`, steps 7-8).
pub fn compose_exp(pose: &Tensor<2>, rho: &Tensor<2>, omega: &Tensor<2>) -> Tensor<2> {
    let om = columns3(omega, 0);
    let r = columns3(rho, 0);
    let theta2 = omega.clone().powi_scalar(2).sum_dim(1) + 1e-12;
    let theta = theta2.clone().sqrt();
    let half = theta.clone() * 0.5;
    let sin_half = half.clone().sin();
    let qw = half.clone().cos();
    let s = sin_half.clone() / theta.clone();
    let qv = [om[0].clone() * s.clone(), om[1].clone() * s.clone(), om[2].clone() * s];
    let sinc_half = sin_half / half;
    let a = sinc_half.clone() * sinc_half * 0.5;
    let small = theta.clone().lower_elem(SERIES_THETA);
    let series = (theta2.clone() / -120.0) + 1.0 / 6.0;
    // The exact branch on a safe angle, so the unused branch stays finite (and its gradient 0).
    let safe = theta.clone().mask_where(small.clone(), theta.ones_like());
    let exact = (safe.clone() - safe.clone().sin()) / (safe.clone() * safe.clone() * safe);
    let b = exact.mask_where(small, series);
    let wr = cross(&om, &r);
    let wwr = cross(&om, &wr);
    let t = [0, 1, 2].map(|k| r[k].clone() + a.clone() * wr[k].clone() + b.clone() * wwr[k].clone());
    // Composition: p' = p + R(q) t, q' = normalise(q * q_inc).
    let p = columns3(pose, 0);
    let w = col(pose, 3);
    let u = columns3(pose, 4);
    let rt = rotate(&w, &u, &t);
    let p2 = [0, 1, 2].map(|k| p[k].clone() + rt[k].clone());
    let uv = cross(&u, &qv);
    let dot = u[0].clone() * qv[0].clone() + u[1].clone() * qv[1].clone() + u[2].clone() * qv[2].clone();
    let w2 = w.clone() * qw.clone() - dot;
    let v2 = [0, 1, 2].map(|k| w.clone() * qv[k].clone() + qw.clone() * u[k].clone() + uv[k].clone());
    let norm = (w2.clone().powi_scalar(2)
        + v2[0].clone().powi_scalar(2)
        + v2[1].clone().powi_scalar(2)
        + v2[2].clone().powi_scalar(2))
    .sqrt();
    let [p0, p1, p2c] = p2;
    let [v0, v1, v2c] = v2;
    Tensor::cat(vec![p0, p1, p2c, w2 / norm.clone(), v0 / norm.clone(), v1 / norm.clone(), v2c / norm], 1)
}

/// A `[rows, cols]` tensor from f32 values.
pub fn matrix(values: Vec<f32>, rows: usize, cols: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values, vec![rows, cols]), device)
}

/// The values of a tensor.
pub fn read<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, TrainError> {
    values_of(t)
}
