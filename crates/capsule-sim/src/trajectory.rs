//! Capsule trajectories at six complexity levels, as closed-form smooth functions of time, so
//! the exact pose is known at every frame and every magnetic sample time.
//!
//! A trajectory is `p(t) = centre + offset + sum_i a_i sin(2 pi f_i t + phase_i)` for position
//! and `q(t) = q_base * exp(sum_i b_i sin(2 pi g_i t + psi_i))` for orientation (the camera's
//! body-to-world rotation, camera +z = capsule forward). Amplitudes and frequencies grow with the
//! level; speeds stay within what magnetically actuated capsules do (up to ~25 mm/s and ~70 deg/s
//! at level 6), and positions within 0.6 of the cavity's semi-axes of its centre (a test checks
//! at least 1 cm of clearance from the wall for every stomach and level).

use capsule_geometry::{Pose, exp_so3};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::SimError;
use crate::noise::Rng;

/// What each level adds.
pub const LEVELS: [&str; 6] = [
    "1: slow straight translation, fixed orientation",
    "2: faster straight translation with gentle yaw",
    "3: planar curve with yaw",
    "4: 3-D curve with yaw and pitch",
    "5: 3-D curve with roll, pitch and yaw",
    "6: fast combined rotation and translation",
];

#[derive(Debug, Clone, Copy)]
struct Wave {
    amplitude: Vector3<f64>,
    frequency_hz: f64,
    phase: f64,
}

impl Wave {
    fn at(&self, t: f64) -> Vector3<f64> {
        self.amplitude * (std::f64::consts::TAU * self.frequency_hz * t + self.phase).sin()
    }
}

/// A capsule trajectory.
#[derive(Debug, Clone)]
pub struct Trajectory {
    level: u32,
    origin: Vector3<f64>,
    translation: Vec<Wave>,
    rotation: Vec<Wave>,
    base: UnitQuaternion<f64>,
}

impl Trajectory {
    /// A trajectory of `level` (1-6) inside a cavity centred at `centre` with semi-axes
    /// `semi_axes` (metres), randomized by `seed`.
    pub fn new(level: u32, centre: Vector3<f64>, semi_axes: Vector3<f64>, seed: u64) -> Result<Self, SimError> {
        if !(1..=6).contains(&level) {
            return Err(SimError::UnknownTrajectory { level });
        }
        let mut rng = Rng::new(seed ^ 0x7A_0000 ^ u64::from(level));
        let l = f64::from(level);
        // Peak translation amplitude per axis: a fraction of the semi-axes, shared among waves.
        let reach = semi_axes * (0.18 + 0.05 * l);
        let (n_trans, n_rot) = match level {
            1 => (1, 0),
            2 => (1, 1),
            3 => (2, 1),
            4 => (3, 2),
            5 => (3, 3),
            _ => (4, 3),
        };
        // Level 1-2 move along one random line; from 3 on, each wave has its own direction.
        let line = random_unit(&mut rng);
        let planar = level == 3;
        let mut translation = Vec::new();
        for i in 0..n_trans {
            let dir = if level <= 2 {
                line
            } else {
                let mut d = random_unit(&mut rng);
                if planar {
                    d.z = 0.0;
                    d = d.normalize();
                }
                d
            };
            let share = 1.0 / n_trans as f64;
            let amplitude = reach.component_mul(&dir.abs()) * share * if i % 2 == 0 { 1.0 } else { -1.0 };
            // Frequencies so peak speed 2 pi f a rises from ~2 mm/s (level 1) to ~25 mm/s (6).
            let frequency_hz = rng.range(0.6, 1.0) * (0.02 + 0.026 * (l - 1.0)) * (1.0 + 0.5 * i as f64);
            translation.push(Wave { amplitude, frequency_hz, phase: rng.range(0.0, std::f64::consts::TAU) });
        }
        // Rotation amplitudes (radians) per body axis (x pitch, y yaw, z roll in camera terms).
        let max_angle = (8.0 + 7.0 * l).to_radians();
        let mut rotation = Vec::new();
        for i in 0..n_rot {
            let mask = match (level, i) {
                (2 | 3, _) => Vector3::new(0.0, 1.0, 0.0),
                (4, _) => Vector3::new(0.6, 1.0, 0.0),
                _ => Vector3::new(0.8, 1.0, 0.7),
            };
            let amplitude =
                mask.component_mul(&Vector3::new(rng.range(0.5, 1.0), rng.range(0.5, 1.0), rng.range(0.5, 1.0)))
                    * (max_angle / n_rot as f64);
            let frequency_hz = rng.range(0.6, 1.0) * (0.02 + 0.04 * (l - 1.0)) * (1.0 + 0.4 * i as f64);
            rotation.push(Wave { amplitude, frequency_hz, phase: rng.range(0.0, std::f64::consts::TAU) });
        }
        // Start near the centre, looking at the wall in a random, roughly horizontal direction.
        let origin = centre
            + semi_axes.component_mul(&Vector3::new(rng.range(-0.1, 0.1), rng.range(-0.1, 0.1), rng.range(-0.1, 0.1)));
        let yaw = rng.range(0.0, std::f64::consts::TAU);
        let forward = Vector3::new(yaw.cos(), yaw.sin(), rng.range(-0.3, 0.3)).normalize();
        let base = look_rotation(&forward);
        Ok(Self { level, origin, translation, rotation, base })
    }

