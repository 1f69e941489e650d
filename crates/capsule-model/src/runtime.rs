//! The tract runtime: a loaded bundle with optimised plans built once and shared by every
//! session, per-session recurrent [`State`], and batched steps over several sessions.
//!
//! Plans are built for a few fixed batch sizes (default 1, 2, 4, 8; a fixed size runs faster
//! in tract than a symbolic one). A batch of any length is split into runs of those sizes,
//! largest first (e.g. 11 = 8 + 2 + 1).

use std::path::Path;
use std::sync::{Arc, Mutex};

use prost::Message;
use tract_onnx::prelude::*;

use crate::bundle::{Bundle, BundleMeta, Manifest, build_manifest};
use crate::error::InputError;
use crate::onnx::{self, Dim, FUSION_FILE, GraphIo, MAGNETIC_FILE};
use crate::weights::{ANCHOR_LEN, MAGNETIC_LEN, NetConfig, POSE_LEN, Variant, Weights};
use crate::{ModelError, Result};

/// Batch sizes planned by default.
pub const DEFAULT_BATCH_SIZES: [usize; 4] = [1, 2, 4, 8];
/// Largest accepted planned batch size.
pub const MAX_BATCH_SIZE: usize = 256;

/// How to build the plans.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RuntimeOptions {
    /// Batch sizes to plan for (1 is always added). More sizes cost load time and memory.
    pub batch_sizes: Vec<usize>,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self { batch_sizes: DEFAULT_BATCH_SIZES.to_vec() }
    }
}

type Plan = Arc<TypedRunnableModel>;

/// Execution states kept per plan for reuse (spawning one per call costs about as much as the
/// magnetic graph's arithmetic). At most this many are kept; more concurrent calls spawn.
const POOLED_STATES: usize = 8;

/// One plan and its idle execution states.
struct Planned {
    plan: Plan,
    idle: Mutex<Vec<TypedSimpleState>>,
}

impl Planned {
    fn run(&self, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let pooled = self.idle.lock().ok().and_then(|mut idle| idle.pop());
        let mut state = match pooled {
            Some(state) => state,
            None => self.plan.spawn()?,
        };
        // On an error the state is dropped rather than reused.
        let outputs = state.run(inputs)?;
        if let Ok(mut idle) = self.idle.lock()
            && idle.len() < POOLED_STATES
        {
            idle.push(state);
        }
        Ok(outputs)
    }
}

/// Plans of one graph, by batch size (descending).
struct Plans {
    by_size: Vec<(usize, Planned)>,
}

impl Plans {
    fn build(bytes: &[u8], io: &GraphIo, sizes: &[usize], file: &str) -> Result<Plans> {
        let ctx = |what: &str| format!("{file}: {what}");
        let proto = tract_onnx::pb::ModelProto::decode(bytes)
            .map_err(|e| ModelError::tract(ctx("decoding"), format!("protobuf decode: {e}")))?;
        let base =
            tract_onnx::onnx().model_for_proto_model(&proto).map_err(|e| ModelError::tract(ctx("parsing"), e))?;
        let mut by_size = Vec::with_capacity(sizes.len());
        for &n in sizes {
            let mut model = base.clone();
            for (i, spec) in io.inputs.iter().enumerate() {
                let shape: Vec<usize> = spec
                    .shape
                    .iter()
                    .map(|d| match d {
                        Dim::Fixed(v) => *v as usize,
                        Dim::Symbol(_) => n,
                    })
                    .collect();
                model
                    .set_input_fact(i, InferenceFact::dt_shape(DatumType::F32, shape))
                    .map_err(|e| ModelError::tract(ctx("input facts"), e))?;
            }
            let inputs = model.input_outlets().map_err(|e| ModelError::tract(ctx("inputs"), e))?.to_vec();
            for (i, outlet) in inputs.iter().enumerate() {
                let name = &model.node(outlet.node).name;
                if io.inputs.get(i).map(|s| &s.name) != Some(name) {
                    return Err(ModelError::bundle(file, format!("tract sees input {i} as {name:?}")));
                }
            }
            let plan = model
                .into_optimized()
                .map_err(|e| ModelError::tract(ctx(&format!("optimising for batch {n}")), e))?
                .into_runnable()
                .map_err(|e| ModelError::tract(ctx(&format!("planning for batch {n}")), e))?;
            if plan.model().output_outlets().map(|o| o.len()).unwrap_or(0) != io.outputs.len() {
                return Err(ModelError::bundle(
                    file,
                    format!("tract plans a different number of outputs than {}", io.outputs.len()),
                ));
            }
            by_size.push((n, Planned { plan, idle: Mutex::new(Vec::new()) }));
        }
        by_size.sort_by_key(|(n, _)| std::cmp::Reverse(*n));
        Ok(Plans { by_size })
    }

