//! The ideal magnetic world is today's simulator, bit for bit; the clinical world differs and
//! is deterministic per seed.
#![allow(clippy::unwrap_used)]

use capsule_sim::{MagneticWorld, Session, SessionSpec};

fn spec(seed: u64) -> SessionSpec {
    SessionSpec { stomach: 1, camera: 2, trajectory: 5, seconds: 3.0, seed, frame_rate_hz: None, hall_rate_hz: 100.0 }
}

/// FNV-1a over the bits of every reading, current and truth of the session's Hall samples.
fn fingerprint(session: &Session) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |x: f64| {
        for b in x.to_bits().to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for j in 0..session.hall_count() {
        let s = session.hall(j);
        eat(s.timestamp_ns as f64);
        s.reading.values.iter().copied().for_each(&mut eat);
        s.reading.currents_a.iter().copied().for_each(&mut eat);
        s.reading.magnet_position_m.iter().copied().for_each(&mut eat);
        s.camera_pose.translation.vector.iter().copied().for_each(&mut eat);
    }
    h
}

/// Recorded with the simulator at main 57312d3, before the clinical world existed.
const IDEAL_SEED_42: u64 = 0x4a8b_71ca_f981_4c32;

#[test]
fn ideal_world_readings_are_unchanged() {
    let session = Session::new(spec(42)).unwrap();
    let print = fingerprint(&session);
    println!("ideal fingerprint {print:#018x}");
    assert_eq!(print, IDEAL_SEED_42);
}

#[test]
fn explicit_ideal_world_is_the_default() {
    let session = Session::with_magnetics(spec(42), MagneticWorld::Ideal).unwrap();
    assert_eq!(fingerprint(&session), IDEAL_SEED_42);
    assert_eq!(session.magnetic_world().name(), "ideal");
}

#[test]
fn clinical_world_differs_is_deterministic_and_keeps_the_nominal_layout() {
    let ideal = Session::new(spec(42)).unwrap();
    let a = Session::with_magnetics(spec(42), MagneticWorld::clinical()).unwrap();
    let b = Session::with_magnetics(spec(42), MagneticWorld::clinical()).unwrap();
    let c = Session::with_magnetics(spec(43), MagneticWorld::clinical()).unwrap();
    assert_eq!(fingerprint(&a), fingerprint(&b));
    assert_ne!(fingerprint(&a), fingerprint(&c));
    assert_ne!(fingerprint(&a), IDEAL_SEED_42);
    // What the solver is given is the nominal rig.
    assert_eq!(a.rig().array, ideal.rig().array);
    assert_eq!(a.rig().coils, ideal.rig().coils);
    assert_eq!(a.rig().background_t, ideal.rig().background_t);
    // Timestamps and truth stay on the camera's clock.
    for j in [0, 17, 250] {
        let (hi, hc) = (ideal.hall(j), a.hall(j));
        assert_eq!(hi.timestamp_ns, hc.timestamp_ns);
        assert_eq!(hi.camera_pose, hc.camera_pose);
        // Calibration residuals of a few uT and 1 %: close to the ideal readings, not equal.
        let diff = hi.reading.values.iter().zip(&hc.reading.values).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(diff > 1e-7 && diff < 5e-4, "largest difference {diff} T");
    }
}
