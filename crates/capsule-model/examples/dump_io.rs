//! Writes random-weight bundles (fusion and DVO, default sizes) and the inputs and outputs of
//! chained steps (tract's outputs and the f64 reference's) as JSON, for
//! `check/onnxruntime_check.py` to replay in onnxruntime.
//!
//! ```sh
//! cargo run --release -p capsule-model --example dump_io -- /tmp/capsule-dump
//! ```

use std::path::PathBuf;

use capsule_model::reference::{self, ReferenceState};
use capsule_model::{
    BundleMeta, Flow, MagneticInput, Model, NetConfig, Normalization, SplitMix64, State, Variant, Weights, write_bundle,
};
use serde_json::{Value, json};

const SESSIONS: usize = 3;
const STEPS: usize = 6;

fn tensor(shape: &[usize], data: impl IntoIterator<Item = f64>) -> Value {
    json!({ "shape": shape, "data": data.into_iter().collect::<Vec<f64>>() })
}

fn f32s(v: &[f32]) -> impl Iterator<Item = f64> + '_ {
    v.iter().map(|&x| f64::from(x))
}

fn main() -> anyhow::Result<()> {
    let out = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "/tmp/capsule-dump".into()));
    if out.exists() {
        std::fs::remove_dir_all(&out)?;
    }
    let registry = out.join("registry");
    let mut bundles = Vec::new();
    for (variant, seed) in [(Variant::Fusion, 1u64), (Variant::Dvo, 2)] {
        let weights = Weights::random(NetConfig::default_for(variant), Normalization::default(), seed)?;
        let info = write_bundle(&registry, &weights, BundleMeta { beta: 1.0, ..Default::default() })?;
        let model = Model::load(&info.dir)?;
        let c = model.config().clone();
        let (hm, hc) = (c.magnetic_state_len(), c.core_hidden);
        let mut rng = SplitMix64(seed + 100);
        let mut states: Vec<State> = (0..SESSIONS)
            .map(|k| model.new_state([0.01 * k as f32, -0.005, 0.08, 0.96, 0.2, -0.1, 0.15]))
            .collect::<Result<_, _>>()?;
        let mut refs: Vec<ReferenceState> =
            states.iter().map(|s| ReferenceState::new(&weights, s.pose.map(f64::from))).collect();
        let mut cases = Vec::new();
        for _ in 0..STEPS {
            if variant == Variant::Fusion {
                let inputs: Vec<MagneticInput> = states
                    .iter()
                    .map(|s| MagneticInput {
                        position_m: [0, 1, 2].map(|i| s.pose[i] + ((rng.next_f64() - 0.5) * 0.01) as f32),
                        axis: [0.6, 0.0, 0.8],
                        valid: rng.next_f64() > 0.2,
                        dt_s: 0.01,
                        camera_position_m: Some([0, 1, 2].map(|i| s.pose[i] + ((rng.next_f64() - 0.5) * 0.004) as f32)),
                    })
                    .collect();
                let feeds = json!({
                    "magnetic": tensor(&[SESSIONS, 8], inputs.iter().flat_map(|m| m.to_values()).map(f64::from)),
                    "pose": tensor(&[SESSIONS, 7], states.iter().flat_map(|s| f32s(&s.pose))),
                    "mag_h": tensor(&[SESSIONS, hm], states.iter().flat_map(|s| f32s(&s.mag_h))),
                    "mag_c": tensor(&[SESSIONS, hm], states.iter().flat_map(|s| f32s(&s.mag_c))),
                });
                let mut batch: Vec<_> = states.iter_mut().zip(inputs.iter().copied()).collect();
                model.step_magnetic(&mut batch)?;
                for (r, m) in refs.iter_mut().zip(&inputs) {
                    reference::magnetic_step(&weights, &m.to_values().map(f64::from), r)?;
                    if let (true, Some(p)) = (m.valid, m.camera_position_m) {
                        r.anchor = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2]), 1.0];
                    }
                }
                cases.push(json!({
                    "graph": "magnetic.onnx",
                    "inputs": feeds,
                    "tract": {
                        "mag_h_out": tensor(&[SESSIONS, hm], states.iter().flat_map(|s| f32s(&s.mag_h))),
                        "mag_c_out": tensor(&[SESSIONS, hm], states.iter().flat_map(|s| f32s(&s.mag_c))),
                    },
                    "reference": {
                        "mag_h_out": tensor(&[SESSIONS, hm], refs.iter().flat_map(|r| r.mag_h.clone())),
                        "mag_c_out": tensor(&[SESSIONS, hm], refs.iter().flat_map(|r| r.mag_c.clone())),
                    },
                }));
            }
            let flows: Vec<Vec<u16>> = (0..SESSIONS)
                .map(|_| (0..c.flow_len()).map(|_| (512.0 + (rng.next_f64() - 0.5) * 100.0).floor() as u16).collect())
                .collect();
            let mut feeds = serde_json::Map::new();
            feeds.insert(
                "flow".into(),
                tensor(&[SESSIONS, 2, c.flow_height, c.flow_width], flows.iter().flatten().map(|&b| f64::from(b))),
            );
            feeds.insert("pose".into(), tensor(&[SESSIONS, 7], states.iter().flat_map(|s| f32s(&s.pose))));
            if variant == Variant::Fusion {
                feeds.insert("mag_h".into(), tensor(&[SESSIONS, hm], states.iter().flat_map(|s| f32s(&s.mag_h))));
                feeds.insert("anchor".into(), tensor(&[SESSIONS, 4], states.iter().flat_map(|s| f32s(&s.anchor))));
            }
            feeds.insert("core_h".into(), tensor(&[SESSIONS, hc], states.iter().flat_map(|s| f32s(&s.core_h))));
            feeds.insert("core_c".into(), tensor(&[SESSIONS, hc], states.iter().flat_map(|s| f32s(&s.core_c))));
            let mut batch: Vec<_> = states.iter_mut().zip(&flows).map(|(s, f)| (s, Flow::PlanarU16(f))).collect();
            model.step_core(&mut batch)?;
            for (r, f) in refs.iter_mut().zip(&flows) {
                let bins: Vec<f64> = f.iter().map(|&b| f64::from(b)).collect();
                reference::core_step(&weights, &bins, r)?;
                r.anchor[3] = 0.0;
            }
            cases.push(json!({
                "graph": "fusion.onnx",
                "inputs": feeds,
                "tract": {
                    "pose_out": tensor(&[SESSIONS, 7], states.iter().flat_map(|s| f32s(&s.pose))),
                    "core_h_out": tensor(&[SESSIONS, hc], states.iter().flat_map(|s| f32s(&s.core_h))),
                    "core_c_out": tensor(&[SESSIONS, hc], states.iter().flat_map(|s| f32s(&s.core_c))),
                },
                "reference": {
                    "pose_out": tensor(&[SESSIONS, 7], refs.iter().flat_map(|r| r.pose)),
                    "core_h_out": tensor(&[SESSIONS, hc], refs.iter().flat_map(|r| r.core_h.clone())),
                    "core_c_out": tensor(&[SESSIONS, hc], refs.iter().flat_map(|r| r.core_c.clone())),
                },
            }));
        }
        println!("{}: {} cases in {}", info.version, cases.len(), info.dir.display());
        bundles.push(json!({ "version": info.version, "dir": info.dir, "cases": cases }));
    }
    std::fs::write(out.join("io.json"), serde_json::to_vec(&json!({ "bundles": bundles }))?)?;
    println!("wrote {}", out.join("io.json").display());
    Ok(())
}
