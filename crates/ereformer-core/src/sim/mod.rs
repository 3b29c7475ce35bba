//! Labelled event data from procedural scenes: an event camera moving through a street or
//! office rooms, written as MCAP files laid out like MVSEC's recordings (`ereformer simulate`).
//!
//! No trained EReFormer weights are public and MVSEC/DENSE cannot be fetched everywhere, so
//! the trainer needs data it can make itself: events with dense, exact depth at the bin
//! stamps. Everything follows from one seed ([`SimConfig::seed`]); the same config gives the
//! same bytes.
//!
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! use ereformer_core::sim::{simulate, SimConfig};
//! let mut config = SimConfig { seed: 7, duration_s: 2.0, ..Default::default() };
//! config.camera.width = 128;
//! config.camera.height = 96;
//! let summary = simulate(&config, "seq.mcap".as_ref(), false, &mut |_| {}, &AtomicBool::new(false))?;
//! println!("{} events, {} depth maps", summary.events, summary.depth_frames);
//! # Ok::<(), ereformer_core::sim::SimError>(())
//! ```
//!
//! # The world and the camera ([`scene`], [`trajectory`], [`camera`], [`render`])
//!
//! A street: a textured ground plane, buildings (boxes) on both sides 5–14 m from its axis,
//! boxes and spheres in it (some floating), the sky beyond (no depth). The camera drives
//! down the street with all six degrees of freedom moving: forward speed varying around
//! `speed`, sideways sway, bobbing, yaw (half of it following the direction of travel),
//! pitch and roll, each a sum of three random sinusoids of 0.05–0.4 Hz (smooth, bounded, and
//! the rates of a vehicle or a hand-held camera). Objects are placed clear of the path, so
//! the nearest geometry is the ground 2–3 m below and depths run from ~2 m to beyond 80 m.
//!
//! Or ([`room`], [`SceneKind::Room`]) a suite of office rooms closed on every side (no sky: a
//! depth at every pixel), with tables, bookcases, boxes and boards on the walls, lit from
//! above; the camera walks (0.8 m/s, 0.9–1.6 m high, a quarter of the street's sway) and
//! depths run from ~0.8 m to ~8 m. [`SceneKind::Mixed`] makes a room of odd seeds and a street
//! of even ones.
//!
//! The camera is an ideal pinhole in REP 103's optical frame (x right, y down, z forward),
//! one ray per pixel centre, default 346x260 with MVSEC's DAVIS346 field of view (fx ≈ 226);
//! other sizes keep the field of view. Depth maps store z-depth (along the optical axis,
//! as MVSEC's do), `32FC1` metres, **NaN where a ray meets no geometry** (the sky): MVSEC's
//! `depth_image_raw` marks pixels without ground truth the same way, and the evaluator and
//! the training loss mask non-finite targets. Poses are the camera's optical frame in the
//! world (REP 103: x forward along the street, y left, z up, ground at z = 0).
//!
//! Textures mix value-noise fBm (five octaves over a factor of 16 in wavelength) and
//! checkers, so edges exist at every scale the camera sees; each octave fades out as it
//! approaches the pixel footprint, so distant surfaces do not alias into flicker (which an
//! event camera would turn into noise no real recording has). Light is a sun plus ambient
//! (no shadows): brightness changes come only from motion, as in a static scene under
//! daylight.
//!
//! # The event model ([`sensor`])
//!
//! ESIM's (Rebecq et al., CoRL 2018): each pixel compares its log intensity
//! `ln(I + 0.01)` with a reference; a change of one contrast threshold fires an event and
//! moves the reference by that threshold. Between rendered frames the log intensity is
//! interpolated linearly, and the crossing times with it, so events have µs times even though
//! frames are ~1 ms apart; a change over several thresholds fires several events spread
//! over the interval. Defaults and why:
//! - thresholds C+ = C− = 0.2 with a per-pixel spread σ = 0.03: typical DAVIS values, and
//!   ESIM's and v2e's defaults; the spread is the fixed-pattern mismatch that makes real
//!   event streams less regular than a threshold grid;
//! - refractory period 100 µs: DAVIS346 pixels' order of magnitude; a crossing inside it is
//!   lost (the reference still moves on, as a pixel held in reset comes out of it at the
//!   current brightness);
//! - no background noise and no hot pixels unless asked (`noise_hz`, `hot_pixels`): clean
//!   labels first, realism as an augmentation;
//! - frames at an adaptive rate, such that no image point moves more than
//!   `max_pixel_shift` = 1 px between frames (bounded from the camera's speed, angular rate
//!   and the nearest depth of the last frame), within 0.05–5 ms; or a fixed `render_hz`.
//!
//! # The file ([`recording`])
//!
//! MVSEC's topics: `dvs_msgs/EventArray` on `/davis/left/events` (one message per 1 ms of
//! events, stamped with its last event), `sensor_msgs/Image` `32FC1` on
//! `/davis/left/depth_image_raw` at 20 Hz (the paper's 50 ms bins; the first at time 0),
//! `geometry_msgs/PoseStamped` on `/davis/left/pose` at the depth stamps. ROS 1 encoding by
//! default (like MVSEC's bags converted to MCAP), CDR with the ROS 2 profile. Simulated time
//! 0 is 2020-09-13T12:26:40Z. A Metadata record `ereformer_sim` holds the intrinsics, the
//! world (`scene`: `street` or `room`) and the whole config as JSON.

pub mod camera;
pub mod geometry;
pub mod recording;
pub mod render;
pub mod room;
pub mod scene;
pub mod sensor;
mod sequence;
pub mod texture;
pub mod trajectory;

use std::path::PathBuf;

pub use camera::{CameraConfig, Intrinsics, Pose};
pub use recording::{RecordingConfig, RosProfile};
pub use room::RoomConfig;
pub use scene::SceneConfig;
pub use sensor::SensorConfig;
pub use sequence::{
    sequence_file_name, simulate, simulate_sequences, FrameTiming, SceneKind, SimConfig,
    SimProgress, SimSummary,
};
pub use trajectory::TrajectoryConfig;

use crate::atomic::AtomicError;
use crate::output::OutputError;

/// Why a simulation could not run or be written.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("simulation options: {0}")]
    Config(String),
    #[error("{path}: mcap: {source}")]
    Mcap {
        path: PathBuf,
        #[source]
        source: ::mcap::McapError,
    },
    #[error(transparent)]
    Output(#[from] OutputError),
    #[error(transparent)]
    Atomic(#[from] AtomicError),
}
