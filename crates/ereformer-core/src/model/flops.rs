//! Analytic floating-point operation count of one step (architecture §16): matrix multiplies,
//! linear layers and convolutions only, 1 multiply-add = 2 FLOP, batch 1. Window attention is
//! counted on the padded grid, as the network computes it.

use super::config::EreformerConfig;
use super::grid::{scale_grids, Grid};
use super::head::HEAD_WIDTH;

/// FLOP of one step, split the way the reference's table splits them.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct FlopCount {
    pub encoder: f64,
    pub grvit: f64,
    /// Bottleneck, decoder blocks, CASC and PatchSplitting.
    pub decoder: f64,
    /// `conv2d0` and the head's convolutions.
    pub head: f64,
}

impl FlopCount {
    pub fn total(&self) -> f64 {
        self.encoder + self.grvit + self.decoder + self.head
    }
}

/// How the GRViT attention is evaluated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GrvitForm {
    /// `φ(q)·(φ(k)ᵀ·v)`, as this engine computes it: 4·N·C·d.
    Associative,
    /// `(φ(q)·φ(k)ᵀ)·v`, as the reference computes it: 4·N²·C.
    Quadratic,
}

fn padded_tokens(g: Grid, ws: usize) -> f64 {
    (g.h.div_ceil(ws) * ws * g.w.div_ceil(ws) * ws) as f64
}

/// One windowed self-attention block (attention + FFN with `hidden` units).
fn swin_block(g: Grid, c: f64, ws: usize, hidden: f64) -> f64 {
    let np = padded_tokens(g, ws);
    let m = (ws * ws) as f64;
    let n = g.tokens() as f64;
    2.0 * np * c * 3.0 * c + 4.0 * np * m * c + 2.0 * np * c * c + 4.0 * n * c * hidden
}

/// One CASC block: q from the query map, k/v from the skip map, FFN 4C.
fn casc_block(g: Grid, c: f64, ws: usize) -> f64 {
    let np = padded_tokens(g, ws);
    let m = (ws * ws) as f64;
    let n = g.tokens() as f64;
    2.0 * np * c * c
        + 2.0 * np * c * 2.0 * c
        + 4.0 * np * m * c
        + 2.0 * np * c * c
        + 16.0 * n * c * c
}

pub fn count(config: &EreformerConfig, height: usize, width: usize, form: GrvitForm) -> FlopCount {
    let grids = scale_grids(height, width);
    let ws = config.window_size;
    let c = config.widths().map(|w| w as f64);
    let n = grids.map(|g| g.tokens() as f64);
    let mut f = FlopCount {
        encoder: 2.0 * n[0] * c[0] * (config.in_chans * 16) as f64,
        ..Default::default()
    };
    for i in 0..4 {
        f.encoder += config.depths[i] as f64 * swin_block(grids[i], c[i], ws, 4.0 * c[i]);
        if i < 3 {
            f.encoder += 2.0 * n[i + 1] * 4.0 * c[i] * 2.0 * c[i];
        }
        let d = c[i] / config.num_heads[i] as f64;
        let attention = match form {
            GrvitForm::Associative => 4.0 * n[i] * c[i] * d,
            GrvitForm::Quadratic => 4.0 * n[i] * n[i] * c[i],
        };
        f.grvit += 26.0 * n[i] * c[i] * c[i] + attention;
    }
    // resblock_0/1 and decoder1_block0/1 at 1/32 with FFN 2·C3.
    f.decoder += 4.0 * swin_block(grids[3], c[3], ws, 2.0 * c[3]);
    for scale in (0..3).rev() {
        f.decoder += 2.0 * n[scale + 1] * c[scale + 1] * 4.0 * c[scale];
        f.decoder += 2.0 * casc_block(grids[scale], c[scale], ws);
        f.decoder += 2.0 * swin_block(grids[scale], c[scale], ws, 4.0 * c[scale]);
    }
    let hw = (height * width) as f64;
    let head_width = HEAD_WIDTH as f64;
    f.head =
        2.0 * n[0] * head_width * c[0] * 9.0 + 2.0 * hw * 32.0 * head_width * 9.0 + 2.0 * hw * 32.0;
    f
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Preset;

    fn close(a: f64, b_giga: f64) -> bool {
        (a / 1e9 - b_giga).abs() <= 0.006 * b_giga.max(1.0)
    }

    /// The reference's own counts (`torch.utils.flop_counter`, architecture §16).
    #[test]
    fn matches_the_reference_flop_table() {
        for (preset, h, w, total, enc, grvit, dec, head) in [
            (Preset::SwinT, 224, 224, 30.56, 8.98, 7.32, 10.96, 3.30),
            (Preset::SwinT, 256, 336, 63.03, 17.54, 17.90, 21.94, 5.65),
            (Preset::SwinS, 256, 336, 79.18, 33.69, 17.90, 21.94, 5.65),
        ] {
            let f = count(&preset.config(), h, w, GrvitForm::Quadratic);
            assert!(
                close(f.encoder, enc),
                "{preset:?} {h}x{w} encoder {}",
                f.encoder / 1e9
            );
            assert!(
                close(f.grvit, grvit),
                "{preset:?} {h}x{w} grvit {}",
                f.grvit / 1e9
            );
            assert!(
                close(f.decoder, dec),
                "{preset:?} {h}x{w} decoder {}",
                f.decoder / 1e9
            );
            assert!(
                close(f.head, head),
                "{preset:?} {h}x{w} head {}",
                f.head / 1e9
            );
            assert!(
                close(f.total(), total),
                "{preset:?} {h}x{w} total {}",
                f.total() / 1e9
            );
        }
        let assoc = count(&Preset::SwinT.config(), 256, 336, GrvitForm::Associative);
        assert!(
            (assoc.total() / 1e9 - 50.5).abs() < 0.3,
            "{}",
            assoc.total() / 1e9
        );
    }
}
