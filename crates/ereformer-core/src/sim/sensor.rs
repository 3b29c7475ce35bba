//! The event sensor: log-intensity frames in, events out, the way ESIM (Rebecq et al., CoRL
//! 2018) models a DVS pixel.
//!
//! Each pixel keeps the log intensity at its last event (the reference). Between two rendered
//! frames its log intensity is taken to change linearly; every time it moves a contrast
//! threshold away from the reference, the pixel fires at the interpolated crossing time and
//! the reference advances by one threshold, so a change over several thresholds gives several
//! events spread over the interval. Thresholds differ from pixel to pixel (drawn once from a
//! normal distribution: fixed-pattern mismatch of real sensors).
//!
//! Refractory period: a crossing within `refractory_us` of the pixel's previous event is not
//! emitted, but the reference still advances past it, as a real pixel held in reset comes out
//! of it at the current brightness; the change is lost, not delayed.
//!
//! Background activity: every pixel fires spontaneously at `noise_hz` (Poisson, random
//! polarity) and `hot_pixels` chosen pixels at `hot_pixel_hz`. These events obey the
//! refractory period but leave the reference alone (they carry no brightness change).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};
use rayon::prelude::*;

use super::SimError;
use crate::events::Event;

/// Contrast thresholds, refractory period and noise.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SensorConfig {
    /// Mean ON and OFF thresholds, log-intensity units. 0.2 is ESIM's and v2e's typical
    /// DAVIS value (a 22% brightness change per event).
    pub threshold_on: f64,
    pub threshold_off: f64,
    /// Pixel-to-pixel standard deviation of the thresholds (ESIM uses 0.03).
    pub threshold_sigma: f64,
    /// Thresholds are clamped to at least this (a near-zero threshold would fire without end).
    pub threshold_min: f64,
    /// Dead time after an event, µs (DAVIS346 pixels: tens to hundreds of µs).
    pub refractory_us: u32,
    /// Background activity per pixel, Hz (0 for none; DAVIS346 indoors: ~0.1–1 Hz).
    pub noise_hz: f64,
    /// Number of hot pixels and their rate, Hz.
    pub hot_pixels: u32,
    pub hot_pixel_hz: f64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            threshold_on: 0.2,
            threshold_off: 0.2,
            threshold_sigma: 0.03,
            threshold_min: 0.01,
            refractory_us: 100,
            noise_hz: 0.0,
            hot_pixels: 0,
            hot_pixel_hz: 100.0,
        }
    }
}

impl SensorConfig {
    pub fn validate(&self, pixels: usize) -> Result<(), SimError> {
        let finite = [
            self.threshold_on,
            self.threshold_off,
            self.threshold_sigma,
            self.threshold_min,
            self.noise_hz,
            self.hot_pixel_hz,
        ]
        .iter()
        .all(|v| v.is_finite());
        if !finite {
            return Err(SimError::Config("sensor options must be finite".into()));
        }
        if !(self.threshold_min > 0.0)
            || self.threshold_on < self.threshold_min
            || self.threshold_off < self.threshold_min
            || self.threshold_on > 10.0
            || self.threshold_off > 10.0
        {
            return Err(SimError::Config(format!(
                "contrast thresholds ({}, {}) must lie within [{}, 10]",
                self.threshold_on, self.threshold_off, self.threshold_min
            )));
        }
        if self.threshold_sigma < 0.0 || self.noise_hz < 0.0 || self.hot_pixel_hz < 0.0 {
            return Err(SimError::Config(
                "threshold spread and noise rates must not be negative".into(),
            ));
        }
        if self.noise_hz > 1e4 || self.hot_pixel_hz > 1e5 {
            return Err(SimError::Config(
                "noise rates above 10 kHz per pixel (100 kHz for hot pixels) are not a sensor"
                    .into(),
            ));
        }
        if self.hot_pixels as usize > pixels {
            return Err(SimError::Config(format!(
                "{} hot pixels requested on a sensor of {pixels} pixels",
                self.hot_pixels
            )));
        }
        Ok(())
    }
}

/// Per-pixel state and the event generation.
pub struct EventSensor {
    config: SensorConfig,
    width: usize,
    height: usize,
    threshold_on: Vec<f32>,
    threshold_off: Vec<f32>,
    reference: Vec<f32>,
    last: Vec<f32>,
    /// Time of the pixel's last event, µs; `i64::MIN` before the first.
    last_event: Vec<i64>,
    /// Hot pixels per row: their columns, sorted.
    hot: Vec<Vec<u32>>,
    noise_seed: u64,
    /// Events of one interval, per row (kept to reuse their allocations).
    rows: Vec<Vec<Event>>,
}

