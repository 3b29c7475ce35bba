//! Indoor worlds: a suite of office rooms along the camera's path, closed on every side, with
//! tables, shelves, boxes and boards on the walls.
//!
//! The floor is the ground plane z = 0; the side walls, the ceiling, the end walls and the
//! partitions between two rooms are thin slab boxes just outside the free volume, overlapping
//! at every seam, so every ray from inside hits something (no sky: no NaN depth). A path
//! longer than one room crosses partitions through doorways cut around it, which keeps the
//! view at office depths (a partition every 6–10 m) however long the sequence is.
//!
//! Light comes from above (the renderer's `sun` near the zenith, a high ambient share), as
//! under ceiling lights: floors and table tops are lit, walls and ceiling mostly by the
//! ambient part. Walls get a faint, coarse texture, as paint has; furniture, books and
//! posters get fine, high-contrast ones, so that, as in a real office, most events come from
//! the edges of things rather than from the walls.

use rand::Rng;

use super::geometry::Vec3;
use super::scene::{check_ranges, clear_of_path, path_margin, pick, Object, Scene, Shape};
use super::texture::Texture;
use super::trajectory::{Trajectory, TrajectoryConfig};
use super::SimError;

/// Thickness of walls, ceilings and partitions, m.
const WALL: f64 = 0.12;

/// What the rooms are made of; ranges are `(min, max)`, drawn uniformly.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RoomConfig {
    /// Inner width across the path (y), m, drawn once per sequence.
    pub width_m: (f64, f64),
    /// Floor to ceiling, m, drawn once per sequence.
    pub ceiling_m: (f64, f64),
    /// Length of one room along the path, m; a partition with a doorway separates two.
    pub room_length_m: (f64, f64),
    /// Free floor between the path's end and the far wall, m.
    pub ahead_m: (f64, f64),
    /// Furniture per 10 m of rooms.
    pub tables_per_10m: f64,
    pub shelves_per_10m: f64,
    pub boxes_per_10m: f64,
    /// Posters and whiteboards on the walls per 10 m of rooms.
    pub boards_per_10m: f64,
    /// Free space kept around the camera's path, m.
    pub clearance_m: f64,
    /// The camera's motion indoors: walking pace, hand or head height, little sway.
    pub trajectory: TrajectoryConfig,
}

impl Default for RoomConfig {
    fn default() -> Self {
        Self {
            width_m: (4.5, 8.0),
            ceiling_m: (2.6, 3.2),
            room_length_m: (6.0, 10.0),
            ahead_m: (2.0, 5.0),
            tables_per_10m: 3.0,
            shelves_per_10m: 3.0,
            boxes_per_10m: 5.0,
            boards_per_10m: 6.0,
            clearance_m: 0.3,
            // A walk: slower and lower than a street's drive, a quarter of its sway, slower
            // turns, looking around a little more.
            trajectory: TrajectoryConfig {
                speed: 0.8,
                sway_m: 0.25,
                bob_m: 0.05,
                height_m: (0.9, 1.6),
                yaw_rad: 0.35,
                roll_rad: 0.05,
                band_hz: (0.05, 0.3),
                ..TrajectoryConfig::default()
            },
        }
    }
}

impl RoomConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        check_ranges(&[
            ("room width", self.width_m),
            ("ceiling height", self.ceiling_m),
            ("room length", self.room_length_m),
            ("free floor ahead", self.ahead_m),
        ])?;
        let densities = [
            self.tables_per_10m,
            self.shelves_per_10m,
            self.boxes_per_10m,
            self.boards_per_10m,
        ];
        if !densities.iter().all(|d| (0.0..=100.0).contains(d))
            || !(self.clearance_m >= 0.0 && self.clearance_m <= 2.0)
        {
            return Err(SimError::Config(
                "room furniture densities must be in [0, 100] per 10 m and the clearance in \
                 [0, 2] m"
                    .into(),
            ));
        }
        let t = &self.trajectory;
        t.validate()?;
        let margin = path_margin(self.clearance_m);
        // The sway must stay well inside the walls: a metre of floor beside the clearance,
        // for furniture and so that the walls never fill the view.
        let need = t.sway_m + self.clearance_m + 1.0;
        if self.width_m.0 / 2.0 < need {
            return Err(SimError::Config(format!(
                "room width {} m is too narrow for a sideways sway of {} m: the walls must be \
                 at least {need} m from the room's axis (sway + clearance + 1 m)",
                self.width_m.0, t.sway_m
            )));
        }
        let top = t.height_m.1 + t.bob_m + margin;
        if self.ceiling_m.0 < top {
            return Err(SimError::Config(format!(
                "ceiling height {} m is too low for a camera up to {} m high with a bob of {} m: \
                 at least {top} m is needed",
                self.ceiling_m.0, t.height_m.1, t.bob_m
            )));
        }
        if self.ahead_m.0 < margin {
            return Err(SimError::Config(format!(
                "free floor ahead {} m is less than the path's margin of {margin} m",
                self.ahead_m.0
            )));
        }
        Ok(())
    }
}

