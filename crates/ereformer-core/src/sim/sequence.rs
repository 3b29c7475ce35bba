//! One simulated sequence end to end: seed → trajectory and world (a street or a room) →
//! frames → events, depth and poses → MCAP; and numbered sets of sequences.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::camera::CameraConfig;
use super::recording::{RecordingConfig, SequenceWriter};
use super::render::{Frame, Renderer};
use super::room::RoomConfig;
use super::scene::{Scene, SceneConfig};
use super::sensor::{EventSensor, SensorConfig};
use super::trajectory::{Trajectory, TrajectoryConfig};
use super::SimError;
use crate::atomic::PartialDir;

/// When frames are rendered.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrameTiming {
    /// A fixed render rate, Hz; `None` adapts the rate to the motion.
    pub render_hz: Option<f64>,
    /// Adaptive: the largest image motion between two frames, pixels. Crossing times are
    /// interpolated linearly between frames, which is exact while an edge moves less than a
    /// pixel; ESIM bounds its adaptive sampling the same way.
    pub max_pixel_shift: f64,
    /// Adaptive: bounds of the frame interval, µs.
    pub min_step_us: u32,
    pub max_step_us: u32,
}

impl Default for FrameTiming {
    fn default() -> Self {
        Self {
            render_hz: None,
            max_pixel_shift: 1.0,
            min_step_us: 50,
            max_step_us: 5000,
        }
    }
}

/// The kind of world a sequence is made in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneKind {
    /// Outdoors: [`SimConfig::scene`], with the motion of [`SimConfig::trajectory`].
    #[default]
    Street,
    /// Indoors: [`SimConfig::room`], with its own motion ([`RoomConfig::trajectory`]).
    Room,
    /// A room when the sequence's seed is odd, a street when it is even: a set (seeds SEED,
    /// SEED + 1, ...) alternates, and each sequence made again alone with its seed is the
    /// same kind.
    Mixed,
}

impl SceneKind {
    /// The world of the sequence with `seed` (never `Mixed`).
    pub fn for_seed(self, seed: u64) -> SceneKind {
        match self {
            SceneKind::Mixed if seed % 2 == 1 => SceneKind::Room,
            SceneKind::Mixed => SceneKind::Street,
            kind => kind,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            SceneKind::Street => "street",
            SceneKind::Room => "room",
            SceneKind::Mixed => "mixed",
        }
    }
}

/// Everything one sequence depends on: the same config gives the same bytes.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SimConfig {
    pub seed: u64,
    /// Simulated seconds.
    pub duration_s: f64,
    pub camera: CameraConfig,
    /// The street's motion.
    pub trajectory: TrajectoryConfig,
    /// The street.
    pub scene: SceneConfig,
    /// Which world: a street, a room, or by the seed's parity.
    pub scene_kind: SceneKind,
    /// The room, with its motion.
    pub room: RoomConfig,
    pub sensor: SensorConfig,
    pub timing: FrameTiming,
    pub recording: RecordingConfig,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            duration_s: 10.0,
            camera: CameraConfig::default(),
            trajectory: TrajectoryConfig::default(),
            scene: SceneConfig::default(),
            scene_kind: SceneKind::Street,
            room: RoomConfig::default(),
            sensor: SensorConfig::default(),
            timing: FrameTiming::default(),
            recording: RecordingConfig::default(),
        }
    }
}

impl SimConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.duration_s > 0.0 && self.duration_s <= 86_400.0) {
            return Err(SimError::Config(format!(
                "duration {} s is outside (0, 86400]",
                self.duration_s
            )));
        }
        let t = &self.timing;
        match t.render_hz {
            Some(hz) if !(hz > 0.0 && hz <= 1e6) => {
                return Err(SimError::Config(format!(
                    "render rate {hz} Hz is outside (0, 1e6]"
                )))
            }
            _ => {}
        }
        if !(t.max_pixel_shift > 0.0 && t.max_pixel_shift.is_finite())
            || t.min_step_us == 0
            || t.min_step_us > t.max_step_us
        {
            return Err(SimError::Config(
                "frame timing: the pixel shift must be positive and 0 < min step <= max step"
                    .into(),
            ));
        }
        self.camera.intrinsics()?;
        // Only the worlds this config can make: a street's options need not suit a room.
        if self.scene_kind != SceneKind::Room {
            self.trajectory.validate()?;
            self.scene.validate()?;
        }
        if self.scene_kind != SceneKind::Street {
            self.room.validate()?;
        }
        self.sensor
            .validate(self.camera.width as usize * self.camera.height as usize)?;
        self.recording.validate()
    }
}

/// How far a run has come.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimProgress {
    /// 0-based sequence index and the number of sequences of the run.
    pub sequence: usize,
    pub sequences: usize,
    /// Simulated time reached and the sequence's length, µs.
    pub sim_us: i64,
    pub duration_us: i64,
    /// Events of this sequence so far.
    pub events: u64,
    pub frames: u64,
}

