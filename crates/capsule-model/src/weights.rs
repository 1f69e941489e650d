//! The network's sizes, normalisation constants and trained parameters, as plain data.
//!
//! This is the hand-off between the trainer (which fills it from burn's parameters) and the
//! ONNX writer (which turns it into graphs). Layouts are row-major and named per field; the
//! meaning of every constant is in `docs/model.md`.

use serde::{Deserialize, Serialize};

/// Which network: the paper's fusion network, or its vision-only ablation (DVO).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// CNN over flow + magnetic LSTM + core LSTM + SE(3) composition.
    Fusion,
    /// The same network with the magnetic path removed.
    Dvo,
}

impl Variant {
    /// `"fusion"` or `"dvo"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Fusion => "fusion",
            Variant::Dvo => "dvo",
        }
    }
}

impl std::fmt::Display for Variant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Sizes of the network (defaults: `docs/model.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetConfig {
    pub variant: Variant,
    /// Flow input size, pixels (the preprocessing's reduced output size).
    pub flow_width: usize,
    pub flow_height: usize,
    /// Quantisation bins of the flow input (paper: 1024).
    pub bins: u32,
    /// Half-range of the quantisation, camera pixels (the camera image's diagonal).
    pub range_px: f64,
    /// Output channels of each 3x3, stride-2, padding-1 convolution (each followed by ReLU).
    pub conv_channels: Vec<usize>,
    /// Width of the feature layer after flattening the last convolution (Linear + ReLU).
    pub feature: usize,
    /// Hidden units of the magnetic LSTM (ignored by the DVO variant).
    pub magnetic_hidden: usize,
    /// Hidden units of the core LSTM (paper: 200).
    pub core_hidden: usize,
}

impl NetConfig {
    /// The documented default sizes for `variant`.
    pub fn default_for(variant: Variant) -> Self {
        Self {
            variant,
            flow_width: 80,
            flow_height: 60,
            bins: 1024,
            range_px: 800.0,
            conv_channels: vec![16, 32, 32, 32],
            feature: 128,
            magnetic_hidden: 32,
            core_hidden: 200,
        }
    }

    /// Spatial size after the convolutions: each maps `n` to `ceil(n / 2)`.
    pub fn conv_output_size(&self) -> (usize, usize) {
        let mut w = self.flow_width;
        let mut h = self.flow_height;
        for _ in &self.conv_channels {
            w = w.div_ceil(2);
            h = h.div_ceil(2);
        }
        (w, h)
    }

    /// Length of the flattened last convolution's output.
    pub fn flattened(&self) -> usize {
        let (w, h) = self.conv_output_size();
        w * h * self.conv_channels.last().copied().unwrap_or(2)
    }

    /// Input width of the core LSTM: features, magnetic encoding (fusion only) and 7 pose values.
    pub fn core_input(&self) -> usize {
        let magnetic = match self.variant {
            Variant::Fusion => self.magnetic_hidden,
            Variant::Dvo => 0,
        };
        self.feature + magnetic + POSE_FEATURES
    }
}

/// Pose features fed to the core LSTM: normalised position (3) and quaternion (w, x, y, z).
pub const POSE_FEATURES: usize = 7;
/// Features of one magnetic sample fed to the magnetic LSTM (see `docs/model.md`).
pub const MAGNETIC_FEATURES: usize = 8;
/// Values of a pose: position (x, y, z), metres, then quaternion (w, x, y, z).
pub const POSE_LEN: usize = 7;
/// Values of the magnetic anchor input of `fusion.onnx` (fusion variant): the camera position a
/// magnetic fit implies (3, metres, world) and whether a valid fit arrived since the previous
/// core step (1 or 0).
pub const ANCHOR_LEN: usize = 4;
/// Values of a raw magnetic input: magnet position (3, metres, world), axis (3, unit, world),
/// valid (0 or 1), seconds since the previous magnetic sample.
pub const MAGNETIC_LEN: usize = 8;

/// Constants that scale inputs and outputs; stored in the graph and in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    /// Flow in camera pixels is divided by this before the CNN.
    pub flow_scale_px: f64,
    /// Position features are `(p - pos_center_m) / pos_scale_m`.
    pub pos_center_m: [f64; 3],
    pub pos_scale_m: f64,
    /// Magnetic residuals (in the previous pose's frame) are divided by this, metres.
    pub mag_pos_scale_m: f64,
    /// Seconds since the previous magnetic sample are divided by this.
    pub dt_scale_s: f64,
    /// The head's translation outputs are multiplied by this, metres.
    pub t_scale_m: f64,
    /// The head's rotation outputs are multiplied by this, radians.
    pub r_scale_rad: f64,
}

impl Default for Normalization {
    fn default() -> Self {
        Self {
            flow_scale_px: 10.0,
            pos_center_m: [0.0, 0.0, 0.08],
            pos_scale_m: 0.05,
            mag_pos_scale_m: 0.005,
            dt_scale_s: 0.01,
            t_scale_m: 0.002,
            r_scale_rad: 0.02,
        }
    }
}

/// A dense f32 tensor, row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor of zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        Self { shape: shape.to_vec(), data: vec![0.0; shape.iter().product()] }
    }

    /// Number of values the shape calls for.
    pub fn expected_len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// A 3x3, stride-2, padding-1 convolution: `weight` is `[out, in, 3, 3]`, `bias` is `[out]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Conv {
    pub weight: Tensor,
    pub bias: Tensor,
}

/// `y = x W^T + b`: `weight` is `[out, in]`, `bias` is `[out]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Tensor,
}

