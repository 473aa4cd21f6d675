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

    /// Brightness, contrast and saturation on one frame of interleaved RGB in `[0, 255]`, in
    /// that order. Contrast needs the whole frame's mean after brightness, so there are two
    /// passes: brightness and the mean, then contrast and saturation pixel by pixel.
    pub fn jitter(&self, rgb: &mut [f32]) {
        let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        let mut total = 0.0;
        for p in rgb.chunks_exact_mut(3) {
            for v in p.iter_mut() {
                *v = (*v * self.brightness).clamp(0.0, 255.0);
            }
            total += grey(p);
        }
        let mean = total / (rgb.len() / 3) as f32;
        for p in rgb.chunks_exact_mut(3) {
            for v in p.iter_mut() {
                *v = ((*v - mean) * self.contrast + mean).clamp(0.0, 255.0);
            }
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
    // Each output row and column covers the same source cell in every frame and channel:
    // place the cells once, then sum the three channels of a cell's pixels together.
    let cells = |n: usize| -> Vec<(usize, usize)> {
        (0..size)
            .map(|i| {
                let lo = i * n / size;
                (lo, ((i + 1) * n).div_ceil(size).max(lo + 1))
            })
            .collect()
    };
    let (rows, cols) = (cells(rect.h), cells(rect.w));
    let mut out = Vec::with_capacity(size * size * 3);
    for &(y0, y1) in &rows {
        for &(x0, x1) in &cols {
            let mut sum = [0u32; 3];
            for sy in rect.y0 + y0..rect.y0 + y1 {
                let row = &src[(sy * width + rect.x0 + x0) * 3..(sy * width + rect.x0 + x1) * 3];
                for pixel in row.chunks_exact(3) {
                    for c in 0..3 {
                        sum[c] += pixel[c] as u32;
                    }
                }
            }
            let count = ((y1 - y0) * (x1 - x0)) as f32;
            out.extend(sum.map(|s| (s as f32 / count).round()));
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

    /// Against the definition, one output value at a time: the rounded mean of the source
    /// pixels (of that channel) whose cell the output pixel covers, on crops that shrink,
    /// enlarge and keep the size.
    #[test]
    fn resize_is_the_mean_of_each_covered_cell() {
        let (width, height) = (23, 17);
        let src: Vec<u8> = (0..width * height * 3).map(|i| (i * 37 % 251) as u8).collect();
        let rects = [Rect { x0: 2, y0: 1, w: 19, h: 13 }, Rect { x0: 5, y0: 3, w: 4, h: 7 }, Rect::full(height, width), Rect { x0: 0, y0: 0, w: 9, h: 9 }];
        for rect in rects {
            for size in [1, 5, 9, 16, 31] {
                let out = resize_rgb(&src, width, rect, size);
                assert_eq!(out.len(), size * size * 3);
                for (i, &got) in out.iter().enumerate() {
                    let (y, x, c) = (i / 3 / size, i / 3 % size, i % 3);
                    let span = |i: usize, n: usize| (i * n / size, ((i + 1) * n).div_ceil(size).max(i * n / size + 1));
                    let ((ya, yb), (xa, xb)) = (span(y, rect.h), span(x, rect.w));
                    let values: Vec<f64> = (ya..yb)
                        .flat_map(|sy| (xa..xb).map(move |sx| (sy, sx)))
                        .map(|(sy, sx)| src[((rect.y0 + sy) * width + rect.x0 + sx) * 3 + c] as f64)
                        .collect();
                    let mean = values.iter().sum::<f64>() / values.len() as f64;
                    assert_eq!(got as f64, mean.round(), "{rect:?} to {size}: pixel ({y}, {x}) channel {c}");
                }
            }
        }
    }

    /// Bitwise the three adjustments applied one after the other to the whole frame.
    #[test]
    fn jitter_is_brightness_then_contrast_then_saturation() {
        let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        let frame: Vec<f32> = (0..40 * 3).map(|i| (i * 97 % 256) as f32).collect();
        for (brightness, contrast, saturation) in [(1.3, 0.7, 1.4), (0.6, 1.5, 0.2), (1.0, 1.0, 1.0)] {
            let a = Augmentation { brightness, contrast, saturation, ..aug(1.0, 1.0, [0.0, 0.0]) };
            let mut want = frame.clone();
            want.iter_mut().for_each(|v| *v = (*v * brightness).clamp(0.0, 255.0));
            let mean = want.chunks_exact(3).map(grey).sum::<f32>() / 40.0;
            want.iter_mut().for_each(|v| *v = ((*v - mean) * contrast + mean).clamp(0.0, 255.0));
            for p in want.chunks_exact_mut(3) {
                let g = grey(p);
                p.iter_mut().for_each(|v| *v = ((*v - g) * saturation + g).clamp(0.0, 255.0));
            }
            let mut got = frame.clone();
            a.jitter(&mut got);
            assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
        }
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
