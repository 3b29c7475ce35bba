//! Colour-mapped previews: depth through matplotlib's *magma* (perceptually uniform, dark far,
//! bright near), polarity events as the E2Depth/EReFormer frame representation shows them
//! (white background, ON red, OFF blue), and [`side_by_side`] panels. Also the preview-folder
//! writer (`NNNNNNNNNN.png`, 8-bit RGB, plus `timestamps.txt`).
//!
//! Depth is mapped by **inverse depth**, linear between `1/far_m` (0, darkest) and `1/near_m`
//! (1, brightest): near structure gets most of the colour range, as in the reference's own
//! inverse-depth display (`ImageDepthWriter`). No depth (NaN, ≤ 0) is black.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use ndarray::{ArrayView2, ArrayView3};

use super::{
    check_shapes, frame_file_name, Completion, DepthFrame, DepthWriter, OutputConfig, OutputError,
    OutputFormat, Progress, Summary,
};
use crate::atomic::PartialDir;

/// An 8-bit RGB image, rows top to bottom, `data.len() == 3·width·height`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl RgbImage {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height * 3],
        }
    }

    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// The depth range a preview spans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreviewStyle {
    /// Brightest, metres (default: the network's smallest depth, 1.97 m).
    pub near_m: f32,
    /// Darkest, metres (default: the clip distance, 80 m).
    pub far_m: f32,
}

impl Default for PreviewStyle {
    fn default() -> Self {
        Self {
            near_m: crate::depth::DepthNormalization::default().min_depth_m(),
            far_m: 80.0,
        }
    }
}

/// matplotlib's magma, every 8th of its 256 entries (and the last), as (index, RGB); linear
/// interpolation between them stays within 2 levels of the full table.
const MAGMA: [(u8, [u8; 3]); 33] = [
    (0, [0, 0, 4]),
    (8, [3, 3, 18]),
    (16, [10, 8, 34]),
    (24, [19, 13, 52]),
    (32, [29, 17, 71]),
    (40, [41, 17, 90]),
    (48, [54, 16, 107]),
    (56, [68, 15, 118]),
    (64, [81, 18, 124]),
    (72, [93, 23, 127]),
    (80, [106, 28, 129]),
    (88, [118, 33, 129]),
    (96, [131, 38, 129]),
    (104, [144, 42, 129]),
    (112, [156, 46, 127]),
    (120, [170, 51, 125]),
    (128, [183, 55, 121]),
    (136, [196, 60, 117]),
    (144, [208, 65, 111]),
    (152, [220, 72, 105]),
    (160, [231, 82, 99]),
    (168, [239, 93, 94]),
    (176, [245, 107, 92]),
    (184, [249, 121, 93]),
    (192, [252, 137, 97]),
    (200, [253, 152, 105]),
    (208, [254, 167, 114]),
    (216, [254, 182, 124]),
    (224, [254, 196, 136]),
    (232, [254, 211, 149]),
    (240, [253, 226, 163]),
    (248, [252, 240, 178]),
    (255, [252, 253, 191]),
];

/// magma at `v` in [0, 1] (clamped).
pub fn magma(v: f32) -> [u8; 3] {
    let x = v.clamp(0.0, 1.0) * 255.0;
    let k = MAGMA
        .partition_point(|(i, _)| (*i as f32) <= x)
        .clamp(1, MAGMA.len() - 1);
    let (i0, c0) = MAGMA[k - 1];
    let (i1, c1) = MAGMA[k];
    let f = ((x - i0 as f32) / (i1 as f32 - i0 as f32)).clamp(0.0, 1.0);
    let mut out = [0u8; 3];
    for ch in 0..3 {
        out[ch] = (c0[ch] as f32 + f * (c1[ch] as f32 - c0[ch] as f32)).round() as u8;
    }
    out
}

/// Depth in metres to magma by inverse depth (see the module notes).
pub fn colorize_depth(depth_m: ArrayView2<f32>, style: &PreviewStyle) -> RgbImage {
    let (h, w) = depth_m.dim();
    let mut img = RgbImage::new(w, h);
    let (lo, hi) = (1.0 / style.far_m, 1.0 / style.near_m);
    for (px, &d) in img.data.chunks_exact_mut(3).zip(depth_m.iter()) {
        if d.is_nan() || d <= 0.0 {
            continue;
        }
        let v = (1.0 / d - lo) / (hi - lo);
        px.copy_from_slice(&magma(v));
    }
    img
}

/// Polarity counts `[2, H, W]` (channel 0 = ON) to white / red (ON) / blue (OFF); where both
/// fired, the larger count wins.
pub fn colorize_events(events: ArrayView3<f32>) -> RgbImage {
    let (_, h, w) = events.dim();
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let at = |c: usize| events.get([c, y, x]).copied().unwrap_or(0.0);
            let (on, off) = (at(0), at(1));
            let c = if on <= 0.0 && off <= 0.0 {
                [255, 255, 255]
            } else if on >= off {
                [255, 0, 0]
            } else {
                [0, 0, 255]
            };
            let i = (y * w + x) * 3;
            img.data[i..i + 3].copy_from_slice(&c);
        }
    }
    img
}

