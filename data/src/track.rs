//! Point tracks for the trajectory-aware motion prompt (paper §3.3): pyramidal Lucas–Kanade
//! over a `G × G` grid of query points on the first observed frame, a forward–backward
//! confidence per step, the two filters (confidence and displacement), and the prompt
//! image: the kept tracks drawn on the last observed frame, coloured by time.
//!
//! Frames are planar RGB `[3, H, W]` in `[-1, 1]`, the model's layout; host code throughout
//! (it runs on the data-loading thread).

/// Tracks of `n` points through `t` frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    /// Frames.
    pub t: usize,
    /// Points.
    pub n: usize,
    /// `[t, n]` positions `(x, y)` in pixels (column, row of the frame).
    pub points: Vec<[f32; 2]>,
    /// `[t, n]` confidence in `[0, 1]` (1 on the first frame).
    pub conf: Vec<f32>,
}

impl Tracks {
    /// Position of point `i` at frame `f`.
    pub fn at(&self, f: usize, i: usize) -> [f32; 2] {
        self.points[f * self.n + i]
    }

    /// Mean confidence of point `i` over its frames.
    pub fn mean_conf(&self, i: usize) -> f32 {
        (0..self.t).map(|f| self.conf[f * self.n + i]).sum::<f32>() / self.t as f32
    }
}

/// Tracker settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerConfig {
    /// Query grid side `G` (12 at 64 px, 16 at 256 px in the paper).
    pub grid: usize,
    /// Frames the tracker runs over; fewer observed frames are repeated uniformly up to it.
    pub window: usize,
    /// Lucas–Kanade window half-width in pixels.
    pub radius: usize,
    /// Pyramid levels (each halves the resolution).
    pub levels: usize,
    /// Forward–backward error (pixels) at which the confidence falls to `e^{-1/2}`.
    pub fb_sigma: f32,
    /// Mean absolute grey residual of the aligned window at which the confidence falls to `e^{-1}`.
    pub residual_scale: f32,
}

impl TrackerConfig {
    /// The paper's grid for a frame side: 12 at 64 px, 16 at 256 px and above.
    pub fn for_size(size: usize) -> Self {
        TrackerConfig {
            grid: if size >= 256 { 16 } else { 12 },
            window: 8,
            radius: 4,
            levels: if size >= 256 { 4 } else { 3 },
            fb_sigma: 0.5,
            residual_scale: 0.03,
        }
    }
}

/// A grey image with bilinear sampling.
#[derive(Debug, Clone)]
struct Grey {
    h: usize,
    w: usize,
    v: Vec<f32>,
}

impl Grey {
    /// Luma of a planar RGB frame in `[-1, 1]`, mapped to `[0, 1]`.
    fn from_planar(frame: &[f32], h: usize, w: usize) -> Self {
        let n = h * w;
        let v = (0..n).map(|i| (0.299 * frame[i] + 0.587 * frame[n + i] + 0.114 * frame[2 * n + i] + 1.0) / 2.0).collect();
        Grey { h, w, v }
    }

    fn get(&self, x: isize, y: isize) -> f32 {
        let x = x.clamp(0, self.w as isize - 1) as usize;
        let y = y.clamp(0, self.h as isize - 1) as usize;
        self.v[y * self.w + x]
    }

    /// Bilinear sample at `(x, y)` (edge values repeat outside).
    fn sample(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (x0, y0) = (x0 as isize, y0 as isize);
        let top = self.get(x0, y0) * (1.0 - fx) + self.get(x0 + 1, y0) * fx;
        let bottom = self.get(x0, y0 + 1) * (1.0 - fx) + self.get(x0 + 1, y0 + 1) * fx;
        top * (1.0 - fy) + bottom * fy
    }

