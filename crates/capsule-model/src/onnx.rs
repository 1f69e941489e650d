//! The ONNX writer: [`Weights`] to `fusion.onnx` and `magnetic.onnx`, exactly as `docs/model.md`
//! specifies (opset 17, standard operators only, batch dimension `N` symbolic).
//!
//! Graphs are built with the prost types of `tract_onnx::pb` and encoded with
//! [`prost::Message::encode_to_vec`]. The LSTM cell is written out with MatMul, Add, Sigmoid
//! and Tanh (gate order i, f, g, o); the input and hidden weights are stacked into one matrix so
//! the gates take one MatMul over `[x, h]`.

use prost::Message;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tract_onnx::pb;

use crate::weights::{ANCHOR_LEN, LstmWeights, MAGNETIC_LEN, NetConfig, POSE_LEN, Variant, Weights};
use crate::{ModelError, Result};

/// ONNX operator set the graphs use.
pub const OPSET: i64 = 17;
/// ONNX IR version written (the one that goes with opset 17).
pub const IR_VERSION: i64 = 8;
/// Name of the symbolic batch dimension.
pub const BATCH_DIM: &str = "N";
/// File name of the core step graph.
pub const FUSION_FILE: &str = "fusion.onnx";
/// File name of the magnetic step graph (fusion variant only).
pub const MAGNETIC_FILE: &str = "magnetic.onnx";
/// Metadata key in `fusion.onnx` holding the sha256 of `magnetic.onnx`, so that the version
/// (derived from `fusion.onnx`'s hash) identifies both graphs.
pub const META_MAGNETIC_SHA256: &str = "capsule.magnetic_sha256";
/// Metadata key in both graphs holding the variant.
pub const META_VARIANT: &str = "capsule.variant";

/// `theta` below which `b = (theta - sin theta) / theta^3` is replaced by its series.
pub const SERIES_THRESHOLD: f64 = 0.05;
/// Added to `|omega|^2` before the square root, so `theta` is never 0.
pub const THETA_EPSILON_SQ: f64 = 1e-12;

/// Encoded graphs of one network.
#[derive(Debug, Clone, PartialEq)]
pub struct Graphs {
    /// `fusion.onnx`: the core step.
    pub fusion: Vec<u8>,
    /// `magnetic.onnx`: the magnetic step; `None` for the DVO variant.
    pub magnetic: Option<Vec<u8>>,
}

/// One dimension of a declared tensor shape: a fixed size or a symbol (the batch `N`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    Fixed(u64),
    Symbol(String),
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Fixed(n) => write!(f, "{n}"),
            Dim::Symbol(s) => f.write_str(s),
        }
    }
}

/// A named graph input or output and its shape.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<Dim>,
}

impl TensorSpec {
    fn batched(name: &str, dims: &[usize]) -> Self {
        let mut shape = vec![Dim::Symbol(BATCH_DIM.to_string())];
        shape.extend(dims.iter().map(|&d| Dim::Fixed(d as u64)));
        Self { name: name.to_string(), shape }
    }

    /// The shape as text, e.g. `[N, 2, 60, 80]`.
    pub fn shape_string(&self) -> String {
        let dims: Vec<String> = self.shape.iter().map(|d| d.to_string()).collect();
        format!("[{}]", dims.join(", "))
    }
}

/// Inputs and outputs of one graph, in order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct GraphIo {
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

/// Inputs and outputs of `fusion.onnx` for `config` (`docs/model.md`), in graph order:
/// `flow, pose, [mag_h, anchor,] core_h, core_c` -> `pose_out, core_h_out, core_c_out`.
pub fn fusion_io(config: &NetConfig) -> GraphIo {
    let mut inputs = vec![
        TensorSpec::batched("flow", &[2, config.flow_height, config.flow_width]),
        TensorSpec::batched("pose", &[POSE_LEN]),
    ];
    if config.variant == Variant::Fusion {
        inputs.push(TensorSpec::batched("mag_h", &[config.magnetic_hidden]));
        inputs.push(TensorSpec::batched("anchor", &[ANCHOR_LEN]));
    }
    inputs.push(TensorSpec::batched("core_h", &[config.core_hidden]));
    inputs.push(TensorSpec::batched("core_c", &[config.core_hidden]));
    let outputs = vec![
        TensorSpec::batched("pose_out", &[POSE_LEN]),
        TensorSpec::batched("core_h_out", &[config.core_hidden]),
        TensorSpec::batched("core_c_out", &[config.core_hidden]),
    ];
    GraphIo { inputs, outputs }
}

