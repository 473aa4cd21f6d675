//! Frame resizing and the training augmentation: random resized crop and colour jitter.
//!
//! An [`Augmentation`] is drawn once per clip from the clip's own sampling stream and applied
//! identically to every frame, so the motion between frames is what the model sees change.
//! The crop is kept as fractions and placed in pixels only when an episode's frame size is
//! known, which keeps the draw a pure function of `(seed, step, slot)`.

use rand::Rng;
use sampo_config::AugmentConfig;

/// One clip's crop and colour factors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augmentation {
    /// Crop area as a fraction of the frame.
    pub scale: f64,
    /// Crop aspect ratio, width / height.
    pub ratio: f64,
    /// Crop position: fraction of the free room left of and above the crop.
    pub offset: [f64; 2],
    /// Multiplies every channel.
    pub brightness: f32,
    /// Scales the distance from the frame's mean grey.
    pub contrast: f32,
    /// Scales each pixel's distance from its own grey.
    pub saturation: f32,
}

fn factor<R: Rng>(rng: &mut R, spread: f64) -> f32 {
    if spread == 0.0 {
        1.0
    } else {
        rng.random_range(1.0 - spread..=1.0 + spread) as f32
    }
}

impl Augmentation {
    /// Draws crop and colour factors from `cfg`'s ranges.
    pub fn draw<R: Rng>(cfg: &AugmentConfig, rng: &mut R) -> Self {
        let [s0, s1] = cfg.crop_scale;
        let [r0, r1] = cfg.crop_ratio;
        let scale = if s0 == s1 { s0 } else { rng.random_range(s0..=s1) };
        let ratio = if r0 == r1 { r0 } else { rng.random_range(r0.ln()..=r1.ln()).exp() };
        let offset = [rng.random(), rng.random()];
        Augmentation {
            scale,
            ratio,
            offset,
            brightness: factor(rng, cfg.brightness),
            contrast: factor(rng, cfg.contrast),
            saturation: factor(rng, cfg.saturation),
        }
    }

    /// The crop `(x0, y0, width, height)` in pixels of an `h × w` frame; a crop that would
    /// not fit is clamped to the frame.
    pub fn crop_rect(&self, h: usize, w: usize) -> Rect {
        let area = self.scale * (h * w) as f64;
        let cw = ((area * self.ratio).sqrt().round() as usize).clamp(1, w);
        let ch = ((area / self.ratio).sqrt().round() as usize).clamp(1, h);
        let x0 = ((w - cw) as f64 * self.offset[0]).round() as usize;
        let y0 = ((h - ch) as f64 * self.offset[1]).round() as usize;
        Rect { x0, y0, w: cw, h: ch }
    }

    /// Brightness, contrast and saturation on one frame of interleaved RGB in `[0, 255]`.
    pub fn jitter(&self, rgb: &mut [f32]) {
        let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        for v in rgb.iter_mut() {
            *v = (*v * self.brightness).clamp(0.0, 255.0);
        }
        let mean = rgb.chunks_exact(3).map(grey).sum::<f32>() / (rgb.len() / 3) as f32;
        for v in rgb.iter_mut() {
            *v = ((*v - mean) * self.contrast + mean).clamp(0.0, 255.0);
        }
        for p in rgb.chunks_exact_mut(3) {
            let g = grey(p);
            for v in p.iter_mut() {
                *v = ((*v - g) * self.saturation + g).clamp(0.0, 255.0);
            }
        }
    }
}

/// A pixel rectangle of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    /// Left column.
    pub x0: usize,
    /// Top row.
    pub y0: usize,
    /// Width.
    pub w: usize,
    /// Height.
    pub h: usize,
}

impl Rect {
    /// The whole `h × w` frame.
    pub fn full(h: usize, w: usize) -> Self {
        Rect { x0: 0, y0: 0, w, h }
    }
}

