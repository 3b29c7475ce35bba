//! The simulated camera: an ideal pinhole (no distortion, no blur), pixel centres at
//! `(u + 0.5, v + 0.5)`, in the optical frame of REP 103 (x right, y down, z forward).

use super::geometry::{Mat3, Vec3};
use super::SimError;

/// Sensor size and field of view.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, degrees. The default, 74.8°, is MVSEC's left DAVIS346
    /// (fx ≈ 226 px over 346 columns); keeping the angle when the size changes keeps small
    /// training resolutions the same scene, only coarser.
    pub hfov_deg: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 346,
            height: 260,
            hfov_deg: 74.8,
        }
    }
}

/// Pinhole intrinsics in pixels (square pixels, principal point at the image centre).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl CameraConfig {
    pub fn intrinsics(&self) -> Result<Intrinsics, SimError> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(SimError::Config(format!(
                "resolution {}x{} is outside 1x1..4096x4096",
                self.width, self.height
            )));
        }
        if !(self.hfov_deg > 1.0 && self.hfov_deg < 170.0) {
            return Err(SimError::Config(format!(
                "horizontal field of view {}° is outside (1°, 170°)",
                self.hfov_deg
            )));
        }
        let f = self.width as f64 / 2.0 / (self.hfov_deg.to_radians() / 2.0).tan();
        Ok(Intrinsics {
            width: self.width,
            height: self.height,
            fx: f,
            fy: f,
            cx: self.width as f64 / 2.0,
            cy: self.height as f64 / 2.0,
        })
    }
}

impl Intrinsics {
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// The ray through pixel `(u, v)`'s centre in the camera frame, scaled to `z = 1`: a hit
    /// at parameter `t` along it lies at z-depth `t`, which is what depth maps store.
    #[inline(always)]
    pub fn ray(&self, u: u32, v: u32) -> Vec3 {
        Vec3::new(
            (u as f64 + 0.5 - self.cx) / self.fx,
            (v as f64 + 0.5 - self.cy) / self.fy,
            1.0,
        )
    }

    /// Largest `|ray|` over the image (the corner rays): how much longer than z-depth a range
    /// can be, and how much faster than at the centre the image moves under rotation.
    pub fn max_ray_norm(&self) -> f64 {
        self.ray(0, 0).norm()
    }
}

/// Where the camera is: `rotation` takes camera-frame vectors to the world, `position` is the
/// optical centre in the world (so a camera point p is at `rotation·p + position`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Mat3,
    pub position: Vec3,
}

impl Pose {
    /// A world point in camera coordinates.
    #[inline(always)]
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        self.rotation.transpose().apply(p - self.position)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_matches_davis346_in_mvsec() {
        let k = CameraConfig::default().intrinsics().unwrap();
        assert!((k.fx - 226.4).abs() < 0.5, "fx {}", k.fx);
        assert_eq!((k.cx, k.cy), (173.0, 130.0));
        let r = k.ray(173, 130);
        assert!((r.x - 0.5 / k.fx).abs() < 1e-12 && r.z == 1.0);
    }

    #[test]
    fn bad_sizes_are_errors() {
        for (w, h, fov) in [(0, 10, 60.0), (10, 0, 60.0), (10, 10, 0.0), (10, 10, 180.0)] {
            let c = CameraConfig {
                width: w,
                height: h,
                hfov_deg: fov,
            };
            assert!(c.intrinsics().is_err());
        }
    }
}