/// Inputs and outputs of `magnetic.onnx` (`None` for DVO), in graph order:
/// `magnetic, pose, mag_h, mag_c` -> `mag_h_out, mag_c_out`.
pub fn magnetic_io(config: &NetConfig) -> Option<GraphIo> {
    if config.variant != Variant::Fusion {
        return None;
    }
    let hm = config.magnetic_hidden;
    Some(GraphIo {
        inputs: vec![
            TensorSpec::batched("magnetic", &[MAGNETIC_LEN]),
            TensorSpec::batched("pose", &[POSE_LEN]),
            TensorSpec::batched("mag_h", &[hm]),
            TensorSpec::batched("mag_c", &[hm]),
        ],
        outputs: vec![TensorSpec::batched("mag_h_out", &[hm]), TensorSpec::batched("mag_c_out", &[hm])],
    })
}

/// Writes both graphs for `weights` (validated first).
pub fn write_graphs(weights: &Weights) -> Result<Graphs> {
    weights.validate()?;
    let magnetic = match (&weights.magnetic, magnetic_io(&weights.config)) {
        (Some(lstm), Some(io)) => Some(magnetic_model(weights, lstm, &io).encode_to_vec()),
        _ => None,
    };
    let magnetic_sha = magnetic.as_ref().map(|bytes| sha256_hex(bytes));
    let fusion = fusion_model(weights, magnetic_sha.as_deref()).encode_to_vec();
    Ok(Graphs { fusion, magnetic })
}

