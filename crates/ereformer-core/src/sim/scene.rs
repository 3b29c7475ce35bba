//! The world the camera moves through: a textured ground plane, rows of buildings (boxes,
//! whose faces are the walls) along both sides of a street, and clutter (boxes and spheres,
//! some floating) in the street, kept clear of the camera's path.
//!
//! Objects are axis-aligned boxes and spheres only: their ray tests are a few multiplies,
//! and a street of them already covers the depths MVSEC's outdoor sequences see (2 m to the
//! ground below, tens of metres to the buildings, the sky beyond: no depth).

use rand::Rng;

use super::geometry::Vec3;
use super::texture::Texture;
use super::trajectory::Trajectory;
use super::SimError;

/// What the world is made of; ranges are `(min, max)`, drawn uniformly per object.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SceneConfig {
    /// Distance from the street's axis to the building fronts, m (drawn per side).
    pub street_half_width_m: (f64, f64),
    pub building_length_m: (f64, f64),
    pub building_depth_m: (f64, f64),
    pub building_height_m: (f64, f64),
    /// Chance that a building slot is left empty (a gap that shows the sky or the row behind).
    pub gap_probability: f64,
    /// Boxes and spheres in the street per 10 m of street.
    pub clutter_per_10m: f64,
    /// Edge length of clutter boxes, diameter of spheres, m.
    pub clutter_size_m: (f64, f64),
    /// Free space kept around the camera's path, m.
    pub clearance_m: f64,
    /// Objects farther than this from the camera are not drawn, m (a building at 250 m is a
    /// few pixels tall; the depth normalisation clips at 80 m anyway).
    pub view_range_m: f64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            street_half_width_m: (5.0, 14.0),
            building_length_m: (6.0, 30.0),
            building_depth_m: (4.0, 15.0),
            building_height_m: (4.0, 25.0),
            gap_probability: 0.25,
            clutter_per_10m: 3.0,
            clutter_size_m: (0.5, 3.0),
            clearance_m: 1.5,
            view_range_m: 250.0,
        }
    }
}

impl SceneConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        check_ranges(&[
            ("street half width", self.street_half_width_m),
            ("building length", self.building_length_m),
            ("building depth", self.building_depth_m),
            ("building height", self.building_height_m),
            ("clutter size", self.clutter_size_m),
        ])?;
        let ok = (0.0..1.0).contains(&self.gap_probability)
            && (0.0..=100.0).contains(&self.clutter_per_10m)
            && self.clearance_m >= 0.0
            && self.view_range_m > 0.0
            && self.view_range_m.is_finite();
        if !ok {
            return Err(SimError::Config(
                "gap probability must be in [0, 1), clutter density in [0, 100], clearance \
                 non-negative and view range positive"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// Each `(name, (min, max))` must be a positive, ordered range.
pub(super) fn check_ranges(ranges: &[(&str, (f64, f64))]) -> Result<(), SimError> {
    for &(name, (lo, hi)) in ranges {
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
            return Err(SimError::Config(format!(
                "{name} range ({lo}, {hi}) must be positive and ordered"
            )));
        }
    }
    Ok(())
}

/// A solid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// An axis-aligned box.
    Aabb {
        min: Vec3,
        max: Vec3,
    },
    Sphere {
        center: Vec3,
        radius: f64,
    },
}

impl Shape {
    pub fn center(&self) -> Vec3 {
        match *self {
            Shape::Aabb { min, max } => (min + max) * 0.5,
            Shape::Sphere { center, .. } => center,
        }
    }

    /// Radius of a sphere around [`Self::center`] that holds the solid.
    pub fn bounding_radius(&self) -> f64 {
        match *self {
            Shape::Aabb { min, max } => (max - min).norm() * 0.5,
            Shape::Sphere { radius, .. } => radius,
        }
    }

    /// The solid's axis-aligned bounds.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        match *self {
            Shape::Aabb { min, max } => (min, max),
            Shape::Sphere { center, radius } => {
                let r = Vec3::new(radius, radius, radius);
                (center - r, center + r)
            }
        }
    }

    /// Distance from `p` to the solid (0 inside).
    pub fn distance(&self, p: Vec3) -> f64 {
        match *self {
            Shape::Aabb { min, max } => {
                let d = |v: f64, lo: f64, hi: f64| (lo - v).max(0.0).max(v - hi);
                Vec3::new(
                    d(p.x, min.x, max.x),
                    d(p.y, min.y, max.y),
                    d(p.z, min.z, max.z),
                )
                .norm()
            }
            Shape::Sphere { center, radius } => ((p - center).norm() - radius).max(0.0),
        }
    }

    /// The same solid moved by `-origin` (the renderer works in camera-centred coordinates,
    /// which keeps its arithmetic exact kilometres down the street).
    pub fn relative_to(&self, origin: Vec3) -> Shape {
        match *self {
            Shape::Aabb { min, max } => Shape::Aabb {
                min: min - origin,
                max: max - origin,
            },
            Shape::Sphere { center, radius } => Shape::Sphere {
                center: center - origin,
                radius,
            },
        }
    }
}