/// One LSTM cell. Gates `x W_ih^T + h W_hh^T + b` split into four blocks of `hidden`, in the
/// order input, forget, cell (g), output: `w_ih` is `[4H, in]`, `w_hh` is `[4H, H]`, `bias` is
/// `[4H]` (input and hidden biases summed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LstmWeights {
    pub w_ih: Tensor,
    pub w_hh: Tensor,
    pub bias: Tensor,
}

/// Everything needed to write the graphs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Weights {
    pub config: NetConfig,
    pub normalization: Normalization,
    /// One per entry of `config.conv_channels`.
    pub convs: Vec<Conv>,
    /// Flattened convolution output to `config.feature`.
    pub feature: Linear,
    /// Magnetic LSTM over [`MAGNETIC_FEATURES`] inputs; `None` for the DVO variant.
    pub magnetic: Option<LstmWeights>,
    /// Core LSTM over `config.core_input()` inputs, in the order features, magnetic encoding,
    /// pose features.
    pub core: LstmWeights,
    /// Core hidden state to the 6-D increment (translation 3, rotation 3).
    pub head: Linear,
    /// Core hidden state to the magnetic anchor's gain logit (`[1, core_hidden]`, `[1]`);
    /// `None` for the DVO variant (`docs/model.md`, step 9).
    #[serde(default)]
    pub gain: Option<Linear>,
}

/// Largest accepted flow input side, pixels (bounds the memory a manifest can ask for).
pub const MAX_FLOW_SIDE: usize = 4096;
/// Largest accepted layer width (channels, features, hidden units).
pub const MAX_WIDTH: usize = 8192;
/// Largest accepted number of quantisation bins (bin indices stay exact in f32).
pub const MAX_BINS: u32 = 1 << 24;

impl NetConfig {
    /// Checks that every size is usable: non-zero, within the `MAX_*` bounds, and the
    /// quantisation range finite and positive.
    pub fn validate(&self) -> Result<(), crate::ModelError> {
        let bad = |what: String| Err(crate::ModelError::InvalidConfig(what));
        if self.flow_width == 0 || self.flow_height == 0 {
            return bad(format!("flow size {}x{} has a zero side", self.flow_width, self.flow_height));
        }
        if self.flow_width > MAX_FLOW_SIDE || self.flow_height > MAX_FLOW_SIDE {
            return bad(format!(
                "flow size {}x{} exceeds {MAX_FLOW_SIDE} pixels a side",
                self.flow_width, self.flow_height
            ));
        }
        if !(2..=MAX_BINS).contains(&self.bins) {
            return bad(format!("bins = {} is outside [2, {MAX_BINS}]", self.bins));
        }
        if !(self.range_px.is_finite() && self.range_px > 0.0) {
            return bad(format!("range_px = {} must be finite and positive", self.range_px));
        }
        if self.conv_channels.len() > 16 {
            return bad(format!("{} convolutions (at most 16)", self.conv_channels.len()));
        }
        for (i, &c) in self.conv_channels.iter().enumerate() {
            if c == 0 || c > MAX_WIDTH {
                return bad(format!("conv_channels[{i}] = {c} is outside [1, {MAX_WIDTH}]"));
            }
        }
        let widths = [("feature", self.feature), ("core_hidden", self.core_hidden)];
        for (name, v) in widths {
            if v == 0 || v > MAX_WIDTH {
                return bad(format!("{name} = {v} is outside [1, {MAX_WIDTH}]"));
            }
        }
        if self.variant == Variant::Fusion && (self.magnetic_hidden == 0 || self.magnetic_hidden > MAX_WIDTH) {
            return bad(format!("magnetic_hidden = {} is outside [1, {MAX_WIDTH}]", self.magnetic_hidden));
        }
        if self.flattened() > 1 << 24 {
            return bad(format!("the flattened convolution output has {} values (at most 2^24)", self.flattened()));
        }
        Ok(())
    }