    pub fn level(&self) -> u32 {
        self.level
    }

    /// The exact camera pose (camera -> world) at `t` seconds.
    pub fn pose(&self, t: f64) -> Pose {
        let p = self.translation.iter().fold(self.origin, |acc, w| acc + w.at(t));
        let omega = self.rotation.iter().fold(Vector3::zeros(), |acc, w| acc + w.at(t));
        Pose::from_parts(Translation3::from(p), self.base * exp_so3(&omega))
    }
}

fn random_unit(rng: &mut Rng) -> Vector3<f64> {
    loop {
        let v = Vector3::new(rng.normal(), rng.normal(), rng.normal());
        if v.norm() > 1e-6 {
            return v.normalize();
        }
    }
}

/// A camera rotation whose +z looks along `forward`, with image +y (down) as close to world -z
/// as possible.
fn look_rotation(forward: &Vector3<f64>) -> UnitQuaternion<f64> {
    let z = forward.normalize();
    let down = Vector3::new(0.0, 0.0, -1.0);
    let x = down.cross(&z);
    let x = if x.norm() < 1e-6 { Vector3::x() } else { x.normalize() };
    let y = z.cross(&x);
    let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn speeds(level: u32) -> (f64, f64) {
        let t = Trajectory::new(level, Vector3::new(0.0, 0.0, 0.07), Vector3::new(0.065, 0.045, 0.038), 3).unwrap();
        let dt = 0.01;
        let (mut v, mut w) = (0.0f64, 0.0f64);
        for k in 0..6000 {
            let a = t.pose(k as f64 * dt);
            let b = t.pose((k + 1) as f64 * dt);
            v = v.max((b.translation.vector - a.translation.vector).norm() / dt);
            w = w.max(a.rotation.angle_to(&b.rotation) / dt);
        }
        (v, w.to_degrees())
    }

    #[test]
    fn speeds_grow_with_level_and_stay_plausible() {
        let (v1, w1) = speeds(1);
        let (v6, w6) = speeds(6);
        assert!(v1 < 0.004 && w1 < 1e-9, "level 1: {v1} m/s, {w1} deg/s");
        assert!(v6 > 3.0 * v1 && v6 < 0.04, "level 6: {v6} m/s");
        assert!(w6 > 10.0 && w6 < 120.0, "level 6: {w6} deg/s");
    }

    #[test]
    fn unknown_level_is_refused() {
        assert!(Trajectory::new(7, Vector3::zeros(), Vector3::repeat(0.05), 1).is_err());
        assert!(Trajectory::new(0, Vector3::zeros(), Vector3::repeat(0.05), 1).is_err());
    }
}