/// A ray's first hit on a solid: distance along the ray (in units of the ray's length), the
/// outward unit normal and the surface coordinates for the texture (metres, local to the
/// solid).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub normal: Vec3,
    pub uv: (f64, f64),
}

/// The first intersection of the ray `t·dir` (from the origin, `t > 0`) with `shape`, if it
/// is nearer than `t_max`. `inv` is `1/dir` per component.
#[inline(always)]
pub fn intersect(shape: &Shape, dir: Vec3, inv: Vec3, t_max: f64) -> Option<Hit> {
    match *shape {
        Shape::Aabb { min, max } => {
            let mut t_near = f64::NEG_INFINITY;
            let mut t_far = f64::INFINITY;
            let mut axis = 0;
            for a in 0..3 {
                let (lo, hi, i) = (min.axis(a), max.axis(a), inv.axis(a));
                let (t0, t1) = if i >= 0.0 {
                    (lo * i, hi * i)
                } else {
                    (hi * i, lo * i)
                };
                if t0 > t_near {
                    t_near = t0;
                    axis = a;
                }
                t_far = t_far.min(t1);
            }
            // The camera is never inside a solid (the clearance), so only entries count.
            if t_near > t_far || t_near <= 1e-9 || t_near >= t_max {
                return None;
            }
            let d = dir.axis(axis);
            let sign = if d > 0.0 { -1.0 } else { 1.0 };
            let p = dir * t_near;
            let (normal, uv) = match axis {
                0 => (Vec3::new(sign, 0.0, 0.0), (p.y - min.y, p.z - min.z)),
                1 => (Vec3::new(0.0, sign, 0.0), (p.x - min.x, p.z - min.z)),
                _ => (Vec3::new(0.0, 0.0, sign), (p.x - min.x, p.y - min.y)),
            };
            Some(Hit {
                t: t_near,
                normal,
                uv,
            })
        }
        Shape::Sphere { center, radius } => {
            let a = dir.dot(dir);
            let b = dir.dot(center);
            let c = center.dot(center) - radius * radius;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let t = (b - disc.sqrt()) / a;
            if t <= 1e-9 || t >= t_max {
                return None;
            }
            let local = dir * t - center;
            let normal = local * (1.0 / radius);
            // Longitude times radius and height: metres on the surface, no pole singularity.
            let uv = (local.y.atan2(local.x) * radius, local.z);
            Some(Hit { t, normal, uv })
        }
    }
}

/// A textured solid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub texture: Texture,
}

/// Everything the renderer draws.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Sorted by the x of their centres, so a frame finds the ones in range by bisection.
    objects: Vec<Object>,
    /// Largest bounding radius, the margin of that bisection.
    max_radius: f64,
    /// The plane z = 0, if any.
    pub ground: Option<Texture>,
    /// Unit vector towards the sun (diffuse light; no shadows).
    pub sun: Vec3,
    /// Share of light that does not depend on the surface's orientation.
    pub ambient: f64,
    /// Sky brightness at the horizon and its increase towards the zenith.
    pub sky: (f64, f64),
    pub view_range_m: f64,
}