/// The network's `frame` input (`[3, H, W]` in [0, 1], BGR as the reference loads its PNG
/// with OpenCV) back to an RGB image.
pub fn colorize_bgr_frame(frame: ArrayView3<f32>) -> RgbImage {
    let (c, h, w) = frame.dim();
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) * 3;
            for (k, ch) in [2usize, 1, 0].into_iter().enumerate() {
                let v = if ch < c { frame[[ch, y, x]] } else { 0.0 };
                img.data[i + k] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    img
}

/// Panels left to right, tops aligned; shorter panels are padded with black below.
pub fn side_by_side(panels: &[RgbImage]) -> RgbImage {
    let width = panels.iter().map(|p| p.width).sum();
    let height = panels.iter().map(|p| p.height).max().unwrap_or(0);
    let mut out = RgbImage::new(width, height);
    let mut x0 = 0;
    for p in panels {
        for y in 0..p.height {
            let src = &p.data[y * p.width * 3..(y + 1) * p.width * 3];
            let at = (y * width + x0) * 3;
            out.data[at..at + src.len()].copy_from_slice(src);
        }
        x0 += p.width;
    }
    out
}

/// The preview of a frame: its depth, or events | prediction | ground truth (those present).
pub fn compose(frame: &DepthFrame, style: &PreviewStyle, side: bool) -> RgbImage {
    let depth = colorize_depth(frame.depth_m.view(), style);
    if !side {
        return depth;
    }
    let mut panels = Vec::with_capacity(3);
    if let Some(e) = &frame.events {
        panels.push(colorize_events(e.view()));
    }
    panels.push(depth);
    if let Some(g) = &frame.ground_truth_m {
        panels.push(colorize_depth(g.view(), style));
    } else if frame.ground_truth_absent {
        let (h, w) = frame.dims();
        panels.push(absent_panel(w, h));
    }
    side_by_side(&panels)
}

/// 5×7 glyphs of the few letters [`absent_panel`] writes, one row per byte (bit 4 = left).
const GLYPHS: [(char, [u8; 7]); 4] = [
    ('N', [0x11, 0x19, 0x15, 0x13, 0x11, 0x11, 0x11]),
    ('O', [0x0e, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0e]),
    ('G', [0x0e, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0f]),
    ('T', [0x1f, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04]),
];

/// Grey text in 5×7 glyphs scaled by `scale`, its top left corner at `(x0, y0)`; clipped to the
/// image, unknown characters are spaces.
fn draw_text(img: &mut RgbImage, text: &str, x0: usize, y0: usize, scale: usize, rgb: [u8; 3]) {
    for (k, ch) in text.chars().enumerate() {
        let Some((_, rows)) = GLYPHS.iter().find(|(c, _)| *c == ch) else {
            continue;
        };
        for (r, bits) in rows.iter().enumerate() {
            for c in 0..5 {
                if bits & (0x10 >> c) == 0 {
                    continue;
                }
                for dy in 0..scale {
                    for dx in 0..scale {
                        let x = x0 + (k * 6 + c) * scale + dx;
                        let y = y0 + r * scale + dy;
                        if x < img.width && y < img.height {
                            let i = (y * img.width + x) * 3;
                            img.data[i..i + 3].copy_from_slice(&rgb);
                        }
                    }
                }
            }
        }
    }
}

/// The ground-truth panel of a frame without ground truth near it: black (as pixels without
/// depth are), marked "NO GT" in grey at its centre, so a missing map is not mistaken for a map
/// without valid pixels.
pub fn absent_panel(width: usize, height: usize) -> RgbImage {
    let mut img = RgbImage::new(width, height);
    const TEXT: &str = "NO GT";
    let cells = TEXT.len() * 6 - 1;
    let scale = (width / (cells + 4)).min(height / 11).clamp(1, 8);
    let (tw, th) = (cells * scale, 7 * scale);
    let x0 = width.saturating_sub(tw) / 2;
    let y0 = height.saturating_sub(th) / 2;
    draw_text(&mut img, TEXT, x0, y0, scale, [128, 128, 128]);
    img
}

/// Writes an 8-bit RGB PNG (no time chunk, so identical images give identical files).
pub fn write_png_rgb(path: &Path, img: &RgbImage) -> Result<(), OutputError> {
    write_png(
        path,
        img.width,
        img.height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        &img.data,
    )
}