    /// Half resolution: 2×2 means of a [1 2 1]-smoothed image.
    fn down(&self) -> Self {
        let (h, w) = (self.h.div_ceil(2), self.w.div_ceil(2));
        let smooth = |x: isize, y: isize| {
            let mut acc = 0.0;
            for (dy, wy) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                for (dx, wx) in [(-1, 1.0), (0, 2.0), (1, 1.0)] {
                    acc += wy * wx * self.get(x + dx, y + dy);
                }
            }
            acc / 16.0
        };
        let v = (0..h * w)
            .map(|i| {
                let (y, x) = ((i / w) as isize * 2, (i % w) as isize * 2);
                (smooth(x, y) + smooth(x + 1, y) + smooth(x, y + 1) + smooth(x + 1, y + 1)) / 4.0
            })
            .collect();
        Grey { h, w, v }
    }
}

fn pyramid(g: Grey, levels: usize) -> Vec<Grey> {
    let mut out = vec![g];
    while out.len() < levels && out.last().is_some_and(|g| g.h >= 16 && g.w >= 16) {
        let next = out.last().expect("non-empty").down();
        out.push(next);
    }
    out
}

/// Lucas–Kanade refinement of the displacement of `p` from `a` to `b` at one level, starting
/// from `d`; `None` when the window has no texture to track.
fn lk_level(a: &Grey, b: &Grey, p: [f32; 2], mut d: [f32; 2], r: usize) -> Option<[f32; 2]> {
    let r = r as isize;
    let mut grads = Vec::with_capacity(((2 * r + 1) * (2 * r + 1)) as usize);
    let (mut gxx, mut gxy, mut gyy) = (0.0f32, 0.0f32, 0.0f32);
    for dy in -r..=r {
        for dx in -r..=r {
            let (x, y) = (p[0] + dx as f32, p[1] + dy as f32);
            let ix = (a.sample(x + 1.0, y) - a.sample(x - 1.0, y)) / 2.0;
            let iy = (a.sample(x, y + 1.0) - a.sample(x, y - 1.0)) / 2.0;
            gxx += ix * ix;
            gxy += ix * iy;
            gyy += iy * iy;
            grads.push((x, y, ix, iy, a.sample(x, y)));
        }
    }
    let det = gxx * gyy - gxy * gxy;
    // Smallest eigenvalue of the structure tensor per window pixel: flat or edge-only
    // windows cannot be tracked.
    let trace = gxx + gyy;
    let min_eig = (trace - ((gxx - gyy).powi(2) + 4.0 * gxy * gxy).sqrt()) / 2.0;
    if det.abs() < 1e-12 || min_eig / (grads.len() as f32) < 1e-6 {
        return None;
    }
    for _ in 0..30 {
        let (mut bx, mut by) = (0.0f32, 0.0f32);
        for &(x, y, ix, iy, va) in &grads {
            let diff = va - b.sample(x + d[0], y + d[1]);
            bx += diff * ix;
            by += diff * iy;
        }
        let step = [(gyy * bx - gxy * by) / det, (gxx * by - gxy * bx) / det];
        d = [d[0] + step[0], d[1] + step[1]];
        if step[0].abs() + step[1].abs() < 1e-3 {
            break;
        }
    }
    Some(d)
}

/// Pyramidal LK: where `p` of pyramid `a` went in pyramid `b`.
fn lk(a: &[Grey], b: &[Grey], p: [f32; 2], r: usize) -> Option<[f32; 2]> {
    let mut d = [0.0f32; 2];
    for level in (0..a.len().min(b.len())).rev() {
        let s = (1 << level) as f32;
        let pl = [p[0] / s, p[1] / s];
        d = lk_level(&a[level], &b[level], pl, d, r)?;
        if level > 0 {
            d = [d[0] * 2.0, d[1] * 2.0];
        }
    }
    let q = [p[0] + d[0], p[1] + d[1]];
    let (w, h) = (a[0].w as f32, a[0].h as f32);
    (q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= w - 1.0 && q[1] <= h - 1.0).then_some(q)
}