impl Scene {
    /// A scene of the given objects (for hand-set tests and custom worlds).
    pub fn new(mut objects: Vec<Object>, ground: Option<Texture>) -> Self {
        objects.sort_by(|a, b| a.shape.center().x.total_cmp(&b.shape.center().x));
        let max_radius = objects
            .iter()
            .map(|o| o.shape.bounding_radius())
            .fold(0.0, f64::max);
        Self {
            objects,
            max_radius,
            ground,
            sun: Vec3::new(0.3, 0.2, 0.93).normalized(),
            ambient: 0.35,
            sky: (0.6, 0.3),
            view_range_m: SceneConfig::default().view_range_m,
        }
    }

    pub fn objects(&self) -> &[Object] {
        &self.objects
    }

    /// Objects whose bounding sphere comes within the view range of `p`.
    pub fn near(&self, p: Vec3) -> impl Iterator<Item = &Object> + '_ {
        let reach = self.view_range_m + self.max_radius;
        let lo = self
            .objects
            .partition_point(|o| o.shape.center().x < p.x - reach);
        let hi = self
            .objects
            .partition_point(|o| o.shape.center().x <= p.x + reach);
        self.objects[lo..hi].iter().filter(move |o| {
            (o.shape.center() - p).norm() - o.shape.bounding_radius() <= self.view_range_m
        })
    }

    /// A random street around `trajectory`'s path over `[0, duration]` seconds.
    pub fn random(
        config: &SceneConfig,
        trajectory: &Trajectory,
        duration: f64,
        rng: &mut impl Rng,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let path = trajectory.samples(duration, 0.05);
        let (first, last) = match (path.first(), path.last()) {
            (Some(a), Some(b)) => (a.x, b.x),
            _ => (0.0, 0.0),
        };
        // Behind the start only what the widest view can see; ahead of the end a whole view
        // range, so the street never visibly ends.
        let x_lo = first - 30.0;
        let x_hi = last + config.view_range_m;
        let mut objects = Vec::new();
        let mut half_widths = [0.0; 2];
        for (side, half_width) in [1.0f64, -1.0].into_iter().zip(half_widths.iter_mut()) {
            *half_width = pick(rng, config.street_half_width_m);
            let mut x = x_lo - pick(rng, (0.1, 20.0));
            while x < x_hi {
                if rng.random_bool(config.gap_probability) {
                    x += pick(rng, (2.0, 12.0));
                    continue;
                }
                let len = pick(rng, config.building_length_m);
                let depth = pick(rng, config.building_depth_m);
                let height = pick(rng, config.building_height_m);
                let near = *half_width + pick(rng, (0.01, 3.0));
                let (y0, y1) = if side > 0.0 {
                    (near, near + depth)
                } else {
                    (-near - depth, -near)
                };
                objects.push(Object {
                    shape: Shape::Aabb {
                        min: Vec3::new(x, y0, 0.0),
                        max: Vec3::new(x + len, y1, height),
                    },
                    texture: Texture::random(rng, 2.0),
                });
                x += len + pick(rng, (0.2, 3.0));
            }
        }
        let street = (-half_widths[1], half_widths[0]);
        let count = (config.clutter_per_10m * (x_hi - x_lo) / 10.0).round() as usize;
        for _ in 0..count {
            // A few tries per object: a street narrower than the clearance simply stays empty.
            for _ in 0..8 {
                let size = pick(rng, config.clutter_size_m);
                let x = pick(rng, (x_lo, x_hi));
                let y = pick(
                    rng,
                    (street.0 + size * 0.5, street.1 - size * 0.5).min_max(),
                );
                let floating = rng.random_bool(0.3);
                let z0 = if floating { pick(rng, (0.5, 4.0)) } else { 0.0 };
                let shape = if rng.random_bool(0.5) {
                    let s = Vec3::new(
                        size * pick(rng, (0.5, 1.0)),
                        size * pick(rng, (0.5, 1.0)),
                        size * pick(rng, (0.5, 1.5)),
                    );
                    let min = Vec3::new(x - s.x * 0.5, y - s.y * 0.5, z0);
                    Shape::Aabb { min, max: min + s }
                } else {
                    let r = size * 0.5;
                    Shape::Sphere {
                        center: Vec3::new(x, y, z0 + r),
                        radius: r,
                    }
                };
                if clear_of_path(&shape, &path, config.clearance_m) {
                    objects.push(Object {
                        shape,
                        texture: Texture::random(rng, 0.5),
                    });
                    break;
                }
            }
        }
        let mut scene = Scene::new(objects, Some(Texture::random(rng, 1.0)));
        let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
        let elevation = rng.random_range(25f64..65.0).to_radians();
        scene.sun = Vec3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        );
        scene.sky = (rng.random_range(0.5..0.8), rng.random_range(0.1..0.3));
        scene.view_range_m = config.view_range_m;
        Ok(scene)
    }
}

