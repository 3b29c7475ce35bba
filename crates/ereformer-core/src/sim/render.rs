//! Ray casting, one ray per pixel centre: log intensity for the event sensor and z-depth for
//! the ground truth.
//!
//! Per frame, the objects within view range are moved to camera-centred coordinates and
//! binned into 16x16-pixel tiles by the screen rectangle of their bounds, so a ray tests the
//! few objects of its tile rather than the whole street. Rows are cast in parallel (rayon);
//! every pixel is computed independently, so the result does not depend on the thread count.

use rayon::prelude::*;

use super::camera::{Intrinsics, Pose};
use super::geometry::{Mat3, Vec3};
use super::scene::{intersect, Object, Scene, Shape};

/// Added to the intensity before the logarithm: keeps black finite and, like a real
/// photoreceptor's dark current, makes very dark surfaces less sensitive.
pub const LOG_EPS: f64 = 0.01;

const TILE: usize = 16;

/// Points nearer than this to the camera plane cannot be projected; their objects cover the
/// whole image instead.
const NEAR: f64 = 1e-3;

/// One rendered image.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Frame {
    /// `ln(intensity + LOG_EPS)`, row-major.
    pub log: Vec<f32>,
    /// Z-depth in metres (distance along the optical axis, as MVSEC's depth maps); NaN
    /// where the ray meets no geometry (the sky).
    pub depth: Vec<f32>,
}

impl Frame {
    pub fn new(k: &Intrinsics) -> Self {
        Self {
            log: vec![0.0; k.pixels()],
            depth: vec![f32::NAN; k.pixels()],
        }
    }

    /// The nearest depth in the image, if any pixel sees geometry.
    pub fn min_depth(&self) -> Option<f32> {
        let m = self
            .depth
            .par_iter()
            .copied()
            .filter(|d| !d.is_nan())
            .reduce(|| f32::INFINITY, f32::min);
        m.is_finite().then_some(m)
    }
}

/// Casts frames for one camera.
pub struct Renderer {
    k: Intrinsics,
    /// Camera-frame ray of every pixel (z = 1).
    rays: Vec<Vec3>,
    tiles_x: usize,
    tiles_y: usize,
    /// Indices into `local` per tile, rebuilt every frame.
    tiles: Vec<Vec<u32>>,
    local: Vec<Object>,
}

impl Renderer {
    pub fn new(k: Intrinsics) -> Self {
        let (w, h) = (k.width as usize, k.height as usize);
        let rays = (0..h)
            .flat_map(|v| (0..w).map(move |u| k.ray(u as u32, v as u32)))
            .collect();
        let tiles_x = w.div_ceil(TILE);
        let tiles_y = h.div_ceil(TILE);
        Self {
            k,
            rays,
            tiles_x,
            tiles_y,
            tiles: vec![Vec::new(); tiles_x * tiles_y],
            local: Vec::new(),
        }
    }

    pub fn intrinsics(&self) -> &Intrinsics {
        &self.k
    }

    /// Renders `scene` from `pose` into `frame` (sized for these intrinsics).
    pub fn render(&mut self, scene: &Scene, pose: &Pose, frame: &mut Frame) {
        let origin = pose.position;
        self.local.clear();
        self.local.extend(scene.near(origin).map(|o| Object {
            shape: o.shape.relative_to(origin),
            texture: o.texture,
        }));
        for t in &mut self.tiles {
            t.clear();
        }
        let to_camera = pose.rotation.transpose();
        for (i, o) in self.local.iter().enumerate() {
            if let Some((tx0, tx1, ty0, ty1)) = self.tile_rect(&o.shape, &to_camera) {
                for ty in ty0..=ty1 {
                    for tx in tx0..=tx1 {
                        self.tiles[ty * self.tiles_x + tx].push(i as u32);
                    }
                }
            }
        }
        let w = self.k.width as usize;
        let ctx = Cast {
            rotation: pose.rotation,
            origin,
            scene,
            local: &self.local,
            tiles: &self.tiles,
            tiles_x: self.tiles_x,
            pixel_angle: 1.0 / self.k.fx,
        };
        let rays = &self.rays;
        frame
            .log
            .par_chunks_mut(w)
            .zip(frame.depth.par_chunks_mut(w))
            .enumerate()
            .for_each(|(v, (log_row, depth_row))| {
                let tile_row = v / TILE;
                for u in 0..w {
                    let (log, depth) = ctx.pixel(rays[v * w + u], tile_row, u / TILE);
                    log_row[u] = log;
                    depth_row[u] = depth;
                }
            });
    }

