//! The camera's path: a smooth random 6-DoF trajectory along +x, down a street or through a room.
//!
//! The world frame is REP 103's (x forward along the street, y left, z up, ground at z = 0).
//! Every degree of freedom is a sum of three sinusoids of random frequency and phase (a
//! band-limited random signal): smooth to every derivative, so crossing-time interpolation
//! between rendered frames stays accurate, bounded by construction, so the camera never
//! leaves the street, and evaluable at any time without integrating a state.

use std::f64::consts::TAU;

use rand::Rng;

use super::camera::Pose;
use super::geometry::{Mat3, Vec3};
use super::SimError;

/// Motion options.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TrajectoryConfig {
    /// Mean forward speed, m/s (MVSEC's outdoor sequences drive at 3–12 m/s, its indoor
    /// flights at ~1 m/s).
    pub speed: f64,
    /// Relative variation of the forward speed (0.3: between 0.7 and 1.3 times `speed`).
    pub speed_variation: f64,
    /// Sideways and vertical sway amplitudes, m.
    pub sway_m: f64,
    pub bob_m: f64,
    /// Range of the mean camera height above the ground, m.
    pub height_m: (f64, f64),
    /// Yaw, pitch and roll amplitudes, radians, before `rotation_scale`.
    pub yaw_rad: f64,
    pub pitch_rad: f64,
    pub roll_rad: f64,
    /// Multiplies the three rotation amplitudes (0: translation only).
    pub rotation_scale: f64,
    /// Frequency band of the sinusoids, Hz.
    pub band_hz: (f64, f64),
}

impl Default for TrajectoryConfig {
    fn default() -> Self {
        Self {
            speed: 3.0,
            speed_variation: 0.3,
            sway_m: 1.5,
            bob_m: 0.3,
            height_m: (1.6, 2.8),
            yaw_rad: 0.3,
            pitch_rad: 0.1,
            roll_rad: 0.08,
            rotation_scale: 1.0,
            band_hz: (0.05, 0.4),
        }
    }
}

impl TrajectoryConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |what: &str| Err(SimError::Config(what.to_owned()));
        let finite = [
            self.speed,
            self.speed_variation,
            self.sway_m,
            self.bob_m,
            self.height_m.0,
            self.height_m.1,
            self.yaw_rad,
            self.pitch_rad,
            self.roll_rad,
            self.rotation_scale,
            self.band_hz.0,
            self.band_hz.1,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !finite {
            return bad("trajectory options must be finite numbers");
        }
        if !(0.0..=100.0).contains(&self.speed) {
            return bad("speed must be within 0..=100 m/s");
        }
        if !(0.0..=0.9).contains(&self.speed_variation) {
            return bad("speed variation must be within 0..=0.9 (the camera never stops)");
        }
        if self.rotation_scale < 0.0 || self.sway_m < 0.0 || self.bob_m < 0.0 {
            return bad("rotation scale and sway amplitudes must not be negative");
        }
        if !(self.height_m.0 > 0.0 && self.height_m.0 <= self.height_m.1) {
            return bad("camera height range must be positive and ordered");
        }
        if !(self.band_hz.0 > 0.0 && self.band_hz.0 <= self.band_hz.1) {
            return bad("trajectory frequency band must be positive and ordered");
        }
        Ok(())
    }
}

/// A band-limited random signal in [-1, 1]: three sinusoids whose amplitudes sum to 1.
#[derive(Debug, Clone, Copy)]
struct Wobble {
    terms: [(f64, f64, f64); 3],
}

impl Wobble {
    fn random(rng: &mut impl Rng, band: (f64, f64)) -> Self {
        let mut amps = [0.0; 3];
        for a in &mut amps {
            *a = rng.random_range(0.2..1.0);
        }
        let total: f64 = amps.iter().sum();
        let terms = amps.map(|a| {
            let f = rng.random_range(band.0..=band.1);
            (a / total, TAU * f, rng.random_range(0.0..TAU))
        });
        Self { terms }
    }

    fn value(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, w, p)| a * (w * t + p).sin())
            .sum()
    }

    fn rate(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, w, p)| a * w * (w * t + p).cos())
            .sum()
    }

    /// ∫₀ᵗ value.
    fn integral(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, w, p)| a / w * (p.cos() - (w * t + p).cos()))
            .sum()
    }
}

/// The sampled trajectory of one sequence.
#[derive(Debug, Clone)]
pub struct Trajectory {
    config: TrajectoryConfig,
    height: f64,
    speed: Wobble,
    sway: Wobble,
    bob: Wobble,
    yaw: Wobble,
    pitch: Wobble,
    roll: Wobble,
}

/// The optical frame's axes in the world at zero yaw, pitch and roll: camera x (right) is
/// world −y, camera y (down) is world −z, camera z (forward) is world +x.
fn base_rotation() -> Mat3 {
    Mat3::from_columns(
        Vec3::new(0.0, -1.0, 0.0),
        Vec3::new(0.0, 0.0, -1.0),
        Vec3::new(1.0, 0.0, 0.0),
    )
}

impl Trajectory {
    pub fn random(config: &TrajectoryConfig, rng: &mut impl Rng) -> Result<Self, SimError> {
        config.validate()?;
        let band = config.band_hz;
        Ok(Self {
            config: *config,
            height: rng.random_range(config.height_m.0..=config.height_m.1),
            speed: Wobble::random(rng, band),
            sway: Wobble::random(rng, band),
            bob: Wobble::random(rng, band),
            yaw: Wobble::random(rng, band),
            pitch: Wobble::random(rng, band),
            roll: Wobble::random(rng, band),
        })
    }