/// A uniform draw from `[lo, hi)`, or `lo` for an empty range.
pub(super) fn pick<R: Rng + ?Sized>(rng: &mut R, (lo, hi): (f64, f64)) -> f64 {
    if lo < hi {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

trait MinMax {
    fn min_max(self) -> Self;
}

impl MinMax for (f64, f64) {
    /// An empty range (a street narrower than the object) collapses to its middle.
    fn min_max(self) -> Self {
        if self.0 <= self.1 {
            self
        } else {
            let m = (self.0 + self.1) * 0.5;
            (m, m)
        }
    }
}

/// The distance [`clear_of_path`] keeps from the path's samples for a `clearance`: half the
/// sample spacing could slip between two samples, and 0.5 m covers 10 m/s at 20 Hz.
pub(super) fn path_margin(clearance: f64) -> f64 {
    clearance + 0.5
}

/// Whether `shape` keeps `clearance` from every sample of the path (samples sorted by x).
pub(super) fn clear_of_path(shape: &Shape, path: &[Vec3], clearance: f64) -> bool {
    let (min, max) = shape.bounds();
    let margin = path_margin(clearance);
    let lo = path.partition_point(|p| p.x < min.x - margin);
    let hi = path.partition_point(|p| p.x <= max.x + margin);
    path[lo..hi.max(lo)]
        .iter()
        .all(|p| shape.distance(*p) >= margin)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::trajectory::TrajectoryConfig;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn inv(d: Vec3) -> Vec3 {
        Vec3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z)
    }

    #[test]
    fn box_and_sphere_hits() {
        let b = Shape::Aabb {
            min: Vec3::new(5.0, -1.0, -1.0),
            max: Vec3::new(6.0, 1.0, 1.0),
        };
        let d = Vec3::new(1.0, 0.1, 0.0);
        let h = intersect(&b, d, inv(d), f64::INFINITY).unwrap();
        assert!((h.t - 5.0).abs() < 1e-12);
        assert_eq!(h.normal, Vec3::new(-1.0, 0.0, 0.0));
        assert!(
            intersect(&b, d, inv(d), 4.0).is_none(),
            "t_max bounds the hit"
        );
        let back = Vec3::new(-1.0, 0.0, 0.0);
        assert!(intersect(&b, back, inv(back), f64::INFINITY).is_none());

        let s = Shape::Sphere {
            center: Vec3::new(0.0, 10.0, 0.0),
            radius: 2.0,
        };
        let d = Vec3::new(0.0, 2.0, 0.0);
        let h = intersect(&s, d, inv(d), f64::INFINITY).unwrap();
        assert!((h.t - 4.0).abs() < 1e-12, "t is in units of |dir|");
        assert!((h.normal - Vec3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn random_street_keeps_the_path_clear() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let tr = Trajectory::random(&TrajectoryConfig::default(), &mut rng).unwrap();
        let config = SceneConfig::default();
        let scene = Scene::random(&config, &tr, 20.0, &mut rng).unwrap();
        assert!(
            scene.objects().len() > 50,
            "{} objects",
            scene.objects().len()
        );
        for i in 0..=400 {
            let p = tr.position(i as f64 * 0.05);
            for o in scene.objects() {
                assert!(
                    o.shape.distance(p) >= config.clearance_m,
                    "{:?} is {} m from the path",
                    o.shape,
                    o.shape.distance(p)
                );
            }
        }
        let p = tr.position(10.0);
        let near: Vec<_> = scene.near(p).collect();
        assert!(!near.is_empty() && near.len() < scene.objects().len());
    }
}