/// The shell shared by all rooms of a suite: walls at `y_right < y_left`, ceiling height.
#[derive(Debug, Clone, Copy)]
struct Shell {
    y_right: f64,
    y_left: f64,
    ceiling: f64,
}

/// A texture from [`Texture::random`] with the mean reflectance drawn from `albedo` and the
/// contrast scaled by `contrast`.
fn surface(rng: &mut impl Rng, scale: f64, albedo: (f64, f64), contrast: f64) -> Texture {
    let t = Texture::random(rng, scale);
    Texture {
        albedo: pick(rng, albedo),
        contrast: t.contrast * contrast,
        ..t
    }
}

/// Paint: light, faint and coarse, no checker.
fn wall_paint(rng: &mut impl Rng) -> Texture {
    Texture {
        checker_weight: 0.0,
        ..surface(rng, 2.0, (0.45, 0.8), 0.3)
    }
}

fn slab(min: Vec3, max: Vec3, texture: Texture) -> Object {
    Object {
        shape: Shape::Aabb { min, max },
        texture,
    }
}

/// Adds `parts` (one piece of furniture) if the box around all of them keeps the path clear.
fn place(objects: &mut Vec<Object>, parts: Vec<Object>, path: &[Vec3], clearance: f64) -> bool {
    let Some((min, max)) = parts.iter().map(|o| o.shape.bounds()).reduce(|a, b| {
        (
            Vec3::new(a.0.x.min(b.0.x), a.0.y.min(b.0.y), a.0.z.min(b.0.z)),
            Vec3::new(a.1.x.max(b.1.x), a.1.y.max(b.1.y), a.1.z.max(b.1.z)),
        )
    }) else {
        return false;
    };
    if clear_of_path(&Shape::Aabb { min, max }, path, clearance) {
        objects.extend(parts);
        true
    } else {
        false
    }
}

/// A table whose top is `size` (x, y) at `(x, y)`: a top and four legs.
fn table(rng: &mut impl Rng, x: f64, y: f64, size: (f64, f64)) -> Vec<Object> {
    let height = pick(rng, (0.70, 0.76));
    let top = surface(rng, 0.25, (0.25, 0.75), 1.0);
    let metal = surface(rng, 0.1, (0.08, 0.3), 0.5);
    let (hx, hy) = (size.0 / 2.0, size.1 / 2.0);
    let mut parts = vec![slab(
        Vec3::new(x - hx, y - hy, height - 0.03),
        Vec3::new(x + hx, y + hy, height),
        top,
    )];
    for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
        let (lx, ly) = (x + sx * (hx - 0.06), y + sy * (hy - 0.06));
        parts.push(slab(
            Vec3::new(lx - 0.025, ly - 0.025, 0.0),
            Vec3::new(lx + 0.025, ly + 0.025, height - 0.03),
            metal,
        ));
    }
    // Things on the table (a screen, a stack of paper): small, finely textured edges.
    for _ in 0..rng.random_range(0..3u32) {
        let (w, d, h) = (
            pick(rng, (0.1, 0.6)),
            pick(rng, (0.05, 0.4)),
            pick(rng, (0.02, 0.4)),
        );
        let cx = x + pick(rng, (-(hx - w / 2.0).max(0.0), (hx - w / 2.0).max(0.0)));
        let cy = y + pick(rng, (-(hy - d / 2.0).max(0.0), (hy - d / 2.0).max(0.0)));
        parts.push(slab(
            Vec3::new(cx - w / 2.0, cy - d / 2.0, height),
            Vec3::new(cx + w / 2.0, cy + d / 2.0, height + h),
            surface(rng, 0.08, (0.05, 0.8), 1.0),
        ));
    }
    parts
}