    /// The tiles a solid can cover: the screen rectangle of its bounding box's corners.
    fn tile_rect(&self, shape: &Shape, to_camera: &Mat3) -> Option<(usize, usize, usize, usize)> {
        let (min, max) = shape.bounds();
        let k = &self.k;
        let mut in_front = 0;
        let (mut u0, mut u1, mut v0, mut v1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for c in 0..8 {
            let corner = Vec3::new(
                if c & 1 == 0 { min.x } else { max.x },
                if c & 2 == 0 { min.y } else { max.y },
                if c & 4 == 0 { min.z } else { max.z },
            );
            let p = to_camera.apply(corner);
            if p.z > NEAR {
                in_front += 1;
                let (u, v) = (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy);
                u0 = u0.min(u);
                u1 = u1.max(u);
                v0 = v0.min(v);
                v1 = v1.max(v);
            }
        }
        let last = (self.tiles_x - 1, self.tiles_y - 1);
        match in_front {
            0 => None,
            // Straddling the camera plane: the projection is unbounded.
            1..=7 => Some((0, last.0, 0, last.1)),
            _ => {
                if u1 < 0.0 || v1 < 0.0 || u0 >= k.width as f64 || v0 >= k.height as f64 {
                    return None;
                }
                let tile = |x: f64, n: usize| ((x.max(0.0) as usize) / TILE).min(n);
                Some((
                    tile(u0, last.0),
                    tile(u1, last.0),
                    tile(v0, last.1),
                    tile(v1, last.1),
                ))
            }
        }
    }
}

/// What every ray of one frame shares.
struct Cast<'a> {
    rotation: Mat3,
    origin: Vec3,
    scene: &'a Scene,
    local: &'a [Object],
    tiles: &'a [Vec<u32>],
    tiles_x: usize,
    pixel_angle: f64,
}