impl EventSensor {
    /// Draws the pixels' thresholds and hot pixels from `rng`; noise draws come from their own
    /// per-frame, per-row streams of `noise_seed`, so the output does not depend on threading.
    pub fn new(
        config: &SensorConfig,
        width: u32,
        height: u32,
        rng: &mut impl Rng,
    ) -> Result<Self, SimError> {
        let (w, h) = (width as usize, height as usize);
        config.validate(w * h)?;
        let draw = |mean: f64, rng: &mut dyn rand::RngCore| -> Result<Vec<f32>, SimError> {
            let normal = Normal::new(mean, config.threshold_sigma)
                .map_err(|e| SimError::Config(format!("threshold distribution: {e}")))?;
            Ok((0..w * h)
                .map(|_| normal.sample(rng).max(config.threshold_min) as f32)
                .collect())
        };
        let threshold_on = draw(config.threshold_on, &mut *rng)?;
        let threshold_off = draw(config.threshold_off, &mut *rng)?;
        let mut hot = vec![Vec::new(); h];
        let picks = rand::seq::index::sample(rng, w * h, config.hot_pixels as usize);
        for i in picks.iter() {
            hot[i / w].push((i % w) as u32);
        }
        for row in &mut hot {
            row.sort_unstable();
        }
        let noise_seed = rng.random();
        Ok(Self {
            config: *config,
            width: w,
            height: h,
            threshold_on,
            threshold_off,
            reference: vec![0.0; w * h],
            last: vec![0.0; w * h],
            last_event: vec![i64::MIN; w * h],
            hot,
            noise_seed,
            rows: vec![Vec::new(); h],
        })
    }

    /// Starts from a first frame: every pixel's reference is its current log intensity.
    pub fn reset(&mut self, log: &[f32]) {
        self.reference.copy_from_slice(log);
        self.last.copy_from_slice(log);
        self.last_event.fill(i64::MIN);
    }

    /// The events between the previous frame (at `t0_us`) and `log`, rendered at `t1_us`,
    /// appended to `out` sorted by time (then row, column). `frame` numbers the interval for
    /// the noise streams.
    pub fn step(&mut self, t0_us: i64, t1_us: i64, log: &[f32], frame: u64, out: &mut Vec<Event>) {
        let w = self.width;
        let dt = (t1_us - t0_us) as f64;
        let cfg = &self.config;
        let noisy = cfg.noise_hz > 0.0 || (cfg.hot_pixels > 0 && cfg.hot_pixel_hz > 0.0);
        let refractory = cfg.refractory_us as i64;
        let noise_seed = self.noise_seed;
        self.rows
            .par_iter_mut()
            .zip(self.reference.par_chunks_mut(w))
            .zip(self.last.par_chunks_mut(w))
            .zip(self.last_event.par_chunks_mut(w))
            .zip(log.par_chunks(w))
            .zip(self.threshold_on.par_chunks(w))
            .zip(self.threshold_off.par_chunks(w))
            .zip(self.hot.par_iter())
            .enumerate()
            .for_each(
                |(y, (((((((events, reference), last), last_event), now), on), off), hot))| {
                    events.clear();
                    let noise = if noisy {
                        row_noise(cfg, noise_seed, frame, y, w, hot, t0_us, dt)
                    } else {
                        Vec::new()
                    };
                    let mut noise_at = 0;
                    let mut pending: Vec<(i64, u8, bool)> = Vec::new();
                    for x in 0..w {
                        let (l0, l1) = (last[x], now[x]);
                        last[x] = l1;
                        pending.clear();
                        crossings(
                            &mut reference[x],
                            l0,
                            l1,
                            on[x],
                            off[x],
                            t0_us,
                            dt,
                            &mut pending,
                        );
                        let start = noise_at;
                        while noise_at < noise.len() && noise[noise_at].0 as usize == x {
                            noise_at += 1;
                        }
                        if noise_at > start {
                            pending.extend(
                                noise[start..noise_at]
                                    .iter()
                                    .map(|&(_, t, p)| (t, p, false)),
                            );
                            pending.sort_by_key(|e| e.0);
                        }
                        for &(t, p, _) in &pending {
                            if last_event[x] != i64::MIN && t - last_event[x] < refractory {
                                continue;
                            }
                            last_event[x] = t;
                            events.push(Event {
                                t,
                                x: x as u16,
                                y: y as u16,
                                p,
                            });
                        }
                    }
                },
            );
        let start = out.len();
        for row in &self.rows {
            out.extend_from_slice(row);
        }
        // Rows come in order and each row's pixels in column order: a stable sort by time
        // alone gives (time, row, column) order.
        out[start..].sort_by_key(|e| e.t);
        debug_assert!(self.height == self.rows.len());
    }
}