/// Box-filter resize of `rect` of an interleaved RGB frame `width` pixels wide to
/// `size × size`: each output pixel averages the source cell it covers (at least one pixel,
/// so enlarging repeats pixels).
pub fn resize_rgb(src: &[u8], width: usize, rect: Rect, size: usize) -> Vec<f32> {
    if rect.x0 == 0 && rect.y0 == 0 && rect.w == size && rect.h == size && width == size {
        return src.iter().map(|&v| v as f32).collect();
    }
    let mut out = vec![0f32; size * size * 3];
    let cell = |i: usize, n: usize| {
        let lo = i * n / size;
        (lo, ((i + 1) * n).div_ceil(size).max(lo + 1))
    };
    for y in 0..size {
        let (y0, y1) = cell(y, rect.h);
        for x in 0..size {
            let (x0, x1) = cell(x, rect.w);
            for c in 0..3 {
                let mut acc = 0u32;
                for sy in rect.y0 + y0..rect.y0 + y1 {
                    for sx in rect.x0 + x0..rect.x0 + x1 {
                        acc += src[(sy * width + sx) * 3 + c] as u32;
                    }
                }
                out[(y * size + x) * 3 + c] = (acc as f32 / ((y1 - y0) * (x1 - x0)) as f32).round();
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn aug(scale: f64, ratio: f64, offset: [f64; 2]) -> Augmentation {
        Augmentation { scale, ratio, offset, brightness: 1.0, contrast: 1.0, saturation: 1.0 }
    }

    #[test]
    fn crop_rect_has_the_drawn_area_ratio_and_place() {
        // 0.64 of 100×100 at ratio 1: 80×80; offset (0, 1) puts it bottom-left.
        assert_eq!(aug(0.64, 1.0, [0.0, 1.0]).crop_rect(100, 100), Rect { x0: 0, y0: 20, w: 80, h: 80 });
        // Ratio 1.25 on area 0.8·100²: sqrt(8000·1.25) = 100 wide, sqrt(8000/1.25) = 80 high.
        assert_eq!(aug(0.8, 1.25, [0.5, 0.5]).crop_rect(100, 100), Rect { x0: 0, y0: 10, w: 100, h: 80 });
        // Too wide for the frame: clamped.
        assert_eq!(aug(1.0, 2.0, [0.5, 0.5]).crop_rect(10, 10).w, 10);
    }

    #[test]
    fn resize_of_a_crop_averages_its_cells() {
        // 4×4 frame with value = 10·row + col in every channel; crop the 2×2 block at (1, 1)
        // and shrink it to one pixel: mean of 11, 12, 21, 22 = 16.5 → 17 (rounded).
        let src: Vec<u8> = (0..16).flat_map(|i| [(10 * (i / 4) + i % 4) as u8; 3]).collect();
        let out = resize_rgb(&src, 4, Rect { x0: 1, y0: 1, w: 2, h: 2 }, 1);
        assert_eq!(out, vec![17.0; 3]);
        // Enlarging repeats pixels.
        let up = resize_rgb(&src, 4, Rect { x0: 3, y0: 0, w: 1, h: 1 }, 2);
        assert_eq!(up, vec![3.0; 12]);
    }

    #[test]
    fn jitter_factors_do_what_they_say() {
        let mut a = aug(1.0, 1.0, [0.0, 0.0]);
        a.brightness = 0.5;
        let mut px = vec![100.0, 200.0, 50.0];
        a.jitter(&mut px);
        assert_eq!(px, vec![50.0, 100.0, 25.0]);
        // Saturation 0 turns a pixel grey; contrast 0 turns a frame its mean grey.
        let mut a = aug(1.0, 1.0, [0.0, 0.0]);
        a.saturation = 0.0;
        let mut px = vec![100.0, 200.0, 50.0];
        a.jitter(&mut px);
        let g = 0.299 * 100.0 + 0.587 * 200.0 + 0.114 * 50.0;
        assert!(px.iter().all(|v| (v - g).abs() < 1e-3));
        let mut a = aug(1.0, 1.0, [0.0, 0.0]);
        a.contrast = 0.0;
        let mut px = vec![0.0, 0.0, 0.0, 255.0, 255.0, 255.0];
        a.jitter(&mut px);
        assert!(px.iter().all(|v| (v - 127.5).abs() < 1e-3));
    }
}