    /// The largest planned size not above `remaining` (size 1 is always planned).
    fn pick(&self, remaining: usize) -> Option<&(usize, Planned)> {
        self.by_size.iter().find(|(n, _)| *n <= remaining)
    }
}

struct Inner {
    manifest: Manifest,
    core: Plans,
    magnetic: Option<Plans>,
}

/// A loaded model: cheap to clone (an `Arc`), `Send + Sync`, shared by every session.
#[derive(Clone)]
pub struct Model {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let sizes: Vec<usize> = self.inner.core.by_size.iter().map(|(n, _)| *n).collect();
        f.debug_struct("Model")
            .field("version", &self.inner.manifest.version)
            .field("variant", &self.inner.manifest.variant)
            .field("batch_sizes", &sizes)
            .finish()
    }
}

/// One session's recurrent state and current pose.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    /// Current pose: position (3, metres, world) then unit quaternion (w, x, y, z), camera ->
    /// world. The latest core step's output, or the initial pose.
    pub pose: [f32; POSE_LEN],
    /// Magnetic LSTM state (empty for DVO).
    pub mag_h: Vec<f32>,
    pub mag_c: Vec<f32>,
    /// Core LSTM state.
    pub core_h: Vec<f32>,
    pub core_c: Vec<f32>,
    /// The magnetic anchor the next core step uses (fusion variant, `docs/model.md` step 9):
    /// the camera position of the latest valid fit (3, metres, world), then 1 if a valid fit
    /// with a camera position arrived since the previous core step, else 0. Set by
    /// [`Model::step_magnetic`]; the fresh flag is cleared by [`Model::step_core`].
    pub anchor: [f32; ANCHOR_LEN],
}

/// One magnetic sample for [`Model::step_magnetic`] (`docs/model.md`, `magnetic.onnx`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagneticInput {
    /// Magnet position, metres, world frame.
    pub position_m: [f32; 3],
    /// Magnet moment axis, unit, world frame.
    pub axis: [f32; 3],
    /// Whether the fit succeeded; if not, position and axis are ignored (sent as zeros).
    pub valid: bool,
    /// Seconds since the previous magnetic sample (0 for the first); clamped to [0, 1].
    pub dt_s: f32,
    /// The camera position this fit implies through the hand-eye calibration (metres, world),
    /// for the magnetic anchor; `None` leaves the anchor as it is.
    pub camera_position_m: Option<[f32; 3]>,
}

impl MagneticInput {
    /// A sample whose fit failed.
    pub fn invalid(dt_s: f32) -> Self {
        Self { position_m: [0.0; 3], axis: [0.0; 3], valid: false, dt_s, camera_position_m: None }
    }

    /// The graph's 8 input values: position, axis (zeros if invalid), valid, clamped dt.
    pub fn to_values(&self) -> [f32; MAGNETIC_LEN] {
        let mut v = [0.0; MAGNETIC_LEN];
        if self.valid {
            v[..3].copy_from_slice(&self.position_m);
            v[3..6].copy_from_slice(&self.axis);
            v[6] = 1.0;
        }
        v[7] = self.dt_s.clamp(0.0, 1.0);
        v
    }

