//! Procedural surface textures: value-noise fBm mixed with a checker, filtered by the pixel's
//! footprint on the surface.
//!
//! Events come from brightness edges that move, so the textures need contrast at every scale
//! the camera sees, from a building 60 m away to the ground 2 m below: noise octaves span
//! wavelengths over a factor of 16, the checker adds sharp edges. The footprint filter (an
//! octave fades out as its wavelength approaches two pixels; the checker is box-filtered
//! analytically) is what keeps a distant surface from flickering, which in an event camera
//! would mean a storm of events with no counterpart in a real recording.

use rand::Rng;

/// How one surface looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texture {
    /// Mean reflectance in (0, 1).
    pub albedo: f64,
    /// Relative modulation: reflectance is `albedo · (1 + contrast · pattern)`, pattern in [-1, 1].
    pub contrast: f64,
    /// Wavelength of the coarsest noise octave, metres.
    pub wavelength: f64,
    pub octaves: u32,
    /// Checker period (one light and one dark square), metres.
    pub checker_period: f64,
    /// Share of the checker in the pattern, [0, 1].
    pub checker_weight: f64,
    pub seed: u32,
}

impl Texture {
    /// A random texture; `scale` sets the coarsest wavelength (large surfaces get large ones).
    pub fn random(rng: &mut impl Rng, scale: f64) -> Self {
        let checker_weight = if rng.random_bool(0.4) {
            rng.random_range(0.3..0.8)
        } else {
            0.0
        };
        Self {
            albedo: rng.random_range(0.12..0.6),
            contrast: rng.random_range(0.45..0.9),
            wavelength: scale * rng.random_range(0.5..2.0),
            octaves: 5,
            checker_period: scale * rng.random_range(0.3..1.5),
            checker_weight,
            seed: rng.random(),
        }
    }

    /// Reflectance at surface coordinates `(u, v)` (metres) seen with a pixel footprint of
    /// `footprint` metres.
    #[inline]
    pub fn reflectance(&self, u: f64, v: f64, footprint: f64) -> f64 {
        let mut noise = 0.0;
        let mut norm = 0.0;
        let mut amp = 1.0;
        let mut wavelength = self.wavelength;
        for octave in 0..self.octaves {
            norm += amp;
            let w = lod_weight(wavelength / footprint);
            if w > 0.0 {
                let f = 1.0 / wavelength;
                noise += amp * w * value_noise(u * f, v * f, self.seed.wrapping_add(octave));
            }
            amp *= 0.6;
            wavelength *= 0.5;
        }
        // Value noise of one octave rarely leaves [-0.7, 0.7]; the sum is rescaled so that the
        // pattern reaches about ±1.
        let mut pattern = 1.6 * noise / norm;
        if self.checker_weight > 0.0 {
            let c = filtered_checker(u, v, self.checker_period, footprint);
            pattern = (1.0 - self.checker_weight) * pattern + self.checker_weight * c;
        }
        self.albedo * (1.0 + self.contrast * pattern.clamp(-1.0, 1.0))
    }
}

/// Weight of an octave whose wavelength spans `r` pixel footprints: none below 2 (it would
/// alias), full above 4.
#[inline(always)]
fn lod_weight(r: f64) -> f64 {
    let x = ((r - 2.0) / 2.0).clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

/// A lattice hash to [-1, 1] (a 32-bit integer finaliser: fast, and identical everywhere).
#[inline(always)]
fn lattice(i: i64, j: i64, seed: u32) -> f64 {
    let mut h = (i as u32).wrapping_mul(0x8da6_b343)
        ^ (j as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h as f64 * (2.0 / u32::MAX as f64) - 1.0
}

/// 2-D value noise: lattice values blended with a quintic fade (continuous slope, so its
/// brightness changes smoothly as the camera moves).
#[inline]
pub fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (i, j) = (fx as i64, fy as i64);
    let (tx, ty) = (x - fx, y - fy);
    let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
    let (sx, sy) = (fade(tx), fade(ty));
    let a = lattice(i, j, seed);
    let b = lattice(i + 1, j, seed);
    let c = lattice(i, j + 1, seed);
    let d = lattice(i + 1, j + 1, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// A square wave of period 2 (±1), box-filtered over a width `w` around `p`: the exact
/// integral, so the checker blurs to grey instead of aliasing as `w` grows.
#[inline(always)]
fn filtered_square(p: f64, w: f64) -> f64 {
    // The integral of the square wave is a triangle wave; its difference over the box is
    // the box average.
    let tri = |x: f64| {
        let h = x / 2.0;
        (h - h.floor() - 0.5).abs()
    };
    2.0 * (tri(p - 0.5 * w) - tri(p + 0.5 * w)) / w
}

/// A checker of `period` metres in [-1, 1], filtered by the pixel footprint.
#[inline]
pub fn filtered_checker(u: f64, v: f64, period: f64, footprint: f64) -> f64 {
    let scale = 2.0 / period;
    let w = (footprint * scale).max(1e-4);
    filtered_square(u * scale, w) * filtered_square(v * scale, w)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn noise_is_continuous_and_bounded() {
        let mut last = value_noise(0.0, 0.3, 7);
        for i in 1..10_000 {
            let x = i as f64 * 1e-3;
            let v = value_noise(x, 0.3, 7);
            assert!((-1.0..=1.0).contains(&v));
            assert!((v - last).abs() < 0.01, "jump at {x}");
            last = v;
        }
    }

    #[test]
    fn checker_is_sharp_up_close_and_grey_far_away() {
        // Centre of a square: full contrast at a fine footprint.
        assert!((filtered_checker(0.25, 0.25, 1.0, 1e-3).abs() - 1.0).abs() < 1e-6);
        // A footprint of many periods averages to ~0.
        assert!(filtered_checker(0.25, 0.25, 1.0, 20.0).abs() < 0.01);
    }

    #[test]
    fn reflectance_stays_positive_and_fades_with_distance() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..20 {
            let t = Texture::random(&mut rng, 1.0);
            let mut near = (f64::MAX, f64::MIN);
            let mut far = (f64::MAX, f64::MIN);
            for i in 0..400 {
                let (u, v) = (i as f64 * 0.137, i as f64 * 0.071);
                let a = t.reflectance(u, v, 0.01);
                let b = t.reflectance(u, v, 50.0);
                assert!(a > 0.0 && b > 0.0);
                near = (near.0.min(a), near.1.max(a));
                far = (far.0.min(b), far.1.max(b));
            }
            assert!(
                near.1 - near.0 > 0.2 * t.albedo,
                "too little contrast up close"
            );
            assert!(
                far.1 - far.0 < 0.05 * t.albedo,
                "a distant surface must not flicker"
            );
        }
    }
}