/// Mean absolute grey difference between the window at `p` in `a` and at `q` in `b`: near
/// zero when the whole window moved as one, large when it straddles a moving edge (which
/// forward–backward consistency alone does not catch: both directions follow the edge).
fn residual(a: &Grey, b: &Grey, p: [f32; 2], q: [f32; 2], r: usize) -> f32 {
    let r = r as isize;
    let mut sum = 0.0;
    for dy in -r..=r {
        for dx in -r..=r {
            let (dx, dy) = (dx as f32, dy as f32);
            sum += (a.sample(p[0] + dx, p[1] + dy) - b.sample(q[0] + dx, q[1] + dy)).abs();
        }
    }
    sum / ((2 * r + 1) * (2 * r + 1)) as f32
}

/// The query grid on the first frame: `G × G` points, `W/64` pixels in from the border.
pub fn query_grid(grid: usize, h: usize, w: usize) -> Vec<[f32; 2]> {
    let margin = (w / 64).max(1) as f32;
    let coord = |i: usize, n: usize| if grid == 1 { (n as f32 - 1.0) / 2.0 } else { margin + i as f32 * (n as f32 - 1.0 - 2.0 * margin) / (grid - 1) as f32 };
    (0..grid * grid).map(|k| [coord(k % grid, w), coord(k / grid, h)]).collect()
}

/// Indices of `t` frames stretched to at least `window` by repeating frames uniformly.
pub fn stretch(t: usize, window: usize) -> Vec<usize> {
    if t >= window {
        (0..t).collect()
    } else {
        (0..window).map(|i| i * t / window).collect()
    }
}

/// Step confidence below which a point counts as lost.
const LOST: f32 = 0.5;

/// Tracks the grid through `frames` (`t` planar frames of `h × w`), frames repeated up to the
/// tracker's window when fewer are given. A step's confidence is the product of its
/// forward–backward consistency and its photometric residual terms, and a frame's confidence
/// the lowest of its steps so far.
pub fn track(frames: &[f32], t: usize, h: usize, w: usize, cfg: &TrackerConfig) -> Tracks {
    let n_px = 3 * h * w;
    let order = stretch(t, cfg.window);
    let pyramids: Vec<Vec<Grey>> = (0..t).map(|f| pyramid(Grey::from_planar(&frames[f * n_px..(f + 1) * n_px], h, w), cfg.levels)).collect();
    let queries = query_grid(cfg.grid, h, w);
    let n = queries.len();
    let mut points = queries.clone();
    let mut conf = vec![1.0f32; n];
    let mut alive = vec![true; n];
    for pair in order.windows(2) {
        let (a, b) = (&pyramids[pair[0]], &pyramids[pair[1]]);
        let last = points.len() - n;
        for i in 0..n {
            let p = points[last + i];
            let step = alive[i].then(|| lk(a, b, p, cfg.radius)).flatten();
            let (q, c) = match step {
                Some(q) => match lk(b, a, q, cfg.radius) {
                    Some(back) => {
                        let e2 = (back[0] - p[0]).powi(2) + (back[1] - p[1]).powi(2);
                        let fb = (-e2 / (2.0 * cfg.fb_sigma * cfg.fb_sigma)).exp();
                        let res = residual(&a[0], &b[0], p, q, cfg.radius) / cfg.residual_scale;
                        (q, fb * (-res * res).exp())
                    }
                    None => (q, 0.0),
                },
                None => {
                    alive[i] = false;
                    (p, 0.0)
                }
            };
            // LK never re-finds a lost point: once a step is doubtful, so is the rest, and a
            // lost point stays where it was last seen (its bogus last step would otherwise
            // count as motion).
            let c = c.min(conf[last + i]);
            let q = if c < LOST {
                alive[i] = false;
                p
            } else {
                q
            };
            points.push(q);
            conf.push(c);
        }
    }
    Tracks { t: order.len(), n, points, conf }
}