    /// Hidden units of the magnetic LSTM actually used: `magnetic_hidden` for the fusion
    /// variant, 0 for DVO.
    pub fn magnetic_state_len(&self) -> usize {
        match self.variant {
            Variant::Fusion => self.magnetic_hidden,
            Variant::Dvo => 0,
        }
    }

    /// Values of one planar flow input: `2 * flow_height * flow_width`.
    pub fn flow_len(&self) -> usize {
        2 * self.flow_height * self.flow_width
    }
}

impl Normalization {
    /// Checks that every constant is finite and every scale positive.
    pub fn validate(&self) -> Result<(), crate::ModelError> {
        let scales = [
            ("flow_scale_px", self.flow_scale_px),
            ("pos_scale_m", self.pos_scale_m),
            ("mag_pos_scale_m", self.mag_pos_scale_m),
            ("dt_scale_s", self.dt_scale_s),
            ("t_scale_m", self.t_scale_m),
            ("r_scale_rad", self.r_scale_rad),
        ];
        for (name, v) in scales {
            if !(v.is_finite() && v > 0.0) {
                return Err(crate::ModelError::InvalidConfig(format!(
                    "normalization.{name} = {v} must be finite and positive"
                )));
            }
        }
        if let Some(i) = self.pos_center_m.iter().position(|v| !v.is_finite()) {
            return Err(crate::ModelError::InvalidConfig(format!(
                "normalization.pos_center_m[{i}] = {} is not finite",
                self.pos_center_m[i]
            )));
        }
        Ok(())
    }
}

impl Tensor {
    /// Checks the shape and that every value is finite; errors name the tensor `name`.
    pub fn check(&self, name: &str, shape: &[usize]) -> Result<(), crate::ModelError> {
        if self.shape != shape {
            return Err(crate::ModelError::weights(name, format!("shape {:?}, expected {:?}", self.shape, shape)));
        }
        if self.data.len() != self.expected_len() {
            return Err(crate::ModelError::weights(
                name,
                format!("{} values for shape {:?} ({} expected)", self.data.len(), self.shape, self.expected_len()),
            ));
        }
        if let Some(i) = self.data.iter().position(|v| !v.is_finite()) {
            return Err(crate::ModelError::weights(name, format!("value {i} is {}", self.data[i])));
        }
        Ok(())
    }
}

impl Weights {
    /// Checks the config, the normalisation and every tensor's shape (against the config) and
    /// values (finite). The error names the first bad tensor, e.g. `core.w_ih`.
    pub fn validate(&self) -> Result<(), crate::ModelError> {
        let c = &self.config;
        c.validate()?;
        self.normalization.validate()?;
        if self.convs.len() != c.conv_channels.len() {
            return Err(crate::ModelError::weights(
                "convs",
                format!("{} convolutions, config.conv_channels has {}", self.convs.len(), c.conv_channels.len()),
            ));
        }
        let mut in_ch = 2;
        for (i, (conv, &out)) in self.convs.iter().zip(&c.conv_channels).enumerate() {
            conv.weight.check(&format!("convs[{i}].weight"), &[out, in_ch, 3, 3])?;
            conv.bias.check(&format!("convs[{i}].bias"), &[out])?;
            in_ch = out;
        }
        self.feature.weight.check("feature.weight", &[c.feature, c.flattened()])?;
        self.feature.bias.check("feature.bias", &[c.feature])?;
        match (c.variant, &self.magnetic) {
            (Variant::Fusion, Some(m)) => m.check("magnetic", MAGNETIC_FEATURES, c.magnetic_hidden)?,
            (Variant::Fusion, None) => {
                return Err(crate::ModelError::weights(
                    "magnetic",
                    "missing: the fusion variant needs a magnetic LSTM",
                ));
            }
            (Variant::Dvo, Some(_)) => {
                return Err(crate::ModelError::weights(
                    "magnetic",
                    "present, but the DVO variant has no magnetic LSTM",
                ));
            }
            (Variant::Dvo, None) => {}
        }
        self.core.check("core", c.core_input(), c.core_hidden)?;
        self.head.weight.check("head.weight", &[6, c.core_hidden])?;
        self.head.bias.check("head.bias", &[6])?;
        match (c.variant, &self.gain) {
            (Variant::Fusion, Some(g)) => {
                g.weight.check("gain.weight", &[1, c.core_hidden])?;
                g.bias.check("gain.bias", &[1])?;
            }
            (Variant::Fusion, None) => {
                return Err(crate::ModelError::weights("gain", "missing: the fusion variant needs the anchor gain"));
            }
            (Variant::Dvo, Some(_)) => {
                return Err(crate::ModelError::weights("gain", "present, but the DVO variant has no magnetic anchor"));
            }
            (Variant::Dvo, None) => {}
        }
        Ok(())
    }