    fn check(&self, session: usize) -> Result<(), InputError> {
        if !self.dt_s.is_finite() {
            return Err(InputError::NonFinite {
                session,
                what: "magnetic.dt_s",
                index: 0,
                value: f64::from(self.dt_s),
            });
        }
        if self.valid {
            let camera = self.camera_position_m.unwrap_or_default();
            for (what, values) in [
                ("magnetic.position_m", &self.position_m),
                ("magnetic.axis", &self.axis),
                ("magnetic.camera_position_m", &camera),
            ] {
                if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                    return Err(InputError::NonFinite { session, what, index: i, value: f64::from(values[i]) });
                }
            }
        }
        Ok(())
    }
}

/// A flow input for [`Model::step_core`]: bin indices in `[0, bins)`, `2 * H * W` values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Flow<'a> {
    /// Channel-planar (x plane then y plane, each row-major), as f32 (integers).
    PlanarF32(&'a [f32]),
    /// Channel-planar bins.
    PlanarU16(&'a [u16]),
    /// Channel-planar bins.
    PlanarU32(&'a [u32]),
    /// The wire order of `QuantizedFlow.values`: x then y per pixel, row-major. De-interleaved
    /// while copying into the graph's input.
    InterleavedU32(&'a [u32]),
}

impl<'a> From<&'a [f32]> for Flow<'a> {
    fn from(v: &'a [f32]) -> Self {
        Flow::PlanarF32(v)
    }
}

impl<'a> From<&'a [u16]> for Flow<'a> {
    fn from(v: &'a [u16]) -> Self {
        Flow::PlanarU16(v)
    }
}

impl<'a> From<&'a [u32]> for Flow<'a> {
    fn from(v: &'a [u32]) -> Self {
        Flow::PlanarU32(v)
    }
}

impl Flow<'_> {
    fn len(&self) -> usize {
        match self {
            Flow::PlanarF32(v) => v.len(),
            Flow::PlanarU16(v) => v.len(),
            Flow::PlanarU32(v) | Flow::InterleavedU32(v) => v.len(),
        }
    }

    fn check(&self, session: usize, config: &NetConfig) -> Result<(), InputError> {
        let expected = config.flow_len();
        if self.len() != expected {
            return Err(InputError::FlowLength {
                session,
                got: self.len(),
                expected,
                width: config.flow_width,
                height: config.flow_height,
            });
        }
        let bins = config.bins;
        let bad = |index: usize, value: f64| Err(InputError::FlowBin { session, index, value, bins });
        match self {
            Flow::PlanarF32(v) => {
                if let Some(i) = v.iter().position(|&b| !(b >= 0.0 && b < bins as f32 && b.fract() == 0.0)) {
                    if !v[i].is_finite() {
                        return Err(InputError::NonFinite { session, what: "flow", index: i, value: f64::from(v[i]) });
                    }
                    return bad(i, f64::from(v[i]));
                }
            }
            Flow::PlanarU16(v) => {
                if let Some(i) = v.iter().position(|&b| u32::from(b) >= bins) {
                    return bad(i, f64::from(v[i]));
                }
            }
            Flow::PlanarU32(v) | Flow::InterleavedU32(v) => {
                if let Some(i) = v.iter().position(|&b| b >= bins) {
                    return bad(i, f64::from(v[i]));
                }
            }
        }
        Ok(())
    }

    /// Appends the planar f32 values to `out`.
    fn write_planar(&self, out: &mut Vec<f32>) {
        match self {
            Flow::PlanarF32(v) => out.extend_from_slice(v),
            Flow::PlanarU16(v) => out.extend(v.iter().map(|&b| f32::from(b))),
            Flow::PlanarU32(v) => out.extend(v.iter().map(|&b| b as f32)),
            Flow::InterleavedU32(v) => {
                out.extend(v.iter().step_by(2).map(|&b| b as f32));
                out.extend(v.iter().skip(1).step_by(2).map(|&b| b as f32));
            }
        }
    }
}

impl Model {
    /// Opens and verifies the bundle in `dir` ([`Bundle::open`]) and builds its plans with
    /// the default options.
    pub fn load(dir: &Path) -> Result<Model> {
        Self::from_bundle(Bundle::open(dir)?, &RuntimeOptions::default())
    }