impl Cast<'_> {
    #[inline]
    fn pixel(&self, ray: Vec3, tile_row: usize, tile_col: usize) -> (f32, f32) {
        let scene = self.scene;
        let dir = self.rotation.apply(ray);
        let inv = Vec3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z);
        let norm = ray.norm();
        let mut best_t = f64::INFINITY;
        let mut best: Option<(Vec3, (f64, f64), usize)> = None;
        if scene.ground.is_some() && dir.z < 0.0 && self.origin.z > 0.0 {
            let t = -self.origin.z / dir.z;
            best_t = t;
            let p = self.origin + dir * t;
            best = Some((Vec3::new(0.0, 0.0, 1.0), (p.x, p.y), usize::MAX));
        }
        for &i in &self.tiles[tile_row * self.tiles_x + tile_col] {
            let o = &self.local[i as usize];
            if let Some(h) = intersect(&o.shape, dir, inv, best_t) {
                best_t = h.t;
                best = Some((h.normal, h.uv, i as usize));
            }
        }
        let intensity = match best {
            None => {
                let up = (dir.z / norm).max(0.0);
                scene.sky.0 + scene.sky.1 * up
            }
            Some((normal, (u, v), which)) => {
                let texture = match which {
                    usize::MAX => scene.ground.as_ref(),
                    i => Some(&self.local[i].texture),
                };
                let range = best_t * norm;
                // Grazing views stretch the footprint; the floor keeps it finite.
                let cos = (normal.dot(dir).abs() / norm).max(0.15);
                let footprint = range * self.pixel_angle / cos;
                let reflectance = texture.map_or(0.5, |t| t.reflectance(u, v, footprint));
                let light = scene.ambient + (1.0 - scene.ambient) * normal.dot(scene.sun).max(0.0);
                reflectance * light
            }
        };
        let depth = if best.is_some() {
            best_t as f32
        } else {
            f32::NAN
        };
        ((intensity + LOG_EPS).ln() as f32, depth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::camera::CameraConfig;
    use crate::sim::texture::Texture;

    fn texture() -> Texture {
        Texture {
            albedo: 0.4,
            contrast: 0.5,
            wavelength: 1.0,
            octaves: 3,
            checker_period: 1.0,
            checker_weight: 0.5,
            seed: 1,
        }
    }

    /// A camera at the origin looking along +x (the trajectory's rest orientation).
    fn pose() -> Pose {
        Pose {
            rotation: Mat3::from_columns(
                Vec3::new(0.0, -1.0, 0.0),
                Vec3::new(0.0, 0.0, -1.0),
                Vec3::new(1.0, 0.0, 0.0),
            ),
            position: Vec3::new(0.0, 0.0, 0.0),
        }
    }

    fn camera(w: u32, h: u32) -> Intrinsics {
        CameraConfig {
            width: w,
            height: h,
            hfov_deg: 90.0,
        }
        .intrinsics()
        .unwrap()
    }

    #[test]
    fn fronto_parallel_wall_has_its_distance_everywhere() {
        let d = 7.25;
        let wall = Object {
            shape: Shape::Aabb {
                min: Vec3::new(d, -100.0, -100.0),
                max: Vec3::new(d + 1.0, 100.0, 100.0),
            },
            texture: texture(),
        };
        let scene = Scene::new(vec![wall], None);
        let k = camera(40, 30);
        let mut r = Renderer::new(k);
        let mut frame = Frame::new(&k);
        r.render(&scene, &pose(), &mut frame);
        for (i, &z) in frame.depth.iter().enumerate() {
            assert!(((z as f64) - d).abs() / d < 1e-4, "pixel {i}: {z}");
        }
        // The range along each ray is d / cos θ, θ the ray's angle to the optical axis.
        for (u, v) in [(0, 0), (39, 29), (20, 3), (5, 15)] {
            let ray = k.ray(u, v);
            let cos = 1.0 / ray.norm();
            let range = frame.depth[(v * 40 + u) as usize] as f64 * ray.norm();
            assert!((range - d / cos).abs() / (d / cos) < 1e-4);
        }
        assert_eq!(frame.min_depth(), Some(d as f32));
    }

    #[test]
    fn ground_and_sky() {
        // Camera 2 m above the ground, looking along it: the lower half sees the ground at
        // z-depth h / tan(angle below the horizon), the upper half sees sky.
        let mut p = pose();
        p.position = Vec3::new(0.0, 0.0, 2.0);
        let scene = Scene::new(Vec::new(), Some(texture()));
        let k = camera(32, 24);
        let mut r = Renderer::new(k);
        let mut frame = Frame::new(&k);
        r.render(&scene, &p, &mut frame);
        for v in 0..24u32 {
            let z = frame.depth[(v * 32 + 7) as usize];
            let ray = k.ray(7, v);
            if ray.y > 0.0 {
                let expected = 2.0 / ray.y;
                assert!(
                    ((z as f64) - expected).abs() / expected < 1e-4,
                    "row {v}: {z}"
                );
            } else {
                assert!(z.is_nan(), "row {v} sees sky");
            }
        }
        assert!(frame.log.iter().all(|l| l.is_finite()));
    }

    #[test]
    fn nearer_objects_occlude_and_spheres_have_round_depth() {
        let wall = Object {
            shape: Shape::Aabb {
                min: Vec3::new(20.0, -100.0, -100.0),
                max: Vec3::new(21.0, 100.0, 100.0),
            },
            texture: texture(),
        };
        let ball = Object {
            shape: Shape::Sphere {
                center: Vec3::new(10.0, 0.0, 0.0),
                radius: 1.0,
            },
            texture: texture(),
        };
        let scene = Scene::new(vec![wall, ball], None);
        let k = camera(41, 41);
        let mut r = Renderer::new(k);
        let mut frame = Frame::new(&k);
        r.render(&scene, &pose(), &mut frame);
        // The centre pixel sees the sphere's front at 9 m (z-depth of a ray almost on axis).
        let centre = frame.depth[20 * 41 + 20] as f64;
        assert!((centre - 9.0).abs() < 1e-3, "{centre}");
        assert_eq!(frame.depth[0], 20.0);
    }
}
