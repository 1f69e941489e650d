//! Whole-session properties: determinism, plausible images, trajectories inside the cavity,
//! option validation, and the simulator's magnetic field against magpylib.
#![allow(clippy::unwrap_used)]

use capsule_geometry::Pose;
use capsule_magnetics::{Sensor, SensorArray};
use capsule_sim::{MagnetSpec, MagneticRig, STOMACHS, Session, SessionSpec, SimEvent};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

fn spec(seconds: f64) -> SessionSpec {
    SessionSpec { stomach: 1, camera: 2, trajectory: 4, seconds, seed: 42, ..SessionSpec::default() }
}

#[test]
fn same_seed_same_bytes_and_events_in_order() {
    let run = || {
        let s = Session::new(spec(0.2)).unwrap();
        s.events(2).map(|e| e.unwrap()).collect::<Vec<_>>()
    };
    let (a, b) = (run(), run());
    assert_eq!(a.len(), 6 + 20);
    let mut last = 0;
    for (x, y) in a.iter().zip(&b) {
        assert!(x.timestamp_ns() >= last);
        last = x.timestamp_ns();
        match (x, y) {
            (SimEvent::Frame(f), SimEvent::Frame(g)) => assert_eq!(f.jpeg, g.jpeg),
            (SimEvent::Hall(h), SimEvent::Hall(k)) => assert_eq!(h.reading, k.reading),
            _ => panic!("event kinds differ"),
        }
    }
    // A different seed gives a different session.
    let other = Session::new(SessionSpec { seed: 43, ..spec(0.2) }).unwrap();
    assert_ne!(other.frame(0).unwrap().jpeg, Session::new(spec(0.2)).unwrap().frame(0).unwrap().jpeg);
}

#[test]
fn frames_do_not_depend_on_the_thread_count() {
    let s = Session::new(spec(0.3)).unwrap();
    let frames = |threads: usize| {
        s.events(threads)
            .map(|e| e.unwrap())
            .filter_map(|e| match e {
                SimEvent::Frame(f) => Some((f.index, f.jpeg)),
                SimEvent::Hall(_) => None,
            })
            .collect::<Vec<_>>()
    };
    let one = frames(1);
    assert_eq!(one.len(), 9);
    assert!(one.iter().enumerate().all(|(k, (index, _))| *index == k as u64));
    assert_eq!(one, frames(2));
    assert_eq!(one, frames(3));
    // Stopping early leaves no render thread behind waiting.
    assert_eq!(s.events(2).take(5).count(), 5);
}

#[test]
fn frames_are_lit_textured_and_decodable() {
    for (stomach, camera) in [(0, 0), (2, 1), (4, 3)] {
        let s = Session::new(SessionSpec { stomach, camera, seconds: 1.0, ..SessionSpec::default() }).unwrap();
        let frame = s.frame(3).unwrap();
        let img = image::load_from_memory(&frame.jpeg).unwrap().to_luma8();
        assert_eq!((img.width(), img.height()), (640, 480));
        let px: Vec<f64> = img.pixels().map(|p| f64::from(p.0[0])).collect();
        let mean = px.iter().sum::<f64>() / px.len() as f64;
        let std = (px.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / px.len() as f64).sqrt();
        assert!((30.0..220.0).contains(&mean), "stomach {stomach} camera {camera}: mean {mean}");
        assert!(std > 8.0, "stomach {stomach} camera {camera}: too flat, std {std}");
        // Local texture: neighbouring pixels differ, so optical flow has something to track.
        let w = 640;
        let grad = (1..479)
            .flat_map(|y| (1..639).map(move |x| (y, x)))
            .map(|(y, x)| (px[y * w + x + 1] - px[y * w + x - 1]).abs())
            .sum::<f64>()
            / (478.0 * 638.0);
        assert!(grad > 1.5, "stomach {stomach} camera {camera}: mean gradient {grad}");
    }
}

#[test]
fn every_trajectory_stays_inside_every_stomach() {
    for stomach in 0..STOMACHS.len() as u32 {
        for trajectory in 1..=6 {
            let s =
                Session::new(SessionSpec { stomach, trajectory, seconds: 120.0, seed: 7, ..SessionSpec::default() })
                    .unwrap();
            let mut min_clearance = f64::INFINITY;
            for k in 0..1200 {
                let p = s.camera_pose_at(k * 100_000_000).translation.vector - s.stomach().centre();
                min_clearance = min_clearance.min(s.stomach().clearance(&p));
            }
            assert!(min_clearance > 0.01, "stomach {stomach} trajectory {trajectory}: {min_clearance} m from the wall");
        }
    }
}