/// A bookcase of `length` along x at `x`, its back against the wall at `wall` (`inward`: +1
/// for the right wall, −1 for the left): sides, top, plinth, back, shelf boards and blocks
/// of books on them.
fn shelf(rng: &mut impl Rng, x: f64, wall: f64, inward: f64, length: f64) -> Vec<Object> {
    let depth = pick(rng, (0.3, 0.45));
    let height = pick(rng, (1.2, 2.2));
    let wood = surface(rng, 0.2, (0.2, 0.7), 1.0);
    let board = 0.02;
    let (x0, x1) = (x - length / 2.0, x + length / 2.0);
    // y extent of a layer from `a` to `b` metres out from the wall.
    let across = |a: f64, b: f64| {
        let (p, q) = (wall + inward * a, wall + inward * b);
        (p.min(q), p.max(q))
    };
    let (y0, y1) = across(0.0, depth);
    let mut parts = vec![
        slab(
            Vec3::new(x0, y0, 0.0),
            Vec3::new(x0 + board, y1, height),
            wood,
        ),
        slab(
            Vec3::new(x1 - board, y0, 0.0),
            Vec3::new(x1, y1, height),
            wood,
        ),
        slab(
            Vec3::new(x0, y0, height - board),
            Vec3::new(x1, y1, height),
            wood,
        ),
        slab(Vec3::new(x0, y0, 0.0), Vec3::new(x1, y1, 0.08), wood),
    ];
    let (b0, b1) = across(0.0, board);
    parts.push(slab(
        Vec3::new(x0, b0, 0.0),
        Vec3::new(x1, b1, height),
        wood,
    ));
    let spacing = pick(rng, (0.3, 0.4));
    let mut z = 0.08;
    while z + spacing < height - board {
        if z > 0.08 {
            parts.push(slab(
                Vec3::new(x0 + board, y0, z - board),
                Vec3::new(x1 - board, y1, z),
                wood,
            ));
        }
        let mut bx = x0 + board + pick(rng, (0.0, 0.2));
        while bx < x1 - board - 0.1 {
            let w = pick(rng, (0.1, 0.45)).min(x1 - board - bx);
            if rng.random_bool(0.7) {
                let h = pick(rng, (0.5, 0.9)) * (spacing - board);
                let (c0, c1) = across(board, pick(rng, (0.6, 0.95)) * depth);
                // Spines: a fine checker or noise, high contrast.
                parts.push(slab(
                    Vec3::new(bx, c0, z),
                    Vec3::new(bx + w, c1, z + h),
                    surface(rng, 0.04, (0.05, 0.8), 1.0),
                ));
            }
            bx += w + pick(rng, (0.0, 0.15));
        }
        z += spacing;
    }
    parts
}

/// A box on the floor at `(x, y)`, sometimes with a smaller one on top.
fn floor_box(rng: &mut impl Rng, x: f64, y: f64, size: f64) -> Vec<Object> {
    let mut parts = Vec::new();
    let (mut s, mut z) = (size, 0.0);
    loop {
        let e = Vec3::new(
            s * pick(rng, (0.6, 1.0)),
            s * pick(rng, (0.6, 1.0)),
            s * pick(rng, (0.5, 1.0)),
        );
        let min = Vec3::new(x - e.x / 2.0, y - e.y / 2.0, z);
        parts.push(slab(min, min + e, surface(rng, 0.12, (0.15, 0.6), 1.0)));
        if !rng.random_bool(0.3) || parts.len() == 3 {
            return parts;
        }
        z += e.z;
        s *= 0.7;
    }
}

