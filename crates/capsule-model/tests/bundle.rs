//! Bundles on disk: round trip, verification, registry, and refused inputs.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use capsule_model::{
    Bundle, BundleMeta, ExportCheck, Flow, InputError, MagneticInput, Manifest, Metrics, Model, ModelError, NetConfig,
    Normalization, Registry, RuntimeOptions, Tensor, TrainingInfo, Variant, Weights, write_bundle,
};

fn small_config(variant: Variant) -> NetConfig {
    NetConfig {
        flow_width: 16,
        flow_height: 12,
        conv_channels: vec![4, 8],
        feature: 16,
        magnetic_hidden: 8,
        core_hidden: 16,
        ..NetConfig::default_for(variant)
    }
}

fn weights(variant: Variant, seed: u64) -> Weights {
    Weights::random(small_config(variant), Normalization::default(), seed).unwrap()
}

/// A fresh, empty directory under the target's temporary directory.
fn temp_dir(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("capsule-model-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn meta(created_unix_ns: u64) -> BundleMeta {
    let mut training =
        TrainingInfo { dataset: "sim-v1".into(), command: "capsule train ...".into(), ..Default::default() };
    training.hyperparameters.insert("lr".into(), serde_json::json!(1e-3));
    training.extra.insert("note".into(), serde_json::json!("test"));
    BundleMeta {
        beta: 0.7,
        training,
        metrics: Metrics { validation_loss: Some(0.5), ..Default::default() },
        export_check: Some(ExportCheck { max_abs_diff: 1e-6, inputs: 20, reference: "test".into() }),
        created_unix_ns: Some(created_unix_ns),
    }
}

/// 2026-12-12T12:00:00Z.
const DEC_12: u64 = 1_797_076_800_000_000_000;

fn step_once(model: &Model) -> State7 {
    let c = model.config().clone();
    let mut s = model.new_state([0.01, 0.02, 0.08, 1.0, 0.0, 0.0, 0.0]).unwrap();
    if model.variant() == Variant::Fusion {
        let m = MagneticInput {
            position_m: [0.012, 0.02, 0.081],
            axis: [0.0, 0.0, 1.0],
            valid: true,
            dt_s: 0.01,
            camera_position_m: Some([0.012, 0.02, 0.093]),
        };
        model.step_magnetic(&mut [(&mut s, m)]).unwrap();
    }
    let flow: Vec<u16> = (0..c.flow_len()).map(|i| (500 + i % 30) as u16).collect();
    model.step_core(&mut [(&mut s, Flow::PlanarU16(&flow))]).unwrap();
    s.pose
}

type State7 = [f32; 7];

#[test]
fn bundle_round_trip() {
    let registry = temp_dir("roundtrip");
    for variant in [Variant::Fusion, Variant::Dvo] {
        let w = weights(variant, 1);
        let info = write_bundle(&registry, &w, meta(DEC_12)).unwrap();
        assert!(info.version.starts_with(&format!("{variant}-20261212-")), "{}", info.version);
        assert_eq!(info.dir, registry.join(&info.version));
        let bundle = Bundle::open(&info.dir).unwrap();
        assert_eq!(bundle.manifest, info.manifest);
        assert_eq!(bundle.manifest.training.extra["note"], serde_json::json!("test"));
        assert_eq!(bundle.magnetic_onnx.is_some(), variant == Variant::Fusion);
        let model = Model::load(&info.dir).unwrap();
        assert_eq!(model.version(), info.version);
        assert_eq!(model.variant(), variant);
        // An in-memory model is dated today (it has no creation time to keep): the same
        // variant and graph hash, whatever the day the test runs.
        let in_memory = Model::from_weights(&w, &RuntimeOptions::default()).unwrap();
        let kind_and_hash = |v: &str| (v.split('-').next().map(str::to_owned), v.rsplit('-').next().map(str::to_owned));
        assert_eq!(kind_and_hash(in_memory.version()), kind_and_hash(&info.version));
        assert_eq!(step_once(&model), step_once(&in_memory));
        // Same weights, same day: the same version, refused.
        match write_bundle(&registry, &w, meta(DEC_12 + 1000)) {
            Err(ModelError::BundleExists { version, .. }) => assert_eq!(version, info.version),
            other => panic!("expected BundleExists, got {other:?}"),
        }
    }
    // Different magnetic weights alone change the version (fusion.onnx records magnetic.onnx's hash).
    let mut w = weights(Variant::Fusion, 1);
    w.magnetic.as_mut().unwrap().bias.data[0] += 0.5;
    let other = write_bundle(&registry, &w, meta(DEC_12)).unwrap();
    assert!(Registry::open(&registry).unwrap().get(&other.version).is_some());
    // No temporary directory is left behind.
    let hidden = std::fs::read_dir(&registry)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with('.'))
        .count();
    assert_eq!(hidden, 0);
}