#[test]
fn calibration_table_coils_add_their_field() {
    use capsule_magnetics::{Coil, CoilField};
    let mut rig = MagneticRig::default_with_seed(3);
    rig.noise_t = 0.0;
    rig.lsb_t = 0.0;
    let camera = Pose::from_parts(Translation3::new(0.0, 0.0, 0.06), UnitQuaternion::identity());
    let before = rig.sample(0.0, &camera, 0).values;
    let n = rig.array.channel_count();
    let table: Vec<f64> = (0..n).map(|c| c as f64 * 1e-7).collect();
    rig.coils.push(Coil { position: Vector3::zeros(), axis: Vector3::z(), field: CoilField::Table(table.clone()) });
    rig.currents.push(capsule_sim::magnetic::CurrentWave {
        amplitude_a: 0.0,
        frequency_hz: 1.0,
        phase: 0.0,
        bias_a: 2.0,
    });
    rig.validate().unwrap();
    let after = rig.sample(0.0, &camera, 0).values;
    for c in 0..n {
        assert!((after[c] - before[c] - 2.0 * table[c]).abs() < 1e-15);
    }
    rig.coils.last_mut().unwrap().field = CoilField::Table(vec![0.0; 3]);
    assert!(rig.validate().unwrap_err().to_string().contains("calibration table has 3 values for 64 channels"));
    rig.array = SensorArray::new(vec![Sensor::triaxial(Vector3::zeros(), UnitQuaternion::identity())]).unwrap();
    rig.coils.clear();
    rig.currents.clear();
    assert!(rig.validate().is_ok());
}

#[test]
fn bad_options_are_refused_by_name() {
    let err = |s: SessionSpec| Session::new(s).unwrap_err().to_string();
    assert_eq!(err(SessionSpec { stomach: 9, ..spec(1.0) }), "--stomach 9: unknown stomach, choose 0-4");
    assert_eq!(err(SessionSpec { camera: 4, ..spec(1.0) }), "--camera 4: unknown camera, choose 0-3");
    assert_eq!(err(SessionSpec { trajectory: 0, ..spec(1.0) }), "--trajectory 0: unknown trajectory level, choose 1-6");
    assert!(err(spec(0.0)).starts_with("--seconds "));
    assert!(err(SessionSpec { hall_rate_hz: -5.0, ..spec(1.0) }).starts_with("--hall-rate "));
    assert!(err(SessionSpec { frame_rate_hz: Some(f64::NAN), ..spec(1.0) }).starts_with("--fps "));
    // Decimal durations count every sample: 2.3 s at 100 Hz is 230 samples, 69 frames at 30 fps.
    let s = Session::new(SessionSpec { seconds: 2.3, ..spec(1.0) }).unwrap();
    assert_eq!((s.hall_count(), s.frame_count()), (230, 69));
}

/// The simulator's magnet field (through the whole rig: hand-eye, moment from the magnet's size,
/// sensor channels) agrees with magpylib to 1e-9 relative.
#[test]
fn rig_field_matches_magpylib() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/golden/dipole/magpylib_dipole.json");
    let golden: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let v3 = |v: &Value| Vector3::new(v[0].as_f64().unwrap(), v[1].as_f64().unwrap(), v[2].as_f64().unwrap());
    let mut worst = 0.0f64;
    for case in golden["cases"].as_array().unwrap() {
        let moment = v3(&case["moment_Am2"]);
        let sensors: Vec<Sensor> = case["sensor_positions_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| Sensor::triaxial(v3(p), UnitQuaternion::identity()))
            .collect();
        let mut rig = MagneticRig::default_with_seed(0);
        rig.array = SensorArray::new(sensors).unwrap();
        rig.coils.clear();
        rig.currents.clear();
        rig.background_t = Vector3::zeros();
        rig.noise_t = 0.0;
        rig.lsb_t = 0.0;
        rig.camera_from_magnet = Pose::identity();
        // A magnet whose moment has the golden magnitude: pick the remanence.
        let shape = MagnetSpec { remanence_t: 1.0, ..MagnetSpec::DEFAULT };
        rig.magnet = MagnetSpec { remanence_t: moment.norm() / shape.moment_am2(), ..shape };
        let rotation = UnitQuaternion::rotation_between(&Vector3::z(), &moment).unwrap();
        let camera = Pose::from_parts(Translation3::from(v3(&case["dipole_position_m"])), rotation);
        rig.validate().unwrap();
        let reading = rig.sample(0.0, &camera, 0);
        for (k, b) in case["B_tesla"].as_array().unwrap().iter().enumerate() {
            let want = v3(b);
            let got = Vector3::new(reading.values[3 * k], reading.values[3 * k + 1], reading.values[3 * k + 2]);
            worst = worst.max((got - want).norm() / want.norm());
        }
    }
    assert!(worst < 1e-9, "worst relative difference {worst}");
}
