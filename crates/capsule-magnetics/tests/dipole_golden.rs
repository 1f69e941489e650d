//! The point-dipole field against magpylib 6.3 (`magpylib.misc.Dipole`), and its analytic
//! Jacobian against numerical differentiation.
#![allow(clippy::unwrap_used)]

use capsule_magnetics::dipole::{
    chart_centred_on, dipole_field, dipole_field_and_jacobian, dipole_field_and_pose_jacobian,
};
use nalgebra::{Unit, Vector3};
use proptest::prelude::*;

const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/golden/dipole/magpylib_dipole.json");

fn v3(v: &serde_json::Value) -> Vector3<f64> {
    let a = v.as_array().unwrap();
    Vector3::new(a[0].as_f64().unwrap(), a[1].as_f64().unwrap(), a[2].as_f64().unwrap())
}

#[test]
fn matches_magpylib_to_1e9_relative() {
    let text =
        std::fs::read_to_string(GOLDEN).unwrap_or_else(|e| panic!("cannot read {GOLDEN}: {e} (see its README.md)"));
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let cases = json["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 40);
    let mut worst: f64 = 0.0;
    let mut checked = 0;
    for case in cases {
        let m = v3(&case["moment_Am2"]);
        let p = v3(&case["dipole_position_m"]);
        let sensors = case["sensor_positions_m"].as_array().unwrap();
        let expected = case["B_tesla"].as_array().unwrap();
        assert_eq!(sensors.len(), expected.len());
        for (s, b) in sensors.iter().zip(expected) {
            let (s, b) = (v3(s), v3(b));
            let got = dipole_field(&p, &m, &s);
            let rel = (got - b).norm() / b.norm();
            worst = worst.max(rel);
            assert!(rel <= 1e-9, "relative error {rel} at {s:?}");
            let jac = dipole_field_and_jacobian(&p, &m, &s);
            assert!((jac.field - b).norm() <= 1e-9 * b.norm());
            checked += 1;
        }
    }
    println!("{checked} field values, worst relative error {worst:.2e}");
}

fn central_difference<F: Fn(f64) -> Vector3<f64>>(f: F, x: f64, h: f64) -> Vector3<f64> {
    (f(x + h) - f(x - h)) / (2.0 * h)
}

proptest! {
    #[test]
    fn pose_jacobian_matches_numerical_differentiation(
        px in -0.05f64..0.05, py in -0.05f64..0.05, pz in 0.02f64..0.1,
        ax in -1.0f64..1.0, ay in -1.0f64..1.0, az in -1.0f64..1.0,
        theta in 0.3f64..2.8, phi in -3.0f64..3.0, strength in 0.01f64..1.0,
        sx in -0.07f64..0.07, sy in -0.07f64..0.07,
    ) {
        let axis = Vector3::new(ax, ay, az);
        prop_assume!(axis.norm() > 0.1);
        let chart = chart_centred_on(&Unit::new_normalize(axis));
        let point = Vector3::new(sx, sy, 0.0);
        let position = Vector3::new(px, py, pz);
        let (b, jac) = dipole_field_and_pose_jacobian(&point, &position, &chart, theta, phi, strength);
        let eval = |q: [f64; 6]| {
            dipole_field_and_pose_jacobian(&point, &Vector3::new(q[0], q[1], q[2]), &chart, q[3], q[4], q[5]).0
        };
        let base = [px, py, pz, theta, phi, strength];
        let steps = [1e-7, 1e-7, 1e-7, 1e-6, 1e-6, 1e-6];
        let scale = jac.norm();
        for j in 0..6 {
            let numeric = central_difference(|x| { let mut q = base; q[j] = x; eval(q) }, base[j], steps[j]);
            let err = (numeric - jac.column(j)).norm();
            prop_assert!(err <= 1e-6 * scale, "column {} error {} (scale {})", j, err, scale);
        }
        prop_assert!((eval(base) - b).norm() <= 1e-15 * b.norm().max(1e-30));
    }
}
