//! Binning and tensors against `shared/golden/tiny_events.safetensors`
//! (`shared/golden/README-events.md`): bins exactly, frame and histogram exactly, voxel
//! (raw, normalised) and time surface within |a − b| ≤ 1e-5 · max(1, |b|).

mod common;

use ereformer_core::binning::{Bin, Binner, BinningConfig, BinningMode};
use ereformer_core::events::Event;
use ereformer_core::tensors::{Crop, Representation, TensorBuilder, TensorOptions};
use safetensors::SafeTensors;

struct Golden {
    bytes: Vec<u8>,
}

impl Golden {
    fn load() -> Self {
        let bytes = std::fs::read(common::golden("tiny_events.safetensors")).expect("golden");
        Golden { bytes }
    }
    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("safetensors")
    }
    fn raw(&self, name: &str) -> (Vec<usize>, Vec<u8>) {
        let st = self.st();
        let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        (t.shape().to_vec(), t.data().to_vec())
    }
    fn i64s(&self, name: &str) -> Vec<i64> {
        let (_, d) = self.raw(name);
        d.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    fn u16s(&self, name: &str) -> Vec<u16> {
        let (_, d) = self.raw(name);
        d.chunks_exact(2)
            .map(|c| u16::from_le_bytes(c.try_into().unwrap()))
            .collect()
    }
    fn f32s(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let (s, d) = self.raw(name);
        (
            s,
            d.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        )
    }
    fn sensor(&self) -> (u32, u32) {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).expect("metadata");
        let m = meta.metadata().clone().expect("metadata map");
        (
            m["sensor_width"].parse().unwrap(),
            m["sensor_height"].parse().unwrap(),
        )
    }
    fn events(&self) -> Vec<Event> {
        let t = self.i64s("events.t");
        let x = self.u16s("events.x");
        let y = self.u16s("events.y");
        let (_, p) = self.raw("events.p");
        (0..t.len())
            .map(|i| Event {
                t: t[i],
                x: x[i],
                y: y[i],
                p: p[i],
            })
            .collect()
    }
    fn bins(&self) -> Vec<Bin> {
        let cfg = BinningConfig::new(BinningMode::Duration { us: 50_000 }, self.sensor());
        Binner::from_events(self.events(), cfg)
            .unwrap()
            .collect::<Result<Vec<_>, _>>()
            .unwrap()
    }
}

fn assert_close(name: &str, got: &[f32], want: &[f32], exact: bool) {
    assert_eq!(got.len(), want.len(), "{name}: length");
    let mut worst = (0.0f32, 0usize);
    for (i, (&a, &b)) in got.iter().zip(want).enumerate() {
        let tol = if exact { 0.0 } else { 1e-5 * b.abs().max(1.0) };
        let d = (a - b).abs();
        if d > tol && d > worst.0 {
            worst = (d, i);
        }
    }
    assert!(
        worst.0 == 0.0,
        "{name}: |diff| {} at {} (got {}, want {})",
        worst.0,
        worst.1,
        got[worst.1],
        want[worst.1]
    );
}

#[test]
fn bins_match_the_golden() {
    let g = Golden::load();
    let bins = g.bins();
    let start = g.i64s("bins.start_us");
    let end = g.i64s("bins.end_us");
    let n = g.i64s("bins.num_events");
    let dropped = g.i64s("bins.dropped_out_of_bounds");
    assert!(bins.len() >= start.len(), "{} bins", bins.len());
    for k in 0..start.len() {
        let b = &bins[k];
        assert_eq!((b.start_us, b.end_us), (start[k], end[k]), "bin {k}");
        assert_eq!(b.events.len() as i64, n[k], "bin {k} events");
        assert_eq!(
            b.dropped_out_of_bounds as i64, dropped[k],
            "bin {k} dropped"
        );
        assert_eq!(b.reset, k == 0);
    }
}

fn check(repr: &str, opts: TensorOptions, golden_name: &str, exact: bool) {
    let g = Golden::load();
    let bins = g.bins();
    let (shape, want) = g.f32s(golden_name);
    let frames = shape[0];
    let per = want.len() / frames;
    let mut b = TensorBuilder::new(repr.parse().unwrap(), g.sensor(), opts).unwrap();
    assert_eq!(b.output_shape().to_vec(), shape[1..].to_vec());
    for k in 0..frames {
        let t = b.build(&bins[k]);
        let got: Vec<f32> = t.iter().copied().collect();
        assert_close(
            &format!("{golden_name}[{k}]"),
            &got,
            &want[k * per..(k + 1) * per],
            exact,
        );
    }
}

