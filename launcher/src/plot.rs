//! A small PNG plot of (parameters, loss) points and the fitted law, log-scaled parameters.

use crate::fit::PowerLaw;

const W: usize = 640;
const H: usize = 420;
const M: usize = 50; // margin

struct Canvas(Vec<u8>);

impl Canvas {
    fn set(&mut self, x: i64, y: i64, rgb: [u8; 3]) {
        if (0..W as i64).contains(&x) && (0..H as i64).contains(&y) {
            let i = (y as usize * W + x as usize) * 3;
            self.0[i..i + 3].copy_from_slice(&rgb);
        }
    }
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), rgb: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.set((x0 + t * (x1 - x0)).round() as i64, (y0 + t * (y1 - y0)).round() as i64, rgb);
        }
    }
}

/// Renders the points (red squares) and the law (blue) to PNG bytes.
pub fn plot_png(points: &[(f64, f64)], law: Option<&PowerLaw>) -> Vec<u8> {
    let mut c = Canvas(vec![255; W * H * 3]);
    let xs: Vec<f64> = points.iter().map(|p| p.0.log10()).collect();
    let (x_lo, x_hi) = (xs.iter().cloned().fold(f64::INFINITY, f64::min) - 0.1, xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max) + 0.1);
    let ys = points.iter().map(|p| p.1);
    let (mut y_lo, mut y_hi) = (ys.clone().fold(f64::INFINITY, f64::min), ys.fold(f64::NEG_INFINITY, f64::max));
    let pad = ((y_hi - y_lo) * 0.15).max(1e-3);
    y_lo -= pad;
    y_hi += pad;
    let px = |lx: f64| M as f64 + (lx - x_lo) / (x_hi - x_lo) * (W - 2 * M) as f64;
    let py = |y: f64| (H - M) as f64 - (y - y_lo) / (y_hi - y_lo) * (H - 2 * M) as f64;
    // Axes and a grid line per decade of parameters.
    c.line((M as f64, (H - M) as f64), ((W - M) as f64, (H - M) as f64), [0, 0, 0]);
    c.line((M as f64, M as f64), (M as f64, (H - M) as f64), [0, 0, 0]);
    for d in (x_lo.ceil() as i64)..=(x_hi.floor() as i64) {
        c.line((px(d as f64), M as f64), (px(d as f64), (H - M) as f64), [210, 210, 210]);
    }
    if let Some(law) = law {
        let mut prev = None;
        for i in 0..=400 {
            let lx = x_lo + (x_hi - x_lo) * i as f64 / 400.0;
            let p = (px(lx), py(law.eval(10f64.powf(lx))));
            if let Some(q) = prev {
                c.line(q, p, [30, 80, 220]);
            }
            prev = Some(p);
        }
    }
    for (&lx, &(_, y)) in xs.iter().zip(points) {
        let (x, y) = (px(lx) as i64, py(y) as i64);
        for dx in -4..=4 {
            for dy in -4..=4 {
                c.set(x + dx, y + dy, [220, 40, 40]);
            }
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, W as u32, H as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("png header");
        w.write_image_data(&c.0).expect("png data");
    }
    out
}