/// Lower-case hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    let mut s = String::with_capacity(64);
    for b in digest {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

fn fusion_model(w: &Weights, magnetic_sha: Option<&str>) -> pb::ModelProto {
    let c = &w.config;
    let n = &w.normalization;
    let mut g = Builder::default();

    // 1. De-quantisation: d = (bin + 0.5) * 2 range / bins - range, then d / flow_scale.
    let bin_px = 2.0 * c.range_px / f64::from(c.bins);
    let half = g.scalar(0.5);
    let x = g.op("Add", &["flow", &half]);
    let step = g.scalar(bin_px as f32);
    let x = g.op("Mul", &[&x, &step]);
    let range = g.scalar(c.range_px as f32);
    let x = g.op("Sub", &[&x, &range]);
    let scale = g.scalar(n.flow_scale_px as f32);
    let mut x = g.op("Div", &[&x, &scale]);

    // 2. CNN, flatten, feature layer.
    for (i, conv) in w.convs.iter().enumerate() {
        let wt = g.init(&format!("conv{i}.weight"), &conv.weight.shape, conv.weight.data.clone());
        let b = g.init(&format!("conv{i}.bias"), &conv.bias.shape, conv.bias.data.clone());
        let attrs = vec![
            attr_ints("kernel_shape", &[3, 3]),
            attr_ints("strides", &[2, 2]),
            attr_ints("pads", &[1, 1, 1, 1]),
            attr_ints("dilations", &[1, 1]),
            attr_int("group", 1),
        ];
        let y = g.op_attrs("Conv", &[&x, &wt, &b], attrs);
        x = g.op("Relu", &[&y]);
    }
    let flat = g.op_attrs("Flatten", &[&x], vec![attr_int("axis", 1)]);
    let feat = g.linear("feature", &flat, &w.feature.weight.data, &w.feature.bias.data, c.feature);
    let feat = g.op("Relu", &[&feat]);

    // 3. Pose features.
    let p = g.slice("pose", 0, 3);
    let q = g.slice("pose", 3, 7);
    let center = g.init("pos_center", &[3], n.pos_center_m.iter().map(|&v| v as f32).collect());
    let pos_scale = g.scalar(n.pos_scale_m as f32);
    let pf = g.op("Sub", &[&p, &center]);
    let pf = g.op("Div", &[&pf, &pos_scale]);

    // 4-5. Core LSTM over [feature, mag_h, pose features].
    let mut parts: Vec<&str> = vec![&feat];
    if c.variant == Variant::Fusion {
        parts.push("mag_h");
    }
    parts.push(&pf);
    parts.push(&q);
    let core_x = g.op_attrs("Concat", &parts, vec![attr_int("axis", 1)]);
    let (h, _) = g.lstm("core", &core_x, "core_h", "core_c", &w.core, c.core_hidden, "core_h_out", "core_c_out");

    // 6. Head.
    let u = g.linear("head", &h, &w.head.weight.data, &w.head.bias.data, 6);
    let rho = g.slice(&u, 0, 3);
    let t_scale = g.scalar(n.t_scale_m as f32);
    let rho = g.op("Mul", &[&rho, &t_scale]);
    let omega = g.slice(&u, 3, 6);
    let r_scale = g.scalar(n.r_scale_rad as f32);
    let omega = g.op("Mul", &[&omega, &r_scale]);

    // 7. SE(3) exponential.
    let (t, q_inc_w, q_inc_v) = g.exp_se3(&rho, &omega);

    // 8. Composition: p' = p + R(q) t, q' = normalise(q * q_inc).
    let qw = g.slice(&q, 0, 1);
    let qv = g.slice(&q, 1, 4);
    let rt = g.rotate(&qw, &qv, &t, false);
    let mut p_out = g.op("Add", &[&p, &rt]);
    // 9. Magnetic anchor (fusion): p' += sigmoid(gain(h')) * fresh * (anchor - p').
    if let (Variant::Fusion, Some(gain)) = (c.variant, &w.gain) {
        let logit = g.linear("gain", &h, &gain.weight.data, &gain.bias.data, 1);
        let k = g.op("Sigmoid", &[&logit]);
        let fresh = g.slice("anchor", 3, 4);
        let k = g.op("Mul", &[&k, &fresh]);
        let a = g.slice("anchor", 0, 3);
        let d = g.op("Sub", &[&a, &p_out]);
        let kd = g.op("Mul", &[&k, &d]);
        p_out = g.op("Add", &[&p_out, &kd]);
    }
    let (ow, ov) = g.quat_mul(&qw, &qv, &q_inc_w, &q_inc_v);
    let q_out = g.op_attrs("Concat", &[&ow, &ov], vec![attr_int("axis", 1)]);
    let sq = g.op("Mul", &[&q_out, &q_out]);
    let norm2 = g.sum_last(&sq);
    let norm = g.op("Sqrt", &[&norm2]);
    let q_out = g.op("Div", &[&q_out, &norm]);
    g.op_to("Concat", &[&p_out, &q_out], vec![attr_int("axis", 1)], "pose_out");

    let mut meta = vec![(META_VARIANT, c.variant.as_str().to_string())];
    if let Some(sha) = magnetic_sha {
        meta.push((META_MAGNETIC_SHA256, sha.to_string()));
    }
    g.finish("capsule_fusion_core_step", &fusion_io(c), &meta)
}

fn magnetic_model(w: &Weights, lstm: &LstmWeights, io: &GraphIo) -> pb::ModelProto {
    let c = &w.config;
    let n = &w.normalization;
    let mut g = Builder::default();

    let pm = g.slice("magnetic", 0, 3);
    let axis = g.slice("magnetic", 3, 6);
    let valid = g.slice("magnetic", 6, 7);
    let dt = g.slice("magnetic", 7, 8);
    let p = g.slice("pose", 0, 3);
    let qw = g.slice("pose", 3, 4);
    let qv = g.slice("pose", 4, 7);

    // valid * R^T (p_magnet - p) / mag_pos_scale, valid * R^T axis, valid, dt / dt_scale.
    let d = g.op("Sub", &[&pm, &p]);
    let rd = g.rotate(&qw, &qv, &d, true);
    let rd = g.op("Mul", &[&valid, &rd]);
    let mag_scale = g.scalar(n.mag_pos_scale_m as f32);
    let rd = g.op("Div", &[&rd, &mag_scale]);
    let ra = g.rotate(&qw, &qv, &axis, true);
    let ra = g.op("Mul", &[&valid, &ra]);
    let dt_scale = g.scalar(n.dt_scale_s as f32);
    let dtn = g.op("Div", &[&dt, &dt_scale]);
    let x = g.op_attrs("Concat", &[&rd, &ra, &valid, &dtn], vec![attr_int("axis", 1)]);
    g.lstm("magnetic", &x, "mag_h", "mag_c", lstm, c.magnetic_hidden, "mag_h_out", "mag_c_out");

    let meta = vec![(META_VARIANT, c.variant.as_str().to_string())];
    g.finish("capsule_fusion_magnetic_step", io, &meta)
}

#[derive(Default)]
struct Builder {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    counter: usize,
}

impl Builder {
    fn fresh(&mut self, hint: &str) -> String {
        self.counter += 1;
        format!("{hint}_{}", self.counter)
    }

    /// An f32 initializer; returns its name.
    fn init(&mut self, name: &str, dims: &[usize], data: Vec<f32>) -> String {
        let raw = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(pb::TensorProto {
            name: name.to_string(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: pb::tensor_proto::DataType::Float as i32,
            raw_data: raw,
            ..Default::default()
        });
        name.to_string()
    }

    fn init_i64(&mut self, hint: &str, data: &[i64]) -> String {
        let name = self.fresh(hint);
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: vec![data.len() as i64],
            data_type: pb::tensor_proto::DataType::Int64 as i32,
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// A rank-0 f32 constant.
    fn scalar(&mut self, v: f32) -> String {
        let name = self.fresh("const");
        self.initializers.push(pb::TensorProto {
            name: name.clone(),
            dims: vec![],
            data_type: pb::tensor_proto::DataType::Float as i32,
            raw_data: v.to_le_bytes().to_vec(),
            ..Default::default()
        });
        name
    }

    fn op_to(&mut self, op: &str, inputs: &[&str], attribute: Vec<pb::AttributeProto>, output: &str) {
        let name = self.fresh(op);
        self.nodes.push(pb::NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.to_string()],
            name,
            op_type: op.to_string(),
            attribute,
            ..Default::default()
        });
    }

    fn op_attrs(&mut self, op: &str, inputs: &[&str], attrs: Vec<pb::AttributeProto>) -> String {
        let out = self.fresh(&op.to_lowercase());
        self.op_to(op, inputs, attrs, &out);
        out
    }

    fn op(&mut self, op: &str, inputs: &[&str]) -> String {
        self.op_attrs(op, inputs, vec![])
    }

    /// `x[:, start..end]` of a rank-2 tensor.
    fn slice(&mut self, x: &str, start: i64, end: i64) -> String {
        let starts = self.init_i64("starts", &[start]);
        let ends = self.init_i64("ends", &[end]);
        let axes = self.init_i64("axes", &[1]);
        self.op("Slice", &[x, &starts, &ends, &axes])
    }

    /// Sum over axis 1, kept: `[N, k] -> [N, 1]`.
    fn sum_last(&mut self, x: &str) -> String {
        let axes = self.init_i64("axes", &[1]);
        self.op_attrs("ReduceSum", &[x, &axes], vec![attr_int("keepdims", 1)])
    }

    /// `x W^T + b` with `W` `[out, in]` row-major (stored transposed, `[in, out]`).
    fn linear(&mut self, name: &str, x: &str, weight: &[f32], bias: &[f32], out: usize) -> String {
        let input = weight.len() / out;
        let wt = transpose(weight, out, input);
        let wt = self.init(&format!("{name}.weight_t"), &[input, out], wt);
        let b = self.init(&format!("{name}.bias"), &[out], bias.to_vec());
        let y = self.op("MatMul", &[x, &wt]);
        self.op("Add", &[&y, &b])
    }

    /// One LSTM cell; writes the new state to `h_out`, `c_out` and returns their names.
    #[allow(clippy::too_many_arguments)]
    fn lstm(
        &mut self,
        name: &str,
        x: &str,
        h: &str,
        c: &str,
        w: &LstmWeights,
        hidden: usize,
        h_out: &str,
        c_out: &str,
    ) -> (String, String) {
        let input = w.w_ih.data.len() / (4 * hidden);
        // W = [W_ih | W_hh] is [4H, in + H]; stored transposed, [in + H, 4H].
        let mut stacked = Vec::with_capacity(4 * hidden * (input + hidden));
        for row in 0..4 * hidden {
            stacked.extend_from_slice(&w.w_ih.data[row * input..(row + 1) * input]);
            stacked.extend_from_slice(&w.w_hh.data[row * hidden..(row + 1) * hidden]);
        }
        let wt = transpose(&stacked, 4 * hidden, input + hidden);
        let wt = self.init(&format!("{name}.w_t"), &[input + hidden, 4 * hidden], wt);
        let b = self.init(&format!("{name}.bias"), &[4 * hidden], w.bias.data.clone());
        let xh = self.op_attrs("Concat", &[x, h], vec![attr_int("axis", 1)]);
        let z = self.op("MatMul", &[&xh, &wt]);
        let z = self.op("Add", &[&z, &b]);
        let hd = hidden as i64;
        let zi = self.slice(&z, 0, hd);
        let zf = self.slice(&z, hd, 2 * hd);
        let zg = self.slice(&z, 2 * hd, 3 * hd);
        let zo = self.slice(&z, 3 * hd, 4 * hd);
        let i = self.op("Sigmoid", &[&zi]);
        let f = self.op("Sigmoid", &[&zf]);
        let gg = self.op("Tanh", &[&zg]);
        let o = self.op("Sigmoid", &[&zo]);
        let fc = self.op("Mul", &[&f, c]);
        let ig = self.op("Mul", &[&i, &gg]);
        self.op_to("Add", &[&fc, &ig], vec![], c_out);
        let tc = self.op("Tanh", &[c_out]);
        self.op_to("Mul", &[&o, &tc], vec![], h_out);
        (h_out.to_string(), c_out.to_string())
    }

    /// `v` rolled left by one and by two along axis 1: `(v1, v2, v0)` and `(v2, v0, v1)`.
    fn rolls(&mut self, v: &str) -> (String, String) {
        let v0 = self.slice(v, 0, 1);
        let v12 = self.slice(v, 1, 3);
        let v2 = self.slice(v, 2, 3);
        let v01 = self.slice(v, 0, 2);
        let r1 = self.op_attrs("Concat", &[&v12, &v0], vec![attr_int("axis", 1)]);
        let r2 = self.op_attrs("Concat", &[&v2, &v01], vec![attr_int("axis", 1)]);
        (r1, r2)
    }

    /// Batched cross product of `[N, 3]` tensors.
    fn cross(&mut self, a: &str, b: &str) -> String {
        let (a1, a2) = self.rolls(a);
        let (b1, b2) = self.rolls(b);
        let l = self.op("Mul", &[&a1, &b2]);
        let r = self.op("Mul", &[&a2, &b1]);
        self.op("Sub", &[&l, &r])
    }

    /// Rotates `v` by the unit quaternion `(qw, qv)` (or by its inverse):
    /// `v + 2 (w u + qv x u)` with `u = qv x v` (inverse: `w` negated).
    fn rotate(&mut self, qw: &str, qv: &str, v: &str, inverse: bool) -> String {
        let u = self.cross(qv, v);
        let wu = self.op("Mul", &[qw, &u]);
        let qu = self.cross(qv, &u);
        let s = if inverse { self.op("Sub", &[&qu, &wu]) } else { self.op("Add", &[&wu, &qu]) };
        let two = self.scalar(2.0);
        let s = self.op("Mul", &[&s, &two]);
        self.op("Add", &[v, &s])
    }

    /// Hamilton product `(w1, v1) (w2, v2) = (w1 w2 - v1.v2, w1 v2 + w2 v1 + v1 x v2)`.
    fn quat_mul(&mut self, w1: &str, v1: &str, w2: &str, v2: &str) -> (String, String) {
        let ww = self.op("Mul", &[w1, w2]);
        let vv = self.op("Mul", &[v1, v2]);
        let dot = self.sum_last(&vv);
        let w = self.op("Sub", &[&ww, &dot]);
        let a = self.op("Mul", &[w1, v2]);
        let b = self.op("Mul", &[w2, v1]);
        let cr = self.cross(v1, v2);
        let v = self.op("Add", &[&a, &b]);
        let v = self.op("Add", &[&v, &cr]);
        (w, v)
    }

    /// SE(3) exponential of `(rho, omega)` as `docs/model.md` step 7; returns `(t, q_w, q_v)`.
    fn exp_se3(&mut self, rho: &str, omega: &str) -> (String, String, String) {
        let sq = self.op("Mul", &[omega, omega]);
        let sq = self.sum_last(&sq);
        let eps = self.scalar(THETA_EPSILON_SQ as f32);
        let sq = self.op("Add", &[&sq, &eps]);
        let theta = self.op("Sqrt", &[&sq]);
        let half_c = self.scalar(0.5);
        let half = self.op("Mul", &[&theta, &half_c]);
        let sin_half = self.op("Sin", &[&half]);
        let cos_half = self.op("Cos", &[&half]);
        let k = self.op("Div", &[&sin_half, &theta]);
        let qv = self.op("Mul", &[omega, &k]);
        // a = (1 - cos theta) / theta^2 = 0.5 (sin(theta/2) / (theta/2))^2
        let sinc = self.op("Div", &[&sin_half, &half]);
        let sinc2 = self.op("Mul", &[&sinc, &sinc]);
        let a = self.op("Mul", &[&sinc2, &half_c]);
        // b = (theta - sin theta) / theta^3, or 1/6 - theta^2/120 below the threshold.
        let sin_t = self.op("Sin", &[&theta]);
        let num = self.op("Sub", &[&theta, &sin_t]);
        let t2 = self.op("Mul", &[&theta, &theta]);
        let t3 = self.op("Mul", &[&t2, &theta]);
        let b_exact = self.op("Div", &[&num, &t3]);
        let sixth = self.scalar((1.0f64 / 6.0) as f32);
        let c120 = self.scalar(120.0);
        let t2s = self.op("Div", &[&t2, &c120]);
        let b_series = self.op("Sub", &[&sixth, &t2s]);
        let thr = self.scalar(SERIES_THRESHOLD as f32);
        let small = self.op("Less", &[&theta, &thr]);
        let b = self.op("Where", &[&small, &b_series, &b_exact]);
        // t = rho + a (omega x rho) + b (omega x (omega x rho))
        let wr = self.cross(omega, rho);
        let wwr = self.cross(omega, &wr);
        let awr = self.op("Mul", &[&a, &wr]);
        let bwwr = self.op("Mul", &[&b, &wwr]);
        let t = self.op("Add", &[rho, &awr]);
        let t = self.op("Add", &[&t, &bwwr]);
        (t, cos_half, qv)
    }

    fn finish(self, name: &str, io: &GraphIo, meta: &[(&str, String)]) -> pb::ModelProto {
        let graph = pb::GraphProto {
            node: self.nodes,
            name: name.to_string(),
            initializer: self.initializers,
            input: io.inputs.iter().map(value_info).collect(),
            output: io.outputs.iter().map(value_info).collect(),
            ..Default::default()
        };
        pb::ModelProto {
            ir_version: IR_VERSION,
            opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: OPSET }],
            producer_name: "capsule-model".to_string(),
            producer_version: env!("CARGO_PKG_VERSION").to_string(),
            doc_string: "One recurrent step of the capsule fusion network; see docs/model.md".to_string(),
            graph: Some(graph),
            metadata_props: meta
                .iter()
                .map(|(k, v)| pb::StringStringEntryProto { key: k.to_string(), value: v.clone() })
                .collect(),
            ..Default::default()
        }
    }
}

fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

fn value_info(spec: &TensorSpec) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = spec
        .shape
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Dim::Fixed(n) => Value::DimValue(*n as i64),
                Dim::Symbol(s) => Value::DimParam(s.clone()),
            }),
            ..Default::default()
        })
        .collect();
    pb::ValueInfoProto {
        name: spec.name.clone(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn attr_int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.to_string(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

/// What an encoded graph declares: inputs and outputs, metadata, opset.
pub(crate) struct Declared {
    pub io: GraphIo,
    pub metadata: Vec<(String, String)>,
    pub opset: i64,
}

/// The declared inputs and outputs of an encoded graph, and its metadata, read back from the
/// bytes (used by bundle verification). Errors name `file`.
pub(crate) fn read_io(file: &std::path::Path, bytes: &[u8]) -> Result<Declared> {
    let model = pb::ModelProto::decode(bytes)
        .map_err(|e| ModelError::bundle(file, format!("not an ONNX model (protobuf decode: {e})")))?;
    let opset = model
        .opset_import
        .iter()
        .find(|o| o.domain.is_empty() || o.domain == "ai.onnx")
        .map(|o| o.version)
        .unwrap_or(0);
    let graph = model.graph.as_ref().ok_or_else(|| ModelError::bundle(file, "the ONNX model has no graph"))?;
    let spec = |v: &pb::ValueInfoProto| -> Result<TensorSpec> {
        use pb::tensor_shape_proto::dimension::Value;
        let shape = match v.r#type.as_ref().and_then(|t| t.value.as_ref()) {
            Some(pb::type_proto::Value::TensorType(t)) => {
                if t.elem_type != pb::tensor_proto::DataType::Float as i32 {
                    return Err(ModelError::bundle(file, format!("{} is not a float tensor", v.name)));
                }
                let dims = t.shape.as_ref().map(|s| s.dim.as_slice()).unwrap_or(&[]);
                dims.iter()
                    .map(|d| match &d.value {
                        Some(Value::DimValue(n)) if *n >= 0 => Ok(Dim::Fixed(*n as u64)),
                        Some(Value::DimParam(s)) => Ok(Dim::Symbol(s.clone())),
                        _ => Err(ModelError::bundle(file, format!("{} has an unknown dimension", v.name))),
                    })
                    .collect::<Result<Vec<_>>>()?
            }
            _ => return Err(ModelError::bundle(file, format!("{} has no tensor type", v.name))),
        };
        Ok(TensorSpec { name: v.name.clone(), shape })
    };
    let io = GraphIo {
        inputs: graph.input.iter().map(spec).collect::<Result<_>>()?,
        outputs: graph.output.iter().map(spec).collect::<Result<_>>()?,
    };
    let metadata = model.metadata_props.iter().map(|e| (e.key.clone(), e.value.clone())).collect();
    Ok(Declared { io, metadata, opset })
}

/// Describes the first difference between two input/output lists, for error messages.
pub(crate) fn io_difference(found: &GraphIo, expected: &GraphIo) -> Option<String> {
    for (kind, f, e) in [("input", &found.inputs, &expected.inputs), ("output", &found.outputs, &expected.outputs)] {
        for (i, (a, b)) in f.iter().zip(e.iter()).enumerate() {
            if a.name != b.name {
                return Some(format!("{kind} {i} is named {:?}, expected {:?}", a.name, b.name));
            }
            if a.shape != b.shape {
                return Some(format!(
                    "{kind} {:?} has shape {}, expected {}",
                    a.name,
                    a.shape_string(),
                    b.shape_string()
                ));
            }
        }
        if f.len() != e.len() {
            let names = |v: &[TensorSpec]| v.iter().map(|s| s.name.clone()).collect::<Vec<_>>().join(", ");
            return Some(format!("{} {kind}s ({}), expected {} ({})", f.len(), names(f), e.len(), names(e)));
        }
    }
    None
}
