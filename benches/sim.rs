//! Simulator throughput: one rendered frame (ray casting) and one event-generation step, at
//! the DAVIS346 size and at a small training size, on a street 5 s into a sequence.
//!
//! `cargo bench -p ereformer-core --bench sim -- --warm-up-time 1 --measurement-time 3`
//! (whole sequences: `ereformer simulate --duration 10 --resolution 128x96 -o /tmp/s.mcap`).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use ereformer_core::sim::camera::CameraConfig;
use ereformer_core::sim::render::{Frame, Renderer};
use ereformer_core::sim::scene::{Scene, SceneConfig};
use ereformer_core::sim::sensor::{EventSensor, SensorConfig};
use ereformer_core::sim::trajectory::{Trajectory, TrajectoryConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn sim(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let trajectory = Trajectory::random(&TrajectoryConfig::default(), &mut rng).unwrap();
    let scene = Scene::random(&SceneConfig::default(), &trajectory, 10.0, &mut rng).unwrap();
    let mut g = c.benchmark_group("sim");
    for (w, h) in [(346u32, 260u32), (128, 96)] {
        let k = CameraConfig {
            width: w,
            height: h,
            ..Default::default()
        }
        .intrinsics()
        .unwrap();
        let mut renderer = Renderer::new(k);
        let mut frame = Frame::new(&k);
        g.throughput(Throughput::Elements(k.pixels() as u64));
        let mut t = 5.0;
        g.bench_function(format!("render {w}x{h}"), |b| {
            b.iter(|| {
                t += 1e-3;
                renderer.render(&scene, &trajectory.pose(t), &mut frame);
            })
        });
        // Events between two frames 1 ms apart.
        let mut before = Frame::new(&k);
        renderer.render(&scene, &trajectory.pose(5.0), &mut before);
        renderer.render(&scene, &trajectory.pose(5.001), &mut frame);
        let mut sensor = EventSensor::new(&SensorConfig::default(), w, h, &mut rng).unwrap();
        let mut events = Vec::new();
        g.bench_function(format!("events {w}x{h}"), |b| {
            b.iter(|| {
                sensor.reset(&before.log);
                events.clear();
                sensor.step(5_000_000, 5_001_000, &frame.log, 1, &mut events);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, sim);
criterion_main!(benches);