pub(crate) fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), OutputError> {
    let png_err = |source| OutputError::Png {
        path: path.to_owned(),
        source,
    };
    let file = File::create(path).map_err(|source| OutputError::Io {
        path: path.to_owned(),
        source,
    })?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width as u32, height as u32);
    enc.set_color(color);
    enc.set_depth(depth);
    let mut w = enc.write_header().map_err(png_err)?;
    w.write_image_data(data).map_err(png_err)?;
    w.finish().map_err(png_err)
}

/// A folder of colour-mapped PNG previews.
pub struct PreviewWriter {
    dir: PartialDir,
    config: OutputConfig,
    progress: Progress,
}

impl PreviewWriter {
    pub fn create(config: &OutputConfig) -> Result<Self, OutputError> {
        Ok(Self {
            dir: PartialDir::create(&config.path, config.force)?,
            config: config.clone(),
            progress: Progress::default(),
        })
    }
}

impl DepthWriter for PreviewWriter {
    fn write(&mut self, frame: &DepthFrame) -> Result<(), OutputError> {
        check_shapes(frame)?;
        self.progress.claim_index(frame, &self.config.path)?;
        let img = compose(frame, &self.config.preview_style, self.config.side_by_side);
        let path = self.dir.path().join(frame_file_name(frame.index, "png"));
        write_png_rgb(&path, &img)?;
        self.progress.record(frame);
        Ok(())
    }

    fn close(self, completion: &Completion) -> Result<Summary, OutputError> {
        self.progress
            .commit_folder(self.dir, OutputFormat::Preview, completion)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};

    #[test]
    fn magma_ends_and_near_is_bright() {
        assert_eq!(magma(0.0), [0, 0, 4]);
        assert_eq!(magma(1.0), [252, 253, 191]);
        let style = PreviewStyle::default();
        let d = Array2::from_shape_vec((1, 3), vec![2.0f32, 60.0, f32::NAN]).unwrap();
        let img = colorize_depth(d.view(), &style);
        let lum = |p: [u8; 3]| p.iter().map(|&c| c as u32).sum::<u32>();
        assert!(lum(img.pixel(0, 0)) > lum(img.pixel(1, 0)));
        assert_eq!(img.pixel(2, 0), [0, 0, 0]);
    }

    #[test]
    fn ground_truth_panels_present_or_marked_absent() {
        let style = PreviewStyle::default();
        let mut frame = DepthFrame::new(0, 0, Array2::from_elem((12, 40), 10.0f32));
        let mut ev = Array3::<f32>::zeros((2, 12, 40));
        ev[[0, 0, 0]] = 1.0;
        frame.events = Some(ev);
        assert_eq!(compose(&frame, &style, true).width, 80, "two panels");
        frame.ground_truth_m = Some(Array2::from_elem((12, 40), 5.0f32));
        let three = compose(&frame, &style, true);
        assert_eq!((three.width, three.height), (120, 12));
        assert_eq!(
            three.pixel(100, 6),
            colorize_depth(Array2::from_elem((1, 1), 5.0f32).view(), &style).pixel(0, 0)
        );
        frame.ground_truth_m = None;
        frame.ground_truth_absent = true;
        let marked = compose(&frame, &style, true);
        assert_eq!(marked.width, 120, "a panel in place of the missing map");
        let grey = (80..120)
            .flat_map(|x| (0..12).map(move |y| (x, y)))
            .filter(|&(x, y)| marked.pixel(x, y) == [128, 128, 128])
            .count();
        let black = (80..120)
            .flat_map(|x| (0..12).map(move |y| (x, y)))
            .filter(|&(x, y)| marked.pixel(x, y) == [0, 0, 0])
            .count();
        assert!(
            grey > 10 && grey + black == 40 * 12,
            "{grey} grey, {black} black"
        );
    }

    #[test]
    fn panels_and_events() {
        let mut ev = Array3::<f32>::zeros((2, 2, 2));
        ev[[0, 0, 0]] = 2.0;
        ev[[1, 0, 1]] = 1.0;
        let e = colorize_events(ev.view());
        let mut bgr = Array3::<f32>::zeros((3, 1, 1));
        bgr[[0, 0, 0]] = 1.0; // blue in BGR
        assert_eq!(colorize_bgr_frame(bgr.view()).pixel(0, 0), [0, 0, 255]);
        assert_eq!(e.pixel(0, 0), [255, 0, 0]);
        assert_eq!(e.pixel(1, 0), [0, 0, 255]);
        assert_eq!(e.pixel(0, 1), [255, 255, 255]);
        let tall = RgbImage {
            width: 1,
            height: 3,
            data: vec![9; 9],
        };
        let s = side_by_side(&[e, tall]);
        assert_eq!((s.width, s.height), (3, 3));
        assert_eq!(s.pixel(2, 2), [9, 9, 9]);
        assert_eq!(s.pixel(0, 2), [0, 0, 0]);
        assert_eq!(s.pixel(1, 0), [0, 0, 255]);
    }
}