/// What a sequence produced, and how fast.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SimSummary {
    pub path: PathBuf,
    pub seed: u64,
    /// The world of this sequence (a street or a room, never mixed).
    pub scene: SceneKind,
    pub width: u32,
    pub height: u32,
    /// Simulated seconds written (less than asked for if interrupted).
    pub duration_s: f64,
    pub events: u64,
    pub on: u64,
    pub off: u64,
    pub event_messages: u64,
    pub depth_frames: u64,
    pub rendered_frames: u64,
    pub wall_s: f64,
    /// Events made per wall-clock second.
    pub events_per_wall_s: f64,
    /// Simulated seconds per wall-clock second.
    pub realtime_factor: f64,
    /// Events per simulated second (what a real sensor would stream).
    pub event_rate_hz: f64,
    pub interrupted: bool,
}

/// The interval to the next frame, µs.
fn next_step_us(
    config: &SimConfig,
    trajectory: &Trajectory,
    renderer: &Renderer,
    t_us: i64,
    min_depth: Option<f32>,
) -> i64 {
    let t = &config.timing;
    if let Some(hz) = t.render_hz {
        return ((1e6 / hz).round() as i64).max(1);
    }
    let k = renderer.intrinsics();
    let (v, w) = trajectory.rates(t_us as f64 * 1e-6);
    // The rates are for the coming millisecond; a quarter more covers their change over the
    // longest step (the motion's band ends at a few tenths of a Hz).
    let (v, w) = (v * 1.25, w * 1.25);
    let n = k.max_ray_norm();
    // Image motion, px/s, at most: rotation moves corner pixels n² times as fast as the
    // centre, translation moves a point at depth z by f·v·n/z.
    let z = min_depth.map_or(1e3, |z| z as f64).max(0.5);
    let flow = k.fx * (w * n * n + v * n / z);
    let step = if flow > 0.0 {
        t.max_pixel_shift / flow * 1e6
    } else {
        f64::INFINITY
    };
    step.clamp(t.min_step_us as f64, t.max_step_us as f64)
        .round() as i64
}

/// Simulates one sequence into the MCAP file `output`.
pub fn simulate(
    config: &SimConfig,
    output: &Path,
    force: bool,
    on_progress: &mut dyn FnMut(&SimProgress),
    cancel: &AtomicBool,
) -> Result<SimSummary, SimError> {
    simulate_one(config, output, force, (0, 1), on_progress, cancel)
}

fn simulate_one(
    config: &SimConfig,
    output: &Path,
    force: bool,
    (sequence, sequences): (usize, usize),
    on_progress: &mut dyn FnMut(&SimProgress),
    cancel: &AtomicBool,
) -> Result<SimSummary, SimError> {
    config.validate()?;
    let started = Instant::now();
    let kind = config.scene_kind.for_seed(config.seed);
    // What the file records is the world it holds, not `mixed`.
    let config = &SimConfig {
        scene_kind: kind,
        ..config.clone()
    };
    let k = config.camera.intrinsics()?;
    // One stream, drawn in a fixed order: the path, the world, then the pixels. The world
    // therefore does not depend on the resolution or the sensor options, only on the seed
    // and the motion and scene options.
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let (trajectory, scene) = match kind {
        SceneKind::Room => {
            let trajectory = Trajectory::random(&config.room.trajectory, &mut rng)?;
            let room = Scene::random_room(&config.room, &trajectory, config.duration_s, &mut rng)?;
            (trajectory, room)
        }
        SceneKind::Street | SceneKind::Mixed => {
            let trajectory = Trajectory::random(&config.trajectory, &mut rng)?;
            let street = Scene::random(&config.scene, &trajectory, config.duration_s, &mut rng)?;
            (trajectory, street)
        }
    };
    let mut sensor = EventSensor::new(&config.sensor, k.width, k.height, &mut rng)?;
    let metadata = metadata(config)?;
    let mut writer = SequenceWriter::create(
        output,
        force,
        &config.recording,
        k.width,
        k.height,
        metadata,
    )?;
    let mut renderer = Renderer::new(k);
    let mut frame = Frame::new(&k);
    let duration_us = (config.duration_s * 1e6).round() as i64;
    let depth_period_us = 1e6 / config.recording.depth_hz;
    let depth_stamp = |i: u64| (i as f64 * depth_period_us).round() as i64;

    let pose = trajectory.pose(0.0);
    renderer.render(&scene, &pose, &mut frame);
    sensor.reset(&frame.log);
    writer.write_depth(0, &frame.depth)?;
    writer.write_pose(0, &pose)?;
    let mut min_depth = frame.min_depth();
    let (mut t_us, mut next_depth, mut frames) = (0i64, 1u64, 1u64);
    let mut events = Vec::new();
    let mut interrupted = false;
    while t_us < duration_us {
        if cancel.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let depth_at = depth_stamp(next_depth);
        let step = next_step_us(config, &trajectory, &renderer, t_us, min_depth);
        let t1 = (t_us + step).min(depth_at).min(duration_us);
        let pose = trajectory.pose(t1 as f64 * 1e-6);
        renderer.render(&scene, &pose, &mut frame);
        events.clear();
        sensor.step(t_us, t1, &frame.log, frames, &mut events);
        writer.push_events(&events)?;
        if t1 == depth_at {
            writer.write_depth(t1, &frame.depth)?;
            writer.write_pose(t1, &pose)?;
            next_depth += 1;
        }
        min_depth = frame.min_depth();
        t_us = t1;
        frames += 1;
        if frames % 32 == 0 || t_us == duration_us {
            on_progress(&SimProgress {
                sequence,
                sequences,
                sim_us: t_us,
                duration_us,
                events: writer.counts().events,
                frames,
            });
        }
    }
    let (path, counts) = writer.finish()?;
    let wall_s = started.elapsed().as_secs_f64();
    let sim_s = t_us as f64 * 1e-6;
    Ok(SimSummary {
        path,
        seed: config.seed,
        scene: kind,
        width: k.width,
        height: k.height,
        duration_s: sim_s,
        events: counts.events,
        on: counts.on,
        off: counts.off,
        event_messages: counts.event_messages,
        depth_frames: counts.depth_frames,
        rendered_frames: frames,
        wall_s,
        events_per_wall_s: counts.events as f64 / wall_s.max(1e-9),
        realtime_factor: sim_s / wall_s.max(1e-9),
        event_rate_hz: if sim_s > 0.0 {
            counts.events as f64 / sim_s
        } else {
            0.0
        },
        interrupted,
    })
}