/// Which tracks make the prompt: mean confidence at least `min_conf`, and a displacement
/// over `dt` frames (fewer when the track is shorter) that reaches `min_disp` pixels at some
/// time (static points never do).
pub fn dynamic_tracks(tracks: &Tracks, min_conf: f32, dt: usize, min_disp: f32) -> Vec<usize> {
    let dt = dt.min(tracks.t.saturating_sub(1)).max(1);
    (0..tracks.n)
        .filter(|&i| tracks.mean_conf(i) >= min_conf)
        .filter(|&i| {
            (0..tracks.t.saturating_sub(dt)).any(|f| {
                let (a, b) = (tracks.at(f, i), tracks.at(f + dt, i));
                ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt() >= min_disp
            })
        })
        .collect()
}

/// Colour of a track segment at time fraction `s ∈ [0, 1]`: blue → green → red, in `[-1, 1]`.
fn time_colour(s: f32) -> [f32; 3] {
    let rgb = if s < 0.5 { [0.0, 2.0 * s, 1.0 - 2.0 * s] } else { [2.0 * s - 1.0, 2.0 - 2.0 * s, 0.0] };
    rgb.map(|c| 2.0 * c - 1.0)
}

fn put(img: &mut [f32], h: usize, w: usize, x: f32, y: f32, rgb: [f32; 3]) {
    let (xi, yi) = (x.round(), y.round());
    if xi < 0.0 || yi < 0.0 || xi >= w as f32 || yi >= h as f32 {
        return;
    }
    let i = yi as usize * w + xi as usize;
    for (c, v) in rgb.iter().enumerate() {
        img[c * h * w + i] = *v;
    }
}

