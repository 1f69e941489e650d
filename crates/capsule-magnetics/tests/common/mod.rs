//! Loader for the `magnetic-real` recordings (xpy-zju/Dual-stage-magnetic-localization).
#![allow(clippy::unwrap_used, dead_code)]

pub mod scenario;

use capsule_magnetics::{Background, MagneticSetup, Sensor, SensorArray};
use nalgebra::{Unit, UnitQuaternion, Vector3};

pub const DATA_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/magnetic-real");

/// One time step: the patch's layout at that step, the readings, and the ground truth.
pub struct Step {
    pub setup: MagneticSetup,
    /// Raw readings (microtesla), 3 per sensor, sensor order.
    pub readings: Vec<f64>,
    pub true_position: Vector3<f64>,
    pub true_axis: Unit<Vector3<f64>>,
}

fn read(path: &str) -> String {
    std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("cannot read {path}: {e} (see tests/data/magnetic-real/README.md)"))
}

pub fn load(recording: usize) -> Vec<Step> {
    let table = read(&format!("{DATA_DIR}/data{recording}_table.csv"));
    let background = read(&format!("{DATA_DIR}/data{recording}_background.csv"));
    // 3 rows (x, y, z) x 16 columns, microtesla, sensor frame.
    let bg: Vec<Vec<f64>> = background
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split(',').map(|v| v.trim().parse().unwrap()).collect())
        .collect();
    assert_eq!(bg.len(), 3);
    let mut lines = table.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (ib, is, io, im, imo) = (col("Bx"), col("sensor_x"), col("sensor_ox"), col("m_x"), col("m_ox"));
    let id = col("id");
    let rows: Vec<Vec<f64>> = lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split(',').map(|v| v.trim().parse().unwrap()).collect())
        .collect();
    let v3 = |r: &[f64], i: usize| Vector3::new(r[i], r[i + 1], r[i + 2]);
    let mut steps = Vec::new();
    for group in rows.chunks(16) {
        assert_eq!(group.len(), 16);
        let mut sensors = Vec::new();
        let mut readings = Vec::new();
        let mut background = Vec::new();
        for r in group {
            let s = r[id] as usize - 1;
            sensors.push(
                Sensor::triaxial(v3(r, is) * 1e-3, UnitQuaternion::from_scaled_axis(v3(r, io))).with_gain([1e6; 3]),
            );
            readings.extend_from_slice(&r[ib..ib + 3]);
            background.extend((0..3).map(|k| bg[k][s] * 1e-6));
        }
        let first = &group[0];
        let array = SensorArray::new(sensors).unwrap();
        let setup = MagneticSetup::new(array, Background::PerChannel(background), &[]).unwrap();
        steps.push(Step {
            setup,
            readings,
            true_position: v3(first, im) * 1e-3,
            true_axis: Unit::new_normalize(UnitQuaternion::from_scaled_axis(v3(first, imo)) * Vector3::z()),
        });
    }
    steps
}

pub fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}