/// A board on a wall whose surface is the plane `axis` = `wall` (0: x, 1: y), facing
/// `inward`, centred at `(along, z)` on it: a poster (fine, high-contrast print) or a
/// whiteboard in a frame, a little proud of the wall.
fn wall_board(
    rng: &mut impl Rng,
    axis: usize,
    wall: f64,
    inward: f64,
    along: f64,
    z: f64,
    size: (f64, f64),
) -> Vec<Object> {
    let proud = pick(rng, (0.01, 0.03));
    let rect = |half_w: f64, half_h: f64, depth: f64, texture: Texture| {
        let (p, q) = (wall, wall + inward * depth);
        let (n0, n1) = (p.min(q), p.max(q));
        let (min, max) = if axis == 0 {
            (
                Vec3::new(n0, along - half_w, z - half_h),
                Vec3::new(n1, along + half_w, z + half_h),
            )
        } else {
            (
                Vec3::new(along - half_w, n0, z - half_h),
                Vec3::new(along + half_w, n1, z + half_h),
            )
        };
        slab(min, max, texture)
    };
    let (hw, hh) = (size.0 / 2.0, size.1 / 2.0);
    if rng.random_bool(0.6) {
        vec![rect(hw, hh, proud, surface(rng, 0.06, (0.2, 0.8), 1.0))]
    } else {
        let frame = surface(rng, 0.1, (0.25, 0.5), 0.3);
        let white = surface(rng, 0.3, (0.75, 0.9), 0.15);
        vec![
            rect(hw + 0.03, hh + 0.03, proud * 0.6, frame),
            rect(hw, hh, proud, white),
        ]
    }
}

impl Scene {
    /// A random suite of office rooms around `trajectory`'s path over `[0, duration]`
    /// seconds.
    pub fn random_room(
        config: &RoomConfig,
        trajectory: &Trajectory,
        duration: f64,
        rng: &mut impl Rng,
    ) -> Result<Self, SimError> {
        config.validate()?;
        let clearance = config.clearance_m;
        let margin = path_margin(clearance);
        let sway = config.trajectory.sway_m;
        let path = trajectory.samples(duration, 0.05);
        let (first, last) = match (path.first(), path.last()) {
            (Some(a), Some(b)) => (a.x, b.x),
            _ => (0.0, 0.0),
        };
        let width = pick(rng, config.width_m);
        let ceiling = pick(rng, config.ceiling_m);
        // The room's axis is off the path's by a little, so the camera is not always centred.
        let slack = (width / 2.0 - sway - clearance - 1.0).max(0.0) * 0.5;
        let axis = pick(rng, (-slack, slack));
        let shell = Shell {
            y_right: axis - width / 2.0,
            y_left: axis + width / 2.0,
            ceiling,
        };
        let x_start = first - margin - pick(rng, (0.2, 1.5));
        let x_end = last + pick(rng, config.ahead_m);
        // Partitions only where the path crosses them, and none within a metre and a half of
        // the far wall.
        let mut walls = vec![x_start];
        loop {
            let next = walls[walls.len() - 1] + pick(rng, config.room_length_m);
            if next + WALL + margin >= last || next + WALL + 1.5 >= x_end {
                break;
            }
            walls.push(next);
        }
        walls.push(x_end);

        // Tiles or carpet: finer than the walls, calmer than the furniture.
        let floor = surface(rng, 0.5, (0.2, 0.6), 0.6);
        let mut ceiling_tiles = surface(rng, 1.0, (0.6, 0.8), 0.25);
        // A suspended ceiling's 0.6 m grid.
        ceiling_tiles.checker_period = 1.2;
        ceiling_tiles.checker_weight = 0.6;
        let light = surface(rng, 0.3, (0.9, 0.97), 0.05);

        let mut objects = Vec::new();
        let (yr, yl, top) = (shell.y_right, shell.y_left, shell.ceiling + WALL);
        // The wall behind the start and the one beyond the end.
        let paint = wall_paint(rng);
        objects.push(slab(
            Vec3::new(x_start - WALL, yr - WALL, -WALL),
            Vec3::new(x_start, yl + WALL, top),
            paint,
        ));
        objects.push(slab(
            Vec3::new(x_end, yr - WALL, -WALL),
            Vec3::new(x_end + WALL, yl + WALL, top),
            paint,
        ));
        for k in 0..walls.len() - 1 {
            let (b0, b1) = (walls[k], walls[k + 1]);
            // The free floor of this room (a partition occupies [b, b + WALL]).
            let x0 = if k == 0 { b0 } else { b0 + WALL };
            let paint = wall_paint(rng);
            objects.push(slab(
                Vec3::new(b0 - WALL, yl, -WALL),
                Vec3::new(b1 + WALL, yl + WALL, top),
                paint,
            ));
            objects.push(slab(
                Vec3::new(b0 - WALL, yr - WALL, -WALL),
                Vec3::new(b1 + WALL, yr, top),
                paint,
            ));
            objects.push(slab(
                Vec3::new(b0 - WALL, yr - WALL, ceiling),
                Vec3::new(b1 + WALL, yl + WALL, top),
                ceiling_tiles,
            ));
            if k > 0 {
                partition(&mut objects, &path, b0, shell, clearance, paint);
            }
            lights(&mut objects, &path, (x0, b1), shell, clearance, light);
            furnish(rng, &mut objects, &path, config, (x0, b1), shell);
        }
        // Boards on the far wall, facing the camera.
        for _ in 0..rng.random_range(0..3u32) {
            let size = (pick(rng, (0.5, 1.6)), pick(rng, (0.4, 1.2)));
            let along = pick(rng, (yr + size.0 / 2.0 + 0.1, yl - size.0 / 2.0 - 0.1));
            let z = pick(rng, (1.0, 1.8)).min(ceiling - size.1 / 2.0 - 0.1);
            let parts = wall_board(rng, 0, x_end, -1.0, along, z, size);
            place(&mut objects, parts, &path, clearance);
        }

        let mut scene = Scene::new(objects, Some(floor));
        let azimuth = rng.random_range(0.0..std::f64::consts::TAU);
        let elevation = rng.random_range(65f64..85.0).to_radians();
        scene.sun = Vec3::new(
            elevation.cos() * azimuth.cos(),
            elevation.cos() * azimuth.sin(),
            elevation.sin(),
        );
        scene.ambient = rng.random_range(0.5..0.7);
        // Aligned doorways can show several rooms at once: nothing of the suite is culled.
        scene.view_range_m = (x_end - x_start) + width + ceiling;
        Ok(scene)
    }
}