    /// [`Model::load`] with explicit options.
    pub fn load_with(dir: &Path, options: &RuntimeOptions) -> Result<Model> {
        Self::from_bundle(Bundle::open(dir)?, options)
    }

    /// Builds the plans of an already verified bundle.
    pub fn from_bundle(bundle: Bundle, options: &RuntimeOptions) -> Result<Model> {
        let sizes = plan_sizes(options)?;
        let manifest = bundle.manifest;
        let core_io = manifest
            .graphs
            .get(FUSION_FILE)
            .cloned()
            .ok_or_else(|| ModelError::bundle(FUSION_FILE, "no graph entry in the manifest"))?;
        let core = Plans::build(&bundle.fusion_onnx, &core_io, &sizes, FUSION_FILE)?;
        let magnetic = match (&bundle.magnetic_onnx, manifest.graphs.get(MAGNETIC_FILE)) {
            (Some(bytes), Some(io)) => Some(Plans::build(bytes, io, &sizes, MAGNETIC_FILE)?),
            (None, None) => None,
            _ => return Err(ModelError::bundle(MAGNETIC_FILE, "graph and manifest entry do not match")),
        };
        if manifest.variant == Variant::Fusion && magnetic.is_none() {
            return Err(ModelError::bundle(MAGNETIC_FILE, "missing from a fusion bundle"));
        }
        Ok(Model { inner: Arc::new(Inner { manifest, core, magnetic }) })
    }

    /// Writes the graphs of `weights` in memory and loads them, without a bundle on disk: for
    /// checking an export before publishing it. The manifest is the one
    /// [`crate::write_bundle`] would write (version included) with default metadata.
    pub fn from_weights(weights: &Weights, options: &RuntimeOptions) -> Result<Model> {
        let graphs = onnx::write_graphs(weights)?;
        let manifest = build_manifest(weights, &graphs, &BundleMeta::default())?;
        let bundle = Bundle {
            dir: std::path::PathBuf::new(),
            manifest,
            fusion_onnx: graphs.fusion,
            magnetic_onnx: graphs.magnetic,
        };
        Self::from_bundle(bundle, options)
    }