    /// Deterministic random weights for `config` (same seed, same weights, on every machine):
    /// convolutions and the feature layer He-uniform (`±sqrt(6 / fan_in)`, they feed ReLUs),
    /// LSTMs uniform `±1/sqrt(H)` with the forget-gate bias at 1, the head uniform
    /// `±0.1/sqrt(H)` with zero bias (small first increments), the anchor gain likewise (a gain
    /// near 0.5). Biases of the other layers are uniform `±1/sqrt(fan_in)`.
    pub fn random(config: NetConfig, normalization: Normalization, seed: u64) -> Result<Weights, crate::ModelError> {
        config.validate()?;
        normalization.validate()?;
        let mut rng = SplitMix64(seed ^ 0x6361_7073_756c_6531);
        let mut uniform = |shape: &[usize], bound: f64| -> Tensor {
            let n: usize = shape.iter().product();
            let data = (0..n).map(|_| ((rng.next_f64() * 2.0 - 1.0) * bound) as f32).collect();
            Tensor { shape: shape.to_vec(), data }
        };
        let mut convs = Vec::with_capacity(config.conv_channels.len());
        let mut in_ch = 2;
        for &out in &config.conv_channels {
            let fan_in = (in_ch * 9) as f64;
            convs.push(Conv {
                weight: uniform(&[out, in_ch, 3, 3], (6.0 / fan_in).sqrt()),
                bias: uniform(&[out], 1.0 / fan_in.sqrt()),
            });
            in_ch = out;
        }
        let flat = config.flattened() as f64;
        let feature = Linear {
            weight: uniform(&[config.feature, config.flattened()], (6.0 / flat).sqrt()),
            bias: uniform(&[config.feature], 1.0 / flat.sqrt()),
        };
        let mut lstm = |input: usize, hidden: usize| -> LstmWeights {
            let k = 1.0 / (hidden as f64).sqrt();
            let mut bias = uniform(&[4 * hidden], k);
            for b in &mut bias.data[hidden..2 * hidden] {
                *b += 1.0;
            }
            LstmWeights { w_ih: uniform(&[4 * hidden, input], k), w_hh: uniform(&[4 * hidden, hidden], k), bias }
        };
        let magnetic = match config.variant {
            Variant::Fusion => Some(lstm(MAGNETIC_FEATURES, config.magnetic_hidden)),
            Variant::Dvo => None,
        };
        let core = lstm(config.core_input(), config.core_hidden);
        let head = Linear {
            weight: uniform(&[6, config.core_hidden], 0.1 / (config.core_hidden as f64).sqrt()),
            bias: Tensor::zeros(&[6]),
        };
        let gain = match config.variant {
            Variant::Fusion => Some(Linear {
                weight: uniform(&[1, config.core_hidden], 0.1 / (config.core_hidden as f64).sqrt()),
                bias: Tensor::zeros(&[1]),
            }),
            Variant::Dvo => None,
        };
        let weights = Weights { config, normalization, convs, feature, magnetic, core, head, gain };
        weights.validate()?;
        Ok(weights)
    }
}

impl LstmWeights {
    /// Checks `w_ih` `[4H, input]`, `w_hh` `[4H, H]`, `bias` `[4H]`; errors name `prefix.field`.
    pub fn check(&self, prefix: &str, input: usize, hidden: usize) -> Result<(), crate::ModelError> {
        self.w_ih.check(&format!("{prefix}.w_ih"), &[4 * hidden, input])?;
        self.w_hh.check(&format!("{prefix}.w_hh"), &[4 * hidden, hidden])?;
        self.bias.check(&format!("{prefix}.bias"), &[4 * hidden])
    }
}

/// SplitMix64 (Steele, Lea, Flood 2014): tiny, fast and well distributed; enough for weight
/// initialisation and test inputs. Public so tests here and in the trainer draw the same values.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`, 53 bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
}