/// The partition at `x` (occupying `[x, x + WALL]`), with a doorway around the path where it
/// crosses: two jambs and a lintel, each left out where there is no room for it.
fn partition(
    objects: &mut Vec<Object>,
    path: &[Vec3],
    x: f64,
    shell: Shell,
    clearance: f64,
    paint: Texture,
) {
    let margin = path_margin(clearance);
    let near = path
        .iter()
        .filter(|p| p.x >= x - margin && p.x <= x + WALL + margin);
    let (mut lo, mut hi, mut up) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    for p in near {
        lo = lo.min(p.y);
        hi = hi.max(p.y);
        up = up.max(p.z);
    }
    if !lo.is_finite() {
        return;
    }
    let (door_right, door_left) = (lo - margin - 0.1, hi + margin + 0.1);
    let door_top = (up + margin + 0.1).max(2.1);
    let (yr, yl, top) = (shell.y_right, shell.y_left, shell.ceiling + WALL);
    let mut pieces = Vec::new();
    if door_right > yr {
        pieces.push((
            Vec3::new(x, yr - WALL, -WALL),
            Vec3::new(x + WALL, door_right, top),
        ));
    }
    if door_left < yl {
        pieces.push((
            Vec3::new(x, door_left, -WALL),
            Vec3::new(x + WALL, yl + WALL, top),
        ));
    }
    if door_top < shell.ceiling {
        pieces.push((
            Vec3::new(x, door_right.max(yr - WALL), door_top),
            Vec3::new(x + WALL, door_left.min(yl + WALL), top),
        ));
    }
    for (min, max) in pieces {
        let piece = slab(min, max, paint);
        // Clear by construction; the check keeps it so if the margins above ever change.
        if clear_of_path(&piece.shape, path, clearance) {
            objects.push(piece);
        }
    }
}