#[test]
fn voxel_raw_matches() {
    let opts = TensorOptions {
        normalize_voxel: false,
        ..Default::default()
    };
    check("voxel:5", opts, "voxel5.raw", false);
}

#[test]
fn voxel_normalized_matches() {
    check(
        "voxel",
        TensorOptions::default(),
        "voxel5.normalized",
        false,
    );
}

#[test]
fn frame_matches_exactly() {
    check("frame", TensorOptions::default(), "frame", true);
}

#[test]
fn histogram_matches_exactly() {
    check("histogram", TensorOptions::default(), "histogram", true);
}

#[test]
fn time_surface_matches_with_memory_across_bins() {
    check(
        "time_surface",
        TensorOptions::default(),
        "time_surface",
        false,
    );
}

#[test]
fn mvsec_crop_of_a_placed_frame_matches() {
    // The golden frame is the top-left 64x96 of the reference's 33:257/121:345 crop of a
    // 260x346 canvas with the image placed at rows 33.., cols 121...
    let g = Golden::load();
    let (shape, want) = g.f32s("frame");
    let per = want.len() / shape[0];
    let (w, h) = g.sensor();
    let mut b = TensorBuilder::new(
        Representation::Frame,
        (346, 260),
        TensorOptions {
            crop: Some(Crop::MVSEC),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(b.output_shape(), [3, 224, 224]);
    for (k, bin) in g.bins().iter().take(shape[0]).enumerate() {
        let mut placed = bin.clone();
        placed.events = bin
            .events
            .iter()
            .map(|e| Event {
                x: e.x + 121,
                y: e.y + 33,
                ..*e
            })
            .collect();
        let t = b.build(&placed);
        let got: Vec<f32> = t
            .slice(ndarray::s![.., 0..h as usize, 0..w as usize])
            .iter()
            .copied()
            .collect();
        assert_close(
            &format!("cropped frame[{k}]"),
            &got,
            &want[k * per..(k + 1) * per],
            true,
        );
    }
}

#[test]
fn empty_bins_give_the_empty_step_and_resize_keeps_frame_binary() {
    let empty = Bin {
        end_us: 10,
        t_ref_us: 10,
        ..Default::default()
    };
    let mut f = TensorBuilder::new(
        Representation::Frame,
        (8, 4),
        TensorOptions {
            resize: Some((8, 16)),
            ..Default::default()
        },
    )
    .unwrap();
    let t = f.build(&Bin {
        events: vec![Event {
            t: 0,
            x: 1,
            y: 1,
            p: 0,
        }],
        ..empty.clone()
    });
    assert_eq!(t.shape(), &[3, 8, 16]);
    assert!(t.iter().all(|&v| v == 0.0 || v == 1.0));
    assert_eq!(t[[2, 2, 2]], 1.0);
    assert_eq!(t[[0, 2, 2]], 0.0);
    let e = f.build(&empty);
    assert!(e.iter().all(|&v| v == 1.0));
    let mut v =
        TensorBuilder::new("voxel:3".parse().unwrap(), (8, 4), TensorOptions::default()).unwrap();
    assert!(v.build(&empty).iter().all(|&x| x == 0.0));
    // The time surface decays over an empty bin and is cleared by a reset.
    let mut ts = TensorBuilder::new(
        Representation::TimeSurface,
        (8, 4),
        TensorOptions::default(),
    )
    .unwrap();
    let first = Bin {
        events: vec![Event {
            t: 0,
            x: 0,
            y: 0,
            p: 1,
        }],
        end_us: 50_000,
        t_ref_us: 50_000,
        reset: true,
        ..Default::default()
    };
    assert!((ts.build(&first)[[0, 0, 0]] - (-1.0f32).exp()).abs() < 1e-6);
    let next = Bin {
        start_us: 50_000,
        end_us: 100_000,
        t_ref_us: 100_000,
        ..Default::default()
    };
    assert!((ts.build(&next)[[0, 0, 0]] - (-2.0f32).exp()).abs() < 1e-6);
    let reset = Bin {
        reset: true,
        ..next
    };
    assert_eq!(ts.build(&reset)[[0, 0, 0]], 0.0);
    // A crop that does not fit is an error.
    assert!(TensorBuilder::new(
        Representation::Frame,
        (100, 100),
        TensorOptions {
            crop: Some(Crop::MVSEC),
            ..Default::default()
        }
    )
    .is_err());
}
