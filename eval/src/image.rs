//! PSNR and SSIM of one frame against its ground truth, as scikit-image computes them
//! (`peak_signal_noise_ratio(data_range=1)`, `structural_similarity(gaussian_weights=True,
//! sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=0)`).
//!
//! Frames are planar `[3, H, W]` in `[0, 1]`.

/// `10·log10(1 / MSE)` over every value of the frame.
/// An exact match scores 100 dB (MSE floored at 1e-10, as the trainer's validation does),
/// not scikit-image's infinity: one static clip copied exactly would otherwise make every mean
/// and interval over videos infinite or NaN.
pub fn psnr(pred: &[f32], truth: &[f32]) -> f64 {
    assert_eq!(pred.len(), truth.len());
    let mse = pred.iter().zip(truth).map(|(p, t)| (*p as f64 - *t as f64).powi(2)).sum::<f64>() / pred.len() as f64;
    10.0 * (1.0 / mse.max(1e-10)).log10()
}

/// Window half-width: scikit-image truncates its Gaussian at 3.5σ, an 11-tap window for σ = 1.5.
const SIGMA: f64 = 1.5;
const RADIUS: usize = 5;

fn gaussian_taps() -> [f64; 2 * RADIUS + 1] {
    let mut taps = [0.0; 2 * RADIUS + 1];
    for (i, t) in taps.iter_mut().enumerate() {
        let x = i as f64 - RADIUS as f64;
        *t = (-x * x / (2.0 * SIGMA * SIGMA)).exp();
    }
    let sum: f64 = taps.iter().sum();
    taps.map(|t| t / sum)
}

/// Separable Gaussian filter of an `h × w` plane, kept where the window fits (what
/// scikit-image averages after cropping the border).
fn filter_valid(x: &[f64], h: usize, w: usize, taps: &[f64]) -> (Vec<f64>, usize, usize) {
    let (oh, ow) = (h + 1 - taps.len(), w + 1 - taps.len());
    let mut rows = vec![0.0; h * ow];
    for y in 0..h {
        for x0 in 0..ow {
            rows[y * ow + x0] = taps.iter().enumerate().map(|(k, t)| t * x[y * w + x0 + k]).sum();
        }
    }
    let mut out = vec![0.0; oh * ow];
    for y0 in 0..oh {
        for x0 in 0..ow {
            out[y0 * ow + x0] = taps.iter().enumerate().map(|(k, t)| t * rows[(y0 + k) * ow + x0]).sum();
        }
    }
    (out, oh, ow)
}

/// Mean SSIM over channels of a planar `[c, h, w]` frame.
pub fn ssim(pred: &[f32], truth: &[f32], c: usize, h: usize, w: usize) -> f64 {
    assert!(pred.len() == c * h * w && truth.len() == pred.len());
    assert!(h > 2 * RADIUS && w > 2 * RADIUS, "SSIM needs frames of at least 11×11");
    let taps = gaussian_taps();
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let n = h * w;
    let mut total = 0.0;
    for ch in 0..c {
        let x: Vec<f64> = pred[ch * n..(ch + 1) * n].iter().map(|&v| v as f64).collect();
        let y: Vec<f64> = truth[ch * n..(ch + 1) * n].iter().map(|&v| v as f64).collect();
        let prod = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<_>>();
        let (ux, _, _) = filter_valid(&x, h, w, &taps);
        let (uy, _, _) = filter_valid(&y, h, w, &taps);
        let (uxx, _, _) = filter_valid(&prod(&x, &x), h, w, &taps);
        let (uyy, _, _) = filter_valid(&prod(&y, &y), h, w, &taps);
        let (uxy, _, _) = filter_valid(&prod(&x, &y), h, w, &taps);
        let mut sum = 0.0;
        for i in 0..ux.len() {
            let (vx, vy, vxy) = (uxx[i] - ux[i] * ux[i], uyy[i] - uy[i] * uy[i], uxy[i] - ux[i] * uy[i]);
            let num = (2.0 * ux[i] * uy[i] + c1) * (2.0 * vxy + c2);
            let den = (ux[i] * ux[i] + uy[i] * uy[i] + c1) * (vx + vy + c2);
            sum += num / den;
        }
        total += sum / ux.len() as f64;
    }
    total / c as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_frames_are_perfect() {
        let f: Vec<f32> = (0..3 * 16 * 16).map(|i| (i % 7) as f32 / 7.0).collect();
        assert_eq!(psnr(&f, &f), 100.0);
        assert!((ssim(&f, &f, 3, 16, 16) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn psnr_of_a_constant_offset() {
        // Every value off by 0.1: MSE 0.01, PSNR 20 dB.
        let a = vec![0.5f32; 300];
        let b = vec![0.6f32; 300];
        assert!((psnr(&a, &b) - 20.0).abs() < 1e-4);
    }
}