/// Ceiling light panels over the room `xs`: one row, or two in a wide room.
fn lights(
    objects: &mut Vec<Object>,
    path: &[Vec3],
    (x0, x1): (f64, f64),
    shell: Shell,
    clearance: f64,
    texture: Texture,
) {
    let width = shell.y_left - shell.y_right;
    let centre = (shell.y_left + shell.y_right) / 2.0;
    let rows: &[f64] = if width < 6.0 { &[0.0] } else { &[-0.25, 0.25] };
    let mut x = x0 + 1.0;
    while x + 0.6 < x1 {
        for r in rows {
            let y = centre + r * width;
            let panel = slab(
                Vec3::new(x - 0.6, y - 0.3, shell.ceiling - 0.02),
                Vec3::new(x + 0.6, y + 0.3, shell.ceiling),
                texture,
            );
            if clear_of_path(&panel.shape, path, clearance) {
                objects.push(panel);
            }
        }
        x += 2.4;
    }
}

/// Tables, shelves, boxes and wall boards in the room `xs`, each kept clear of the path (a
/// few tries each; a narrow room simply gets less).
fn furnish(
    rng: &mut impl Rng,
    objects: &mut Vec<Object>,
    path: &[Vec3],
    config: &RoomConfig,
    (x0, x1): (f64, f64),
    shell: Shell,
) {
    let clearance = config.clearance_m;
    let count = |per_10m: f64| (per_10m * (x1 - x0) / 10.0).round() as usize;
    let (yr, yl) = (shell.y_right + 0.05, shell.y_left - 0.05);
    let within = |lo: f64, hi: f64, half: f64| (lo + half, (hi - half).max(lo + half));
    for _ in 0..count(config.tables_per_10m) {
        for _ in 0..8 {
            let mut size = (pick(rng, (0.8, 1.8)), pick(rng, (0.6, 0.9)));
            if rng.random_bool(0.5) {
                size = (size.1, size.0);
            }
            let x = pick(rng, within(x0, x1, size.0 / 2.0 + 0.05));
            let y = pick(rng, within(yr, yl, size.1 / 2.0));
            if place(objects, table(rng, x, y, size), path, clearance) {
                break;
            }
        }
    }
    for _ in 0..count(config.shelves_per_10m) {
        for _ in 0..8 {
            let length = pick(rng, (0.8, 2.0)).min(x1 - x0 - 0.1);
            let x = pick(rng, within(x0, x1, length / 2.0 + 0.05));
            let (wall, inward) = if rng.random_bool(0.5) {
                (shell.y_left, -1.0)
            } else {
                (shell.y_right, 1.0)
            };
            if place(
                objects,
                shelf(rng, x, wall, inward, length),
                path,
                clearance,
            ) {
                break;
            }
        }
    }
    for _ in 0..count(config.boxes_per_10m) {
        for _ in 0..8 {
            let size = pick(rng, (0.25, 0.8));
            let x = pick(rng, within(x0, x1, size / 2.0));
            let y = pick(rng, within(yr, yl, size / 2.0));
            if place(objects, floor_box(rng, x, y, size), path, clearance) {
                break;
            }
        }
    }
    for _ in 0..count(config.boards_per_10m) {
        for _ in 0..8 {
            let size = (pick(rng, (0.5, 1.6)), pick(rng, (0.4, 1.2)));
            let along = pick(rng, within(x0, x1, size.0 / 2.0 + 0.05));
            let z = pick(rng, (1.0, 1.8)).min(shell.ceiling - size.1 / 2.0 - 0.1);
            let (wall, inward) = if rng.random_bool(0.5) {
                (shell.y_left, -1.0)
            } else {
                (shell.y_right, 1.0)
            };
            let parts = wall_board(rng, 1, wall, inward, along, z, size);
            if place(objects, parts, path, clearance) {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::camera::CameraConfig;
    use crate::sim::render::{Frame, Renderer};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn room(seed: u64, duration: f64) -> (Trajectory, Scene) {
        let config = RoomConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let tr = Trajectory::random(&config.trajectory, &mut rng).unwrap();
        let scene = Scene::random_room(&config, &tr, duration, &mut rng).unwrap();
        (tr, scene)
    }

    #[test]
    fn room_keeps_the_path_clear_and_is_furnished() {
        let config = RoomConfig::default();
        for seed in [1, 2, 3] {
            let duration = 30.0;
            let (tr, scene) = room(seed, duration);
            // Walls, ceilings, partitions and at least some furniture of every kind.
            assert!(
                scene.objects().len() > 60,
                "seed {seed}: {} objects",
                scene.objects().len()
            );
            for i in 0..=(duration / 0.01) as usize {
                let p = tr.position(i as f64 * 0.01);
                for o in scene.objects() {
                    assert!(
                        o.shape.distance(p) >= config.clearance_m,
                        "seed {seed}: {:?} is {} m from the path at {p:?}",
                        o.shape,
                        o.shape.distance(p)
                    );
                }
            }
        }
    }

    #[test]
    fn room_motion_is_a_walk_inside_the_walls() {
        let c = RoomConfig::default().trajectory;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let tr = Trajectory::random(&c, &mut rng).unwrap();
        for i in 0..=600 {
            let t = i as f64 * 0.05;
            let p = tr.position(t);
            let (v, _) = tr.rates(t);
            assert!((0.5..=1.2).contains(&v), "{v} m/s at {t} s");
            assert!((0.8..=1.7).contains(&p.z), "height {} m", p.z);
            assert!(p.y.abs() <= c.sway_m + 1e-9);
        }
    }

    /// Depths of every pixel of frames along a 3 s room walk at 64x48.
    fn depths(seed: u64) -> Vec<f32> {
        let (tr, scene) = room(seed, 3.0);
        let k = CameraConfig {
            width: 64,
            height: 48,
            hfov_deg: 74.8,
        }
        .intrinsics()
        .unwrap();
        let mut renderer = Renderer::new(k);
        let mut frame = Frame::new(&k);
        let mut all = Vec::new();
        for i in 0..=6 {
            renderer.render(&scene, &tr.pose(i as f64 * 0.5), &mut frame);
            assert!(frame.log.iter().all(|l| l.is_finite()));
            all.extend_from_slice(&frame.depth);
        }
        all
    }

    #[test]
    fn room_frames_have_indoor_depth_everywhere() {
        for seed in [0, 5, 8, 13] {
            let mut d = depths(seed);
            assert!(
                d.iter().all(|z| z.is_finite()),
                "seed {seed}: a ray left the room"
            );
            d.sort_by(f32::total_cmp);
            let median = d[d.len() / 2];
            let (near, far) = (d[0], d[d.len() - 1]);
            let inside = d.iter().filter(|&&z| (0.3..=8.0).contains(&z)).count();
            assert!(
                (1.0..=6.0).contains(&median),
                "seed {seed}: median {median}"
            );
            assert!(near >= 0.3 && far <= 15.0, "seed {seed}: {near}..{far} m");
            assert!(
                inside as f64 >= 0.9 * d.len() as f64,
                "seed {seed}: {inside} of {} in 0.3–8 m",
                d.len()
            );
        }
    }

    #[test]
    fn bad_room_options_are_errors() {
        let base = RoomConfig::default();
        let narrow = RoomConfig {
            width_m: (2.0, 8.0),
            ..base
        };
        let low = RoomConfig {
            ceiling_m: (1.8, 3.0),
            ..base
        };
        let unordered = RoomConfig {
            room_length_m: (8.0, 4.0),
            ..base
        };
        let crowded = RoomConfig {
            tables_per_10m: -1.0,
            ..base
        };
        let swaying = RoomConfig {
            trajectory: TrajectoryConfig {
                sway_m: 3.0,
                ..base.trajectory
            },
            ..base
        };
        let no_floor_ahead = RoomConfig {
            ahead_m: (0.1, 3.0),
            ..base
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tr = Trajectory::random(&base.trajectory, &mut rng).unwrap();
        for (what, c) in [
            ("room width", narrow),
            ("ceiling", low),
            ("room length", unordered),
            ("densities", crowded),
            ("sway", swaying),
            ("free floor ahead", no_floor_ahead),
        ] {
            match Scene::random_room(&c, &tr, 2.0, &mut rng) {
                Err(SimError::Config(m)) => assert!(m.contains(what), "{what}: {m}"),
                other => panic!("{what}: {other:?}"),
            }
        }
        assert!(base.validate().is_ok());
    }
}
