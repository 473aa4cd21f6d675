//! Separable image resizes written as two small matrix products, so they run on any backend
//! and differentiate through autodiff for free.
//!
//! Both match PyTorch's `F.interpolate`: `mode="area"` (≡ adaptive average pooling) and
//! `mode="bicubic", align_corners=False` (Keys kernel, A = −0.75, border taps clamped).

use std::sync::Mutex;

use burn::prelude::*;

use crate::kept::{kept, On, Shelf};

/// Which resize a weight matrix is for.
#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Area,
    Bicubic,
}

/// Row-major `[out, in]` weights of adaptive average pooling from `n_in` to `n_out` cells:
/// output `i` averages inputs `floor(i·in/out) .. ceil((i+1)·in/out)`.
pub(crate) fn area_weights(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut w = vec![0.0f32; n_out * n_in];
    for i in 0..n_out {
        let start = (i * n_in) / n_out;
        let end = ((i + 1) * n_in).div_ceil(n_out);
        let share = 1.0 / (end - start) as f32;
        for j in start..end {
            w[i * n_in + j] = share;
        }
    }
    w
}

/// Row-major `[out, in]` weights of bicubic interpolation, `align_corners=False`.
pub(crate) fn bicubic_weights(n_in: usize, n_out: usize) -> Vec<f32> {
    const A: f64 = -0.75;
    // Keys' cubic convolution kernel for |x| <= 1 and 1 < |x| < 2.
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    let scale = n_in as f64 / n_out as f64;
    let mut w = vec![0.0f32; n_out * n_in];
    for i in 0..n_out {
        // PyTorch does not clamp the source coordinate for cubic modes, only the taps.
        let src = (i as f64 + 0.5) * scale - 0.5;
        let base = src.floor();
        let t = src - base;
        let taps = [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)];
        for (k, tap) in taps.iter().enumerate() {
            let j = (base as i64 - 1 + k as i64).clamp(0, n_in as i64 - 1) as usize;
            w[i * n_in + j] += *tap as f32;
        }
    }
    w
}

/// The `[n_out, n_in]` weights of `kind` on `device`, uploaded the first time and kept: a
/// quantiser resizes at the same few sizes in every forward, so after the first it uploads
/// nothing (no staging for the host while the GPU waits, and nothing a CUDA graph of the step
/// could not record).
fn weights(kind: Kind, n_in: usize, n_out: usize, device: &Device) -> Tensor<2> {
    static KEPT: Mutex<Shelf<(Kind, usize, usize, On), Tensor<2>>> = Mutex::new(Vec::new());
    let mut shelf = KEPT.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    kept(&mut shelf, (kind, n_in, n_out, On::of(device)), || {
        let values = match kind {
            Kind::Area => area_weights(n_in, n_out),
            Kind::Bicubic => bicubic_weights(n_in, n_out),
        };
        crate::device::upload(&values, [n_out, n_in], device)
    })
}

/// Applies `kind`'s weights to the last two axes.
///
/// # Shapes
/// `x: [batch, channels, h, w]` → `[batch, channels, out_h, out_w]`
fn resize_separable(x: Tensor<4>, kind: Kind, out: [usize; 2]) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let w_h = weights(kind, h, out[0], &device);
    let w_w = weights(kind, w, out[1], &device);
    let x = x.reshape([b * c * h, w]).matmul(w_w.transpose()); // [b·c·h, out_w]
    let x = x.reshape([b, c, h, out[1]]).swap_dims(2, 3).reshape([b * c * out[1], h]);
    let x = x.matmul(w_h.transpose()); // [b·c·out_w, out_h]
    x.reshape([b, c, out[1], out[0]]).swap_dims(2, 3)
}

/// Area resize (adaptive average pooling) to `size × size`; identity when sizes match.
///
/// # Shapes
/// `x: [batch, channels, h, w]` → `[batch, channels, size, size]`
pub fn area_resize(x: Tensor<4>, size: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if h == size && w == size {
        return x;
    }
    resize_separable(x, Kind::Area, [size, size])
}

/// Bicubic resize (A = −0.75, `align_corners=False`) to `size × size`; identity when sizes match.
///
/// # Shapes
/// `x: [batch, channels, h, w]` → `[batch, channels, size, size]`
pub fn bicubic_resize(x: Tensor<4>, size: usize) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    if h == size && w == size {
        return x;
    }
    resize_separable(x, Kind::Bicubic, [size, size])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, Fixtures};

    #[test]
    fn area_matches_pytorch() {
        let fx = Fixtures::load();
        for pn in [1, 2, 3, 5, 8, 13, 16] {
            let got = area_resize(fx.float::<4>("resize.x"), pn);
            assert_close(&format!("area {pn}"), got, fx.float::<4>(&format!("resize.area_{pn}")), 1e-5);
        }
    }

    #[test]
    fn bicubic_matches_pytorch() {
        let fx = Fixtures::load();
        for pn in [1, 2, 3, 5, 8, 13] {
            let got = bicubic_resize(fx.float::<4>(&format!("resize.bicubic_in_{pn}")), 16);
            assert_close(&format!("bicubic {pn}->16"), got, fx.float::<4>(&format!("resize.bicubic_up_{pn}")), 1e-5);
        }
        let got = bicubic_resize(fx.float::<4>("resize.x"), 5);
        assert_close("bicubic 16->5", got, fx.float::<4>("resize.bicubic_down_5"), 1e-5);
    }

    /// After the first resize at given sizes on a device, the same resize uploads nothing: it
    /// runs where an upload would panic (while a CUDA graph records), and a resize at new
    /// sizes there does panic.
    #[test]
    fn a_resize_uploads_its_weights_once() {
        let x = || Tensor::<4>::ones([1, 1, 7, 7], &Device::flex());
        let first = area_resize(x(), 3);
        let again = crate::graph::refusing_uploads(|| area_resize(x(), 3));
        assert_eq!(again.to_data(), first.to_data());
        let fresh = std::panic::catch_unwind(|| crate::graph::refusing_uploads(|| bicubic_resize(x(), 4)));
        assert!(fresh.is_err(), "a resize at new sizes uploads its weights");
    }

    #[test]
    fn area_rows_are_averages() {
        // Hand-computed: 3 cells into 2 → [0..2) and [1..3), each of two inputs.
        assert_eq!(area_weights(3, 2), vec![0.5, 0.5, 0.0, 0.0, 0.5, 0.5]);
        for row in bicubic_weights(4, 7).chunks(4) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6, "bicubic rows sum to 1");
        }
    }
}