/// The motion prompt: `kept` tracks drawn as polylines (one pixel wide, coloured by time) on
/// `frame` (planar `[3, h, w]` in `[-1, 1]`).
pub fn draw_prompt(frame: &[f32], h: usize, w: usize, tracks: &Tracks, kept: &[usize]) -> Vec<f32> {
    let mut img = frame.to_vec();
    let span = (tracks.t - 1).max(1) as f32;
    for &i in kept {
        for f in 0..tracks.t.saturating_sub(1) {
            let (a, b) = (tracks.at(f, i), tracks.at(f + 1, i));
            let colour = time_colour((f as f32 + 0.5) / span);
            let steps = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).max(1);
            for k in 0..=steps {
                let u = k as f32 / steps as f32;
                put(&mut img, h, w, a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), colour);
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth periodic texture evaluated at `(x − ox, y − oy)`: an exact sub-pixel shift.
    fn texture(h: usize, w: usize, ox: f32, oy: f32) -> Vec<f32> {
        let mut f = vec![0f32; 3 * h * w];
        for y in 0..h {
            for x in 0..w {
                let (u, v) = (x as f32 - ox, y as f32 - oy);
                let g = 0.5 * (0.37 * u).sin() * (0.29 * v).cos() + 0.3 * (0.21 * u + 0.17 * v).sin() + 0.2 * (0.53 * v - 0.11 * u).cos();
                for c in 0..3 {
                    f[c * h * w + y * w + x] = g * 0.9;
                }
            }
        }
        f
    }

    /// A texture translated by (0.7, −0.45) px per frame.
    #[test]
    fn subpixel_translation_is_recovered_within_a_tenth_of_a_pixel() {
        let (h, w, t) = (64, 64, 4);
        let (vx, vy) = (0.7f32, -0.45f32);
        let frames: Vec<f32> = (0..t).flat_map(|f| texture(h, w, vx * f as f32, vy * f as f32)).collect();
        let cfg = TrackerConfig { window: 4, ..TrackerConfig::for_size(64) };
        let tracks = track(&frames, t, h, w, &cfg);
        assert_eq!((tracks.t, tracks.n), (4, 144));
        let mut checked = 0;
        for i in 0..tracks.n {
            let p0 = tracks.at(0, i);
            // Points whose LK window stays inside the frame (the texture is not defined beyond).
            if p0[0] < 8.0 || p0[1] < 8.0 || p0[0] > 55.0 || p0[1] > 55.0 {
                continue;
            }
            for f in 1..t {
                let p = tracks.at(f, i);
                let (ex, ey) = (p[0] - (p0[0] + vx * f as f32), p[1] - (p0[1] + vy * f as f32));
                assert!(ex.abs() < 0.1 && ey.abs() < 0.1, "point {i} frame {f}: error ({ex:.3}, {ey:.3})");
                assert!(tracks.conf[f * tracks.n + i] > 0.9);
            }
            checked += 1;
        }
        assert!(checked >= 64, "{checked} interior points");
    }

    /// Static background, one moving object; only tracks
    /// on the object survive the filters.
    #[test]
    fn only_tracks_on_the_moving_object_survive() {
        let (h, w, t) = (64, 64, 6);
        let background = texture(h, w, 0.0, 0.0);
        let object_at = |f: usize| (10.0 + 2.5 * f as f32, 20.0 + 1.5 * f as f32); // top-left corner
        let size = 20.0;
        let frames: Vec<f32> = (0..t)
            .flat_map(|f| {
                let (ox, oy) = object_at(f);
                let mut img = background.clone();
                for y in 0..h {
                    for x in 0..w {
                        let (u, v) = (x as f32 - ox, y as f32 - oy);
                        if (0.0..size).contains(&u) && (0.0..size).contains(&v) {
                            // A smooth pattern of its own, brighter than the background.
                            let g = 0.5 + 0.4 * (0.45 * u).sin() * (0.35 * v + 0.5).cos();
                            for c in 0..3 {
                                img[c * h * w + y * w + x] = g;
                            }
                        }
                    }
                }
                img
            })
            .collect();
        let cfg = TrackerConfig { window: 6, ..TrackerConfig::for_size(64) };
        let tracks = track(&frames, t, h, w, &cfg);
        let diag = ((h * h + w * w) as f32).sqrt();
        let kept = dynamic_tracks(&tracks, 0.8, 4, 0.02 * diag);
        assert!(kept.len() >= 4, "some object tracks kept: {kept:?}");
        let (ox, oy) = object_at(0);
        for &i in &kept {
            let p = tracks.at(0, i);
            assert!(
                p[0] >= ox - 1.0 && p[0] <= ox + size && p[1] >= oy - 1.0 && p[1] <= oy + size,
                "kept track {i} starts at {p:?}, off the object at ({ox}, {oy})"
            );
        }
    }

    #[test]
    fn frames_repeat_uniformly_and_the_grid_keeps_its_margin() {
        assert_eq!(stretch(2, 8), vec![0, 0, 0, 0, 1, 1, 1, 1]);
        assert_eq!(stretch(9, 8), (0..9).collect::<Vec<_>>());
        let g = query_grid(12, 256, 256);
        assert_eq!(g[0], [4.0, 4.0]);
        assert_eq!(g[143], [251.0, 251.0]);
    }

    #[test]
    fn a_prompt_draws_kept_tracks_only() {
        let tracks = Tracks { t: 2, n: 2, points: vec![[1.0, 1.0], [5.0, 5.0], [3.0, 1.0], [5.0, 5.0]], conf: vec![1.0; 4] };
        let frame = vec![0.0f32; 3 * 8 * 8];
        let img = draw_prompt(&frame, 8, 8, &tracks, &[0]);
        let changed: Vec<usize> = (0..64).filter(|&i| img[i] != 0.0 || img[64 + i] != 0.0 || img[128 + i] != 0.0).collect();
        assert_eq!(changed, vec![9, 10, 11], "the segment (1,1)→(3,1) only");
    }
}