/// The file name of sequence `i` of a set.
pub fn sequence_file_name(i: usize) -> String {
    format!("seq_{i:04}.mcap")
}

/// Simulates `count` sequences into a new folder `dir` (numbered files, sequence `i` with
/// seed `config.seed + i`, so any one of them can be made again alone). The folder appears
/// when all are done; an interruption keeps the sequences finished before it.
pub fn simulate_sequences(
    config: &SimConfig,
    dir: &Path,
    count: usize,
    force: bool,
    on_progress: &mut dyn FnMut(&SimProgress),
    cancel: &AtomicBool,
) -> Result<Vec<SimSummary>, SimError> {
    config.validate()?;
    if count == 0 {
        return Err(SimError::Config("at least one sequence is needed".into()));
    }
    let staging = PartialDir::create(dir, force)?;
    let mut summaries = Vec::new();
    for i in 0..count {
        if cancel.load(Ordering::Relaxed) {
            break;
        }
        let mut c = config.clone();
        c.seed = config.seed.wrapping_add(i as u64);
        let path = staging.path().join(sequence_file_name(i));
        let mut s = simulate_one(&c, &path, false, (i, count), on_progress, cancel)?;
        s.path = dir.join(sequence_file_name(i));
        let interrupted = s.interrupted;
        summaries.push(s);
        if interrupted {
            break;
        }
    }
    staging.commit()?;
    Ok(summaries)
}

/// The MCAP metadata of a sequence: the intrinsics a trainer needs, and the whole config.
fn metadata(config: &SimConfig) -> Result<BTreeMap<String, String>, SimError> {
    let k = config.camera.intrinsics()?;
    let json = serde_json::to_string(config)
        .map_err(|e| SimError::Config(format!("config does not serialise: {e}")))?;
    Ok([
        ("seed", config.seed.to_string()),
        (
            "scene",
            config.scene_kind.for_seed(config.seed).as_str().to_owned(),
        ),
        ("width", k.width.to_string()),
        ("height", k.height.to_string()),
        ("fx", k.fx.to_string()),
        ("fy", k.fy.to_string()),
        ("cx", k.cx.to_string()),
        ("cy", k.cy.to_string()),
        (
            "depth",
            "z-depth in metres, NaN where no geometry".to_owned(),
        ),
        ("config", json),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mixed_is_a_room_for_odd_seeds() {
        let kinds: Vec<_> = (7..11).map(|s| SceneKind::Mixed.for_seed(s)).collect();
        use SceneKind::{Room, Street};
        assert_eq!(kinds, [Room, Street, Room, Street]);
        for seed in [0, 1, u64::MAX] {
            assert_eq!(SceneKind::Street.for_seed(seed), Street);
            assert_eq!(SceneKind::Room.for_seed(seed), Room);
        }
    }

    #[test]
    fn each_world_validates_only_its_own_options() {
        let mut c = SimConfig::default();
        c.room.width_m = (1.0, 2.0);
        assert!(c.validate().is_ok(), "a street ignores the room");
        c.scene_kind = SceneKind::Mixed;
        assert!(matches!(c.validate(), Err(SimError::Config(m)) if m.contains("room width")));
        c.room = RoomConfig::default();
        c.scene.clearance_m = -1.0;
        c.scene_kind = SceneKind::Room;
        assert!(c.validate().is_ok(), "a room ignores the street");
        c.scene_kind = SceneKind::Street;
        assert!(c.validate().is_err());
    }
}