fn flip_byte(path: &Path, at: usize) {
    let mut bytes = std::fs::read(path).unwrap();
    let i = at.min(bytes.len() - 1);
    bytes[i] ^= 0x01;
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn tampered_graph_is_refused() {
    let registry = temp_dir("tamper");
    let info = write_bundle(&registry, &weights(Variant::Fusion, 2), meta(DEC_12)).unwrap();
    for file in ["fusion.onnx", "magnetic.onnx"] {
        let path = info.dir.join(file);
        let original = std::fs::read(&path).unwrap();
        flip_byte(&path, original.len() / 2);
        match Bundle::open(&info.dir) {
            Err(ModelError::Checksum { file: f, .. }) => assert_eq!(f, path),
            other => panic!("expected a checksum error for {file}, got {other:?}"),
        }
        let err = Model::load(&info.dir).unwrap_err().to_string();
        assert!(err.contains(file) && err.contains("sha256"), "{err}");
        // A truncated file is refused by its size.
        std::fs::write(&path, &original[..original.len() - 1]).unwrap();
        let err = Bundle::open(&info.dir).unwrap_err().to_string();
        assert!(err.contains(file) && err.contains("bytes"), "{err}");
        std::fs::write(&path, &original).unwrap();
        Bundle::open(&info.dir).unwrap();
    }
}

fn rewrite_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

#[test]
fn manifest_whose_shapes_disagree_is_refused() {
    let registry = temp_dir("shapes");
    let info = write_bundle(&registry, &weights(Variant::Fusion, 3), meta(DEC_12)).unwrap();
    let original = std::fs::read(info.dir.join("manifest.json")).unwrap();

    // The config says 20 core units, the declared graphs still say 16.
    rewrite_manifest(&info.dir, |v| v["config"]["core_hidden"] = serde_json::json!(20));
    let err = Bundle::open(&info.dir).unwrap_err().to_string();
    assert!(
        err.contains("manifest.json") && err.contains("core_h") && err.contains("[N, 16]") && err.contains("[N, 20]"),
        "{err}"
    );

    // Config and declared graphs agree with each other (20 units) but not with fusion.onnx.
    std::fs::write(info.dir.join("manifest.json"), &original).unwrap();
    let mut manifest = Manifest::read(&info.dir).unwrap();
    manifest.config.core_hidden = 20;
    manifest.graphs.insert("fusion.onnx".into(), capsule_model::onnx::fusion_io(&manifest.config));
    std::fs::write(info.dir.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
    let err = Bundle::open(&info.dir).unwrap_err().to_string();
    assert!(err.contains("fusion.onnx") && err.contains("core_h") && err.contains("[N, 16]"), "{err}");

    // A different flow size in the config.
    std::fs::write(info.dir.join("manifest.json"), &original).unwrap();
    rewrite_manifest(&info.dir, |v| v["config"]["flow_width"] = serde_json::json!(32));
    let err = Bundle::open(&info.dir).unwrap_err().to_string();
    assert!(err.contains("flow"), "{err}");

    // A version that does not match the hash.
    std::fs::write(info.dir.join("manifest.json"), &original).unwrap();
    rewrite_manifest(&info.dir, |v| v["version"] = serde_json::json!("fusion-20261212-00000000"));
    let err = Bundle::open(&info.dir).unwrap_err().to_string();
    assert!(err.contains("version"), "{err}");

    // A DVO manifest over fusion graphs.
    std::fs::write(info.dir.join("manifest.json"), &original).unwrap();
    rewrite_manifest(&info.dir, |v| v["variant"] = serde_json::json!("dvo"));
    assert!(Bundle::open(&info.dir).is_err());

    // Not JSON at all.
    std::fs::write(info.dir.join("manifest.json"), b"{ not json").unwrap();
    assert!(matches!(Bundle::open(&info.dir), Err(ModelError::Json { .. })));

    std::fs::write(info.dir.join("manifest.json"), &original).unwrap();
    Bundle::open(&info.dir).unwrap();
}

#[test]
fn registry_with_a_broken_bundle_serves_the_good_ones() {
    let registry = temp_dir("registry");
    let old = write_bundle(&registry, &weights(Variant::Fusion, 4), meta(DEC_12 - 86_400_000_000_000)).unwrap();
    let new = write_bundle(&registry, &weights(Variant::Fusion, 5), meta(DEC_12)).unwrap();
    let dvo = write_bundle(&registry, &weights(Variant::Dvo, 6), meta(DEC_12)).unwrap();
    let broken = write_bundle(&registry, &weights(Variant::Fusion, 7), meta(DEC_12 + 1)).unwrap();
    flip_byte(&broken.dir.join("fusion.onnx"), 100);
    std::fs::create_dir_all(registry.join("not-a-bundle")).unwrap();
    std::fs::create_dir_all(registry.join(".tmp-interrupted")).unwrap();
    std::fs::write(registry.join("README.md"), "models").unwrap();

    let reg = Registry::open(&registry).unwrap();
    let versions: Vec<&str> = reg.bundles().iter().map(|b| b.version()).collect();
    assert_eq!(versions.len(), 3, "{versions:?}");
    assert_eq!(reg.invalid().len(), 2, "{:?}", reg.invalid());
    assert!(reg.invalid().iter().any(|i| i.dir == broken.dir && matches!(i.error, ModelError::Checksum { .. })));
    assert_eq!(reg.newest(Variant::Fusion).unwrap().version(), new.version);
    assert_eq!(reg.newest(Variant::Dvo).unwrap().version(), dvo.version);
    assert_eq!(reg.get(&old.version).unwrap().dir, old.dir);
    assert!(reg.get(&broken.version).is_none());
    let model = reg.load(&new.version, &RuntimeOptions::default()).unwrap();
    assert_eq!(model.version(), new.version);
    assert!(matches!(reg.load(&broken.version, &RuntimeOptions::default()), Err(ModelError::UnknownVersion(_))));
    assert!(Registry::open(&registry.join("missing")).is_err());
}

#[test]
fn validate_names_the_bad_tensor() {
    let mut w = weights(Variant::Fusion, 8);
    w.core.w_hh = Tensor::zeros(&[4 * 16, 15]);
    let err = w.validate().unwrap_err().to_string();
    assert!(err.contains("core.w_hh") && err.contains("[64, 16]"), "{err}");

    let mut w = weights(Variant::Fusion, 8);
    w.feature.bias.data[3] = f32::NAN;
    let err = w.validate().unwrap_err().to_string();
    assert!(err.contains("feature.bias") && err.contains("NaN"), "{err}");

    let mut w = weights(Variant::Fusion, 8);
    w.convs[1].weight.data.pop();
    assert!(w.validate().unwrap_err().to_string().contains("convs[1].weight"));

    let mut w = weights(Variant::Dvo, 8);
    w.magnetic = weights(Variant::Fusion, 8).magnetic;
    assert!(w.validate().unwrap_err().to_string().contains("magnetic"));

    let mut c = small_config(Variant::Fusion);
    c.bins = 1;
    assert!(matches!(Weights::random(c, Normalization::default(), 0), Err(ModelError::InvalidConfig(_))));
    let n = Normalization { pos_scale_m: 0.0, ..Normalization::default() };
    assert!(Weights::random(small_config(Variant::Dvo), n, 0).unwrap_err().to_string().contains("pos_scale_m"));
    // The writer validates too.
    let mut w = weights(Variant::Dvo, 8);
    w.head.bias.data[0] = f32::INFINITY;
    assert!(capsule_model::write_graphs(&w).is_err());
}

#[test]
fn random_weights_are_deterministic() {
    let a = weights(Variant::Fusion, 42);
    assert_eq!(a, weights(Variant::Fusion, 42));
    assert_ne!(a, weights(Variant::Fusion, 43));
    let h = a.config.magnetic_hidden;
    let m = a.magnetic.as_ref().unwrap();
    // Forget-gate biases start near 1.
    let f_mean: f32 = m.bias.data[h..2 * h].iter().sum::<f32>() / h as f32;
    assert!((f_mean - 1.0).abs() < 0.3, "{f_mean}");
    assert_eq!(capsule_model::write_graphs(&a).unwrap(), capsule_model::write_graphs(&a).unwrap());
}

#[test]
fn bad_inputs_are_refused_and_leave_state_unchanged() {
    let w = weights(Variant::Fusion, 9);
    let model = Model::from_weights(&w, &RuntimeOptions::default()).unwrap();
    let c = w.config.clone();
    let good: Vec<u16> = vec![512; c.flow_len()];
    let mut a = model.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).unwrap();
    let mut b = a.clone();
    let before = a.clone();

    let short = vec![512u16; c.flow_len() - 1];
    let err = model.step_core(&mut [(&mut a, Flow::PlanarU16(&good)), (&mut b, Flow::PlanarU16(&short))]).unwrap_err();
    assert!(matches!(err, ModelError::Input(InputError::FlowLength { session: 1, .. })), "{err}");
    assert_eq!(a, before);

    let mut high = good.clone();
    high[7] = 1024;
    let err = model.step_core(&mut [(&mut a, Flow::PlanarU16(&high))]).unwrap_err();
    assert!(matches!(err, ModelError::Input(InputError::FlowBin { index: 7, .. })), "{err}");

    let mut nan: Vec<f32> = good.iter().map(|&v| f32::from(v)).collect();
    nan[3] = f32::NAN;
    let err = model.step_core(&mut [(&mut a, Flow::PlanarF32(&nan))]).unwrap_err();
    assert!(matches!(err, ModelError::Input(InputError::NonFinite { what: "flow", index: 3, .. })), "{err}");
    nan[3] = 10.5;
    assert!(matches!(
        model.step_core(&mut [(&mut a, Flow::PlanarF32(&nan))]),
        Err(ModelError::Input(InputError::FlowBin { .. }))
    ));
    let wide = vec![2000u32; c.flow_len()];
    assert!(model.step_core(&mut [(&mut a, Flow::InterleavedU32(&wide))]).is_err());

    let m = MagneticInput {
        position_m: [f32::NAN, 0.0, 0.0],
        axis: [0.0, 0.0, 1.0],
        valid: true,
        dt_s: 0.01,
        camera_position_m: None,
    };
    let err = model.step_magnetic(&mut [(&mut a, m)]).unwrap_err();
    assert!(matches!(err, ModelError::Input(InputError::NonFinite { what: "magnetic.position_m", .. })), "{err}");
    // An invalid sample's values are ignored, so a NaN there is fine.
    model.step_magnetic(&mut [(&mut a, MagneticInput { valid: false, ..m })]).unwrap();
    let err = model.step_magnetic(&mut [(&mut b, MagneticInput::invalid(f32::NAN))]).unwrap_err();
    assert!(matches!(err, ModelError::Input(InputError::NonFinite { what: "magnetic.dt_s", .. })));
    assert_eq!(b, before);

    let mut wrong = before.clone();
    wrong.core_h.pop();
    let err = model.step_core(&mut [(&mut wrong, Flow::PlanarU16(&good))]).unwrap_err();
    assert!(matches!(err, ModelError::Input(InputError::StateSize { what: "core_h", .. })), "{err}");

    assert!(matches!(model.new_state([0.0; 7]), Err(ModelError::Input(InputError::BadQuaternion { .. }))));
    assert!(model.new_state([f32::INFINITY, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]).is_err());
    let s = model.new_state([0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]).unwrap();
    assert_eq!(s.pose[3], 1.0);

    let dvo = Model::from_weights(&weights(Variant::Dvo, 9), &RuntimeOptions::default()).unwrap();
    let mut d = dvo.new_state([0.0, 0.0, 0.08, 1.0, 0.0, 0.0, 0.0]).unwrap();
    assert!(matches!(
        dvo.step_magnetic(&mut [(&mut d, MagneticInput::invalid(0.0))]),
        Err(ModelError::Input(InputError::NoMagneticGraph { .. }))
    ));
    // An empty batch is a no-op.
    model.step_core(&mut []).unwrap();
    assert!(Model::from_weights(&w, &RuntimeOptions { batch_sizes: vec![0] }).is_err());
}

#[test]
fn model_is_shared_across_threads() {
    fn assert_send_sync<T: Send + Sync + Clone>() {}
    assert_send_sync::<Model>();
    let model = Model::from_weights(&weights(Variant::Dvo, 10), &RuntimeOptions::default()).unwrap();
    let expected = step_once(&model);
    let handles: Vec<_> = (0..4)
        .map(|_| {
            let m = model.clone();
            std::thread::spawn(move || step_once(&m))
        })
        .collect();
    for h in handles {
        assert_eq!(h.join().unwrap(), expected);
    }
}

#[test]
fn graphs_use_only_the_documented_operators_at_opset_17() {
    use prost::Message;
    // docs/model.md, "Opset 17; operators".
    let allowed = [
        "Conv",
        "Relu",
        "Flatten",
        "MatMul",
        "Add",
        "Sub",
        "Mul",
        "Div",
        "Sigmoid",
        "Tanh",
        "Sqrt",
        "Sin",
        "Cos",
        "Less",
        "Where",
        "Slice",
        "Concat",
        "ReduceSum",
    ];
    let graphs = capsule_model::write_graphs(&weights(Variant::Fusion, 11)).unwrap();
    for bytes in [graphs.fusion, graphs.magnetic.unwrap()] {
        let model = tract_onnx::pb::ModelProto::decode(bytes.as_slice()).unwrap();
        assert_eq!(model.opset_import.len(), 1);
        assert_eq!(model.opset_import[0].version, 17);
        assert!(model.opset_import[0].domain.is_empty());
        let graph = model.graph.unwrap();
        assert!(!graph.node.is_empty());
        for node in &graph.node {
            assert!(allowed.contains(&node.op_type.as_str()), "operator {} is not in the documented set", node.op_type);
            assert!(node.domain.is_empty());
        }
    }
}

#[test]
fn a_recorded_preprocessing_must_fit_the_network_input() {
    let registry = temp_dir("preprocess-record");
    let w = weights(Variant::Fusion, 3);
    let record = |width: u32, bins: u32| capsule_model::PreprocessRecord {
        keyframe_threshold_px: 8.0,
        output_width: width,
        output_height: 12,
        bins,
        vessel_sigmas_px: vec![4.0, 8.0],
        vessel_gain: 1.0,
        vessel_resolution: capsule_model::VesselResolutionRecord::Flow,
        flow_reduction: 4,
        decision_reduction: 4,
        farneback: capsule_model::FarnebackRecord {
            pyr_scale: 0.5,
            levels: 5,
            winsize: 13,
            iterations: 10,
            poly_n: 5,
            poly_sigma: 1.1,
            gaussian_window: false,
        },
    };
    let with = |r| {
        let mut m = meta(DEC_12);
        m.training.preprocess = Some(r);
        m
    };
    let e = write_bundle(&registry, &w, with(record(80, 1024))).unwrap_err().to_string();
    assert!(e.contains("training.preprocess gives 80x12 flow in 1024 bins, the network takes 16x12"), "{e}");
    let e = write_bundle(&registry, &w, with(record(16, 512))).unwrap_err().to_string();
    assert!(e.contains("in 512 bins"), "{e}");
    let info = write_bundle(&registry, &w, with(record(16, w.config.bins))).unwrap();
    let bundle = Bundle::open(&info.dir).unwrap();
    assert_eq!(bundle.manifest.training.preprocess, Some(record(16, w.config.bins)));
}