/// The threshold crossings of one pixel whose log intensity goes linearly from `l0` (at
/// `t0_us`) to `l1` (`dt` µs later), as `(t_us, polarity, true)`; advances `reference`.
#[allow(clippy::too_many_arguments)]
#[inline]
pub fn crossings(
    reference: &mut f32,
    l0: f32,
    l1: f32,
    on: f32,
    off: f32,
    t0_us: i64,
    dt: f64,
    out: &mut Vec<(i64, u8, bool)>,
) {
    let slope = (l1 - l0) as f64;
    let mut r = *reference;
    if l1 - r >= on {
        while l1 - r >= on {
            r += on;
            let frac = if slope > 0.0 {
                ((r - l0) as f64 / slope).clamp(0.0, 1.0)
            } else {
                1.0
            };
            out.push((t0_us + (frac * dt).round() as i64, 1, true));
        }
    } else if r - l1 >= off {
        while r - l1 >= off {
            r -= off;
            let frac = if slope < 0.0 {
                ((r - l0) as f64 / slope).clamp(0.0, 1.0)
            } else {
                1.0
            };
            out.push((t0_us + (frac * dt).round() as i64, 0, true));
        }
    }
    *reference = r;
}

/// Background and hot-pixel events of one row over one interval, as `(x, t_us, polarity)`
/// sorted by column then time.
#[allow(clippy::too_many_arguments)]
fn row_noise(
    cfg: &SensorConfig,
    seed: u64,
    frame: u64,
    y: usize,
    width: usize,
    hot: &[u32],
    t0_us: i64,
    dt: f64,
) -> Vec<(u32, i64, u8)> {
    // One stream per (frame, row): SplitMix64-style mixing keeps neighbouring streams apart.
    let mut key = seed
        ^ frame.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (y as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    key = (key ^ (key >> 31)).wrapping_mul(0x94d0_49bb_1331_11eb);
    let mut rng = ChaCha8Rng::seed_from_u64(key);
    let mut out = Vec::new();
    let draw =
        |rng: &mut ChaCha8Rng, lambda: f64, x: Option<u32>, out: &mut Vec<(u32, i64, u8)>| {
            if lambda <= 0.0 {
                return;
            }
            let n = match Poisson::new(lambda) {
                Ok(p) => p.sample(rng) as u64,
                Err(_) => 0,
            };
            for _ in 0..n {
                let x = x.unwrap_or_else(|| rng.random_range(0..width as u32));
                // (t0, t1]: the interval's own end belongs to it, its start to the one before.
                let t = t0_us + 1 + (rng.random::<f64>() * (dt - 1.0).max(0.0)).round() as i64;
                out.push((x, t, rng.random_bool(0.5) as u8));
            }
        };
    draw(
        &mut rng,
        cfg.noise_hz * width as f64 * dt * 1e-6,
        None,
        &mut out,
    );
    if cfg.hot_pixel_hz > 0.0 {
        for &x in hot {
            draw(&mut rng, cfg.hot_pixel_hz * dt * 1e-6, Some(x), &mut out);
        }
    }
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensor(config: SensorConfig, w: u32, h: u32) -> EventSensor {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        EventSensor::new(&config, w, h, &mut rng).unwrap()
    }

    fn exact(threshold: f64, refractory_us: u32) -> SensorConfig {
        SensorConfig {
            threshold_on: threshold,
            threshold_off: threshold,
            threshold_sigma: 0.0,
            refractory_us,
            ..Default::default()
        }
    }

    /// One pixel whose log intensity ramps from 0 by 1 every `us_per_unit` µs (negative:
    /// falling), frames every `frame_us`. Divisions keep the sampled values exact in binary.
    fn ramp(s: &mut EventSensor, us_per_unit: f64, until_us: i64, frame_us: i64) -> Vec<Event> {
        s.reset(&[0.0]);
        let mut out = Vec::new();
        let mut t = 0;
        let mut k = 0;
        while t < until_us {
            let t1 = (t + frame_us).min(until_us);
            let l = (t1 as f64 / us_per_unit) as f32;
            s.step(t, t1, &[l], k, &mut out);
            t = t1;
            k += 1;
        }
        out
    }

    #[test]
    fn linear_ramp_fires_at_the_interpolated_crossing_times() {
        // 1 log unit per second, threshold 0.25: events at 0.25, 0.5, 0.75 s although frames
        // come every 7 ms (none of those times is a frame time).
        let mut s = sensor(exact(0.25, 0), 1, 1);
        let ev = ramp(&mut s, 1e6, 900_000, 7_000);
        let times: Vec<i64> = ev.iter().map(|e| e.t).collect();
        assert_eq!(ev.len(), 3, "{times:?}");
        for (e, want) in ev.iter().zip([250_000, 500_000, 750_000]) {
            assert!((e.t - want).abs() <= 1, "{} vs {want}", e.t);
            assert_eq!(e.p, 1);
        }
        // Falling: OFF events.
        let mut s = sensor(exact(0.25, 0), 1, 1);
        let ev = ramp(&mut s, -1e6, 600_000, 7_000);
        let got: Vec<(u8, i64)> = ev.iter().map(|e| (e.p, (e.t + 5) / 10)).collect();
        assert_eq!(got, [(0, 25_000), (0, 50_000)]);
    }

    #[test]
    fn several_thresholds_in_one_interval_give_several_events() {
        let mut s = sensor(exact(0.25, 0), 1, 1);
        s.reset(&[0.0]);
        let mut out = Vec::new();
        s.step(0, 1000, &[0.875], 0, &mut out);
        let times: Vec<i64> = out.iter().map(|e| e.t).collect();
        // 0.25, 0.5 and 0.75 of a 0.875 change over 1000 µs.
        assert_eq!(times, [286, 571, 857]);
        // The remainder (0.125) carries over: 0.125 more gives the fourth event at the end.
        out.clear();
        s.step(1000, 2000, &[1.0], 1, &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].t, 2000);
    }

    #[test]
    fn refractory_period_drops_events_and_the_reference_moves_on() {
        // A crossing every 100 µs with a 250 µs refractory period: only every third fires.
        let mut s = sensor(exact(0.25, 250), 1, 1);
        let ev = ramp(&mut s, 400.0, 1000, 10);
        let times: Vec<i64> = ev.iter().map(|e| e.t).collect();
        assert!(times.windows(2).all(|w| w[1] - w[0] >= 250), "{times:?}");
        assert_eq!(times, [100, 400, 700, 1000]);
        // After the ramp nothing is owed: the reference followed the intensity.
        let mut out = Vec::new();
        s.step(1000, 5000, &[2.5], 99, &mut out);
        assert!(out.is_empty(), "{out:?}");
    }

    #[test]
    fn noise_rate_and_hot_pixels() {
        let config = SensorConfig {
            noise_hz: 5.0,
            hot_pixels: 2,
            hot_pixel_hz: 1000.0,
            refractory_us: 0,
            ..Default::default()
        };
        let (w, h) = (40, 25);
        let mut s = sensor(config, w, h);
        let still = vec![-1.0f32; (w * h) as usize];
        s.reset(&still);
        let mut out = Vec::new();
        for k in 0..100 {
            s.step(k * 10_000, (k + 1) * 10_000, &still, k as u64, &mut out);
        }
        // 1 s: ~5 · 1000 background events and ~2 · 1000 from the hot pixels.
        let hot: usize = s.hot.iter().map(|r| r.len()).sum();
        assert_eq!(hot, 2);
        let n = out.len() as f64;
        assert!((6000.0..8000.0).contains(&n), "{n} events");
        assert!(out.windows(2).all(|p| p[0].t <= p[1].t));
        let on = out.iter().filter(|e| e.p == 1).count() as f64;
        assert!((on / n - 0.5).abs() < 0.05);
        // Same seed, same noise.
        let mut again = sensor(config, w, h);
        again.reset(&still);
        let mut out2 = Vec::new();
        for k in 0..100 {
            again.step(k * 10_000, (k + 1) * 10_000, &still, k as u64, &mut out2);
        }
        assert_eq!(out, out2);
    }

    #[test]
    fn bad_options_are_errors() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for c in [
            SensorConfig {
                threshold_on: 0.0,
                ..Default::default()
            },
            SensorConfig {
                noise_hz: -1.0,
                ..Default::default()
            },
            SensorConfig {
                hot_pixels: 101,
                ..Default::default()
            },
        ] {
            assert!(EventSensor::new(&c, 10, 10, &mut rng).is_err());
        }
    }
}