    /// Camera position at `t` seconds.
    pub fn position(&self, t: f64) -> Vec3 {
        let c = &self.config;
        Vec3::new(
            c.speed * (t + c.speed_variation * self.speed.integral(t)),
            c.sway_m * self.sway.value(t),
            self.height + c.bob_m * self.bob.value(t),
        )
    }

    fn velocity(&self, t: f64) -> Vec3 {
        let c = &self.config;
        Vec3::new(
            c.speed * (1.0 + c.speed_variation * self.speed.value(t)),
            c.sway_m * self.sway.rate(t),
            c.bob_m * self.bob.rate(t),
        )
    }

    /// Yaw, pitch (positive looks up) and roll at `t`. Half the yaw follows the direction of
    /// travel, as a driver or a hand-held camera looks where it goes.
    fn angles(&self, t: f64) -> (f64, f64, f64) {
        let c = &self.config;
        let s = c.rotation_scale;
        let v = self.velocity(t);
        let heading = 0.5 * (v.y / (v.x + 1.0)).atan();
        (
            s * (heading + c.yaw_rad * self.yaw.value(t)),
            // A slight downward look keeps the ground, the nearest texture, in view.
            s * (c.pitch_rad * self.pitch.value(t) - 0.05),
            s * c.roll_rad * self.roll.value(t),
        )
    }

    /// Camera pose at `t` seconds.
    pub fn pose(&self, t: f64) -> Pose {
        let (yaw, pitch, roll) = self.angles(t);
        // Roll about the forward axis, then pitch about the left axis (positive pitch looks
        // up, a negative turn about +y), then yaw about up.
        let body = Mat3::rot_z(yaw)
            .mul(&Mat3::rot_y(-pitch))
            .mul(&Mat3::rot_x(roll));
        Pose {
            rotation: body.mul(&base_rotation()),
            position: self.position(t),
        }
    }

    /// Camera speed (m/s) and angular rate (rad/s) around `t`, from the poses 1 ms apart:
    /// what the adaptive frame rate needs to bound the image motion between frames.
    pub fn rates(&self, t: f64) -> (f64, f64) {
        let h = 1e-3;
        let (a, b) = (self.pose(t), self.pose(t + h));
        let linear = (b.position - a.position).norm() / h;
        // The relative rotation's angle, from its trace.
        let r = a.rotation.transpose().mul(&b.rotation);
        let trace = r.m[0][0] + r.m[1][1] + r.m[2][2];
        let angular = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos() / h;
        (linear, angular)
    }

    /// Positions every `step` seconds over `[0, duration]`, ends included.
    pub fn samples(&self, duration: f64, step: f64) -> Vec<Vec3> {
        let n = (duration / step).ceil().max(0.0) as usize;
        (0..=n)
            .map(|i| self.position((i as f64 * step).min(duration)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn trajectory(seed: u64) -> Trajectory {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Trajectory::random(&TrajectoryConfig::default(), &mut rng).unwrap()
    }

    #[test]
    fn moves_forward_and_stays_in_the_street() {
        let tr = trajectory(3);
        let c = TrajectoryConfig::default();
        let mut last_x = f64::NEG_INFINITY;
        for i in 0..=600 {
            let p = tr.position(i as f64 * 0.1);
            assert!(p.x > last_x, "x must increase");
            last_x = p.x;
            assert!(p.y.abs() <= c.sway_m + 1e-9);
            assert!(p.z >= c.height_m.0 - c.bob_m && p.z <= c.height_m.1 + c.bob_m);
        }
        // Mean speed within the variation band.
        let mean = tr.position(60.0).x / 60.0;
        assert!(
            (mean - c.speed).abs() < c.speed * c.speed_variation,
            "{mean}"
        );
    }

    #[test]
    fn rates_match_the_analytic_velocity() {
        let tr = trajectory(11);
        for i in 0..200 {
            let t = i as f64 * 0.123;
            let (v, w) = tr.rates(t);
            let exact = tr.velocity(t + 0.5e-3).norm();
            assert!((v - exact).abs() < 1e-3 * exact, "{v} vs {exact}");
            assert!(w.is_finite() && w < 3.0, "angular rate {w}");
        }
        let still = TrajectoryConfig {
            rotation_scale: 0.0,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let tr = Trajectory::random(&still, &mut rng).unwrap();
        assert!(tr.rates(3.0).1 < 1e-4);
    }

    #[test]
    fn camera_looks_forward_at_rest_angles() {
        let c = TrajectoryConfig {
            rotation_scale: 0.0,
            ..Default::default()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tr = Trajectory::random(&c, &mut rng).unwrap();
        let r = tr.pose(0.0).rotation;
        let fwd = r.apply(Vec3::new(0.0, 0.0, 1.0));
        let right = r.apply(Vec3::new(1.0, 0.0, 0.0));
        let down = r.apply(Vec3::new(0.0, 1.0, 0.0));
        assert!((fwd - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((right - Vec3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((down - Vec3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn bad_options_are_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for c in [
            TrajectoryConfig {
                speed: -1.0,
                ..Default::default()
            },
            TrajectoryConfig {
                speed: f64::NAN,
                ..Default::default()
            },
            TrajectoryConfig {
                height_m: (2.0, 1.0),
                ..Default::default()
            },
        ] {
            assert!(Trajectory::random(&c, &mut rng).is_err());
        }
    }
}