    /// The bundle's manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.inner.manifest
    }

    /// The bundle's version, e.g. `fusion-20261212-1a2b3c4d`.
    pub fn version(&self) -> &str {
        &self.inner.manifest.version
    }

    /// Fusion or DVO.
    pub fn variant(&self) -> Variant {
        self.inner.manifest.variant
    }

    /// The network sizes.
    pub fn config(&self) -> &NetConfig {
        &self.inner.manifest.config
    }

    /// Planned batch sizes, descending.
    pub fn batch_sizes(&self) -> Vec<usize> {
        self.inner.core.by_size.iter().map(|(n, _)| *n).collect()
    }

    /// A fresh session state: zero recurrent state at `initial_pose` (finite; the quaternion is
    /// normalised, and refused if its norm is below 1e-6).
    pub fn new_state(&self, initial_pose: [f32; POSE_LEN]) -> Result<State> {
        let pose = checked_pose(0, &initial_pose)?;
        let c = self.config();
        let hm = c.magnetic_state_len();
        Ok(State {
            pose,
            mag_h: vec![0.0; hm],
            mag_c: vec![0.0; hm],
            core_h: vec![0.0; c.core_hidden],
            core_c: vec![0.0; c.core_hidden],
            anchor: [0.0; ANCHOR_LEN],
        })
    }

    /// Checks one magnetic input as [`Model::step_magnetic`] would (e.g. to refuse a bad
    /// sample of one session before batching it with others).
    pub fn check_magnetic(&self, input: &MagneticInput) -> Result<(), InputError> {
        input.check(0)
    }

    /// Checks one flow as [`Model::step_core`] would.
    pub fn check_flow(&self, flow: Flow<'_>) -> Result<(), InputError> {
        flow.check(0, self.config())
    }

    /// One magnetic step for every session of the batch: updates `mag_h` and `mag_c` from the
    /// sample and the session's current pose, and the anchor from a valid sample's camera
    /// position. Everything is checked before anything runs: on
    /// an error (naming the batch index) no state has changed.
    pub fn step_magnetic(&self, batch: &mut [(&mut State, MagneticInput)]) -> Result<()> {
        let plans = self.inner.magnetic.as_ref().ok_or(InputError::NoMagneticGraph { variant: self.variant() })?;
        let hm = self.config().magnetic_hidden;
        for (i, (state, input)) in batch.iter().enumerate() {
            input.check(i)?;
            self.check_state(i, state)?;
        }
        let mut start = 0;
        while start < batch.len() {
            let (n, plan) = plans.pick(batch.len() - start).ok_or_else(no_plan)?;
            let n = *n;
            let chunk = &mut batch[start..start + n];
            let mut magnetic = Vec::with_capacity(n * MAGNETIC_LEN);
            let mut pose = Vec::with_capacity(n * POSE_LEN);
            let mut h = Vec::with_capacity(n * hm);
            let mut c = Vec::with_capacity(n * hm);
            for (state, input) in chunk.iter() {
                magnetic.extend_from_slice(&input.to_values());
                pose.extend_from_slice(&state.pose);
                h.extend_from_slice(&state.mag_h);
                c.extend_from_slice(&state.mag_c);
            }
            let inputs = tvec![
                tensor(&[n, MAGNETIC_LEN], &magnetic)?,
                tensor(&[n, POSE_LEN], &pose)?,
                tensor(&[n, hm], &h)?,
                tensor(&[n, hm], &c)?,
            ];
            let outputs = plan.run(inputs).map_err(|e| ModelError::tract("running magnetic.onnx", e))?;
            let h_out = output(&outputs, 0, n * hm)?;
            let c_out = output(&outputs, 1, n * hm)?;
            for (k, (state, input)) in chunk.iter_mut().enumerate() {
                state.mag_h.copy_from_slice(&h_out[k * hm..(k + 1) * hm]);
                state.mag_c.copy_from_slice(&c_out[k * hm..(k + 1) * hm]);
                if let (true, Some(p)) = (input.valid, input.camera_position_m) {
                    state.anchor = [p[0], p[1], p[2], 1.0];
                }
            }
            start += n;
        }
        Ok(())
    }

    /// One core step for every session of the batch: the new pose goes to `state.pose` (and
    /// the core state is updated; the anchor's fresh flag is cleared). Everything is checked before anything runs: on an error
    /// (naming the batch index) no state has changed.
    pub fn step_core(&self, batch: &mut [(&mut State, Flow<'_>)]) -> Result<()> {
        let c = self.config().clone();
        let fusion = c.variant == Variant::Fusion;
        let (hm, hc) = (c.magnetic_state_len(), c.core_hidden);
        for (i, (state, flow)) in batch.iter().enumerate() {
            flow.check(i, &c)?;
            self.check_state(i, state)?;
        }
        let mut start = 0;
        while start < batch.len() {
            let (n, plan) = self.inner.core.pick(batch.len() - start).ok_or_else(no_plan)?;
            let n = *n;
            let chunk = &mut batch[start..start + n];
            let mut flow = Vec::with_capacity(n * c.flow_len());
            let mut pose = Vec::with_capacity(n * POSE_LEN);
            let mut mag_h = Vec::with_capacity(n * hm);
            let mut anchor = Vec::with_capacity(n * ANCHOR_LEN);
            let mut h = Vec::with_capacity(n * hc);
            let mut cc = Vec::with_capacity(n * hc);
            for (state, f) in chunk.iter() {
                f.write_planar(&mut flow);
                pose.extend_from_slice(&state.pose);
                mag_h.extend_from_slice(&state.mag_h);
                anchor.extend_from_slice(&state.anchor);
                h.extend_from_slice(&state.core_h);
                cc.extend_from_slice(&state.core_c);
            }
            let mut inputs =
                tvec![tensor(&[n, 2, c.flow_height, c.flow_width], &flow)?, tensor(&[n, POSE_LEN], &pose)?,];
            if fusion {
                inputs.push(tensor(&[n, hm], &mag_h)?);
                inputs.push(tensor(&[n, ANCHOR_LEN], &anchor)?);
            }
            inputs.push(tensor(&[n, hc], &h)?);
            inputs.push(tensor(&[n, hc], &cc)?);
            let outputs = plan.run(inputs).map_err(|e| ModelError::tract("running fusion.onnx", e))?;
            let pose_out = output(&outputs, 0, n * POSE_LEN)?;
            let h_out = output(&outputs, 1, n * hc)?;
            let c_out = output(&outputs, 2, n * hc)?;
            for (k, (state, _)) in chunk.iter_mut().enumerate() {
                state.pose.copy_from_slice(&pose_out[k * POSE_LEN..(k + 1) * POSE_LEN]);
                state.core_h.copy_from_slice(&h_out[k * hc..(k + 1) * hc]);
                state.core_c.copy_from_slice(&c_out[k * hc..(k + 1) * hc]);
                state.anchor[3] = 0.0;
            }
            start += n;
        }
        Ok(())
    }

    fn check_state(&self, session: usize, state: &State) -> Result<(), InputError> {
        let c = self.config();
        let hm = c.magnetic_state_len();
        let sizes = [
            ("mag_h", state.mag_h.len(), hm),
            ("mag_c", state.mag_c.len(), hm),
            ("core_h", state.core_h.len(), c.core_hidden),
            ("core_c", state.core_c.len(), c.core_hidden),
        ];
        for (what, got, expected) in sizes {
            if got != expected {
                return Err(InputError::StateSize { session, what, got, expected });
            }
        }
        if let Some(i) = state.pose.iter().position(|v| !v.is_finite()) {
            return Err(InputError::NonFinite { session, what: "pose", index: i, value: f64::from(state.pose[i]) });
        }
        let parts: [(&'static str, &[f32]); 5] = [
            ("mag_h", &state.mag_h),
            ("mag_c", &state.mag_c),
            ("core_h", &state.core_h),
            ("core_c", &state.core_c),
            ("anchor", &state.anchor),
        ];
        for (what, values) in parts {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(InputError::NonFinite { session, what, index: i, value: f64::from(values[i]) });
            }
        }
        Ok(())
    }
}

fn checked_pose(session: usize, pose: &[f32; POSE_LEN]) -> Result<[f32; POSE_LEN], InputError> {
    if let Some(i) = pose.iter().position(|v| !v.is_finite()) {
        return Err(InputError::NonFinite { session, what: "pose", index: i, value: f64::from(pose[i]) });
    }
    let norm = pose[3..7].iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>().sqrt();
    if norm < 1e-6 {
        return Err(InputError::BadQuaternion { session, norm });
    }
    let mut out = *pose;
    for v in &mut out[3..7] {
        *v = (f64::from(*v) / norm) as f32;
    }
    Ok(out)
}

fn plan_sizes(options: &RuntimeOptions) -> Result<Vec<usize>> {
    let mut sizes = options.batch_sizes.clone();
    sizes.push(1);
    sizes.sort_unstable();
    sizes.dedup();
    if let Some(&bad) = sizes.iter().find(|&&n| n == 0 || n > MAX_BATCH_SIZE) {
        return Err(ModelError::InvalidConfig(format!("batch size {bad} is outside [1, {MAX_BATCH_SIZE}]")));
    }
    Ok(sizes)
}

fn no_plan() -> ModelError {
    ModelError::Tract { context: "planning".into(), message: "no plan for batch size 1".into() }
}

fn tensor(shape: &[usize], data: &[f32]) -> Result<TValue> {
    Tensor::from_shape(shape, data).map(|t| t.into_tvalue()).map_err(|e| ModelError::tract("building an input", e))
}

fn output(outputs: &TVec<TValue>, index: usize, len: usize) -> Result<&[f32]> {
    let t =
        outputs.get(index).ok_or_else(|| ModelError::tract("reading outputs", format!("output {index} missing")))?;
    let slice =
        t.try_as_plain_ram().and_then(|v| v.as_slice::<f32>()).map_err(|e| ModelError::tract("reading outputs", e))?;
    if slice.len() != len {
        return Err(ModelError::tract(
            "reading outputs",
            format!("output {index} has {} values, expected {len}", slice.len()),
        ));
    }
    Ok(slice)
}
