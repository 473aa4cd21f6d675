//! Least-squares fits of a scaling law: `L(N) = a·N^(−α) + c`, and the pure power law
//! `L(N) = a·N^(−α)` with the exponent's standard error and interval.
//!
//! For a fixed α the first is linear in (a, c), so α is found by a coarse-to-fine search and
//! (a, c) by ordinary least squares at each candidate. With three sizes it has no residual
//! degrees of freedom, so no interval; the second is a straight line in log-log space, whose
//! slope has the textbook standard error with `k − 2` degrees of freedom.

/// A fitted law and its residual.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PowerLaw {
    /// Scale `a`.
    pub a: f64,
    /// Exponent `α`.
    pub alpha: f64,
    /// Irreducible loss `c`.
    pub c: f64,
    /// Sum of squared residuals.
    pub sse: f64,
}

impl PowerLaw {
    /// `a·n^(−α) + c`.
    pub fn eval(&self, n: f64) -> f64 {
        self.a * n.powf(-self.alpha) + self.c
    }
}

/// Best (a, c) for a fixed α, and its residual.
fn solve(points: &[(f64, f64)], alpha: f64) -> PowerLaw {
    let k = points.len() as f64;
    let (mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0);
    for &(n, l) in points {
        let x = n.powf(-alpha);
        sx += x;
        sy += l;
        sxx += x * x;
        sxy += x * l;
    }
    let det = k * sxx - sx * sx;
    let a = if det.abs() > 1e-300 { (k * sxy - sx * sy) / det } else { 0.0 };
    let c = (sy - a * sx) / k;
    let law = PowerLaw { a, alpha, c, sse: 0.0 };
    let sse = points.iter().map(|&(n, l)| (law.eval(n) - l).powi(2)).sum();
    PowerLaw { sse, ..law }
}

/// Fits `points` of (parameters, loss); `None` with fewer than 3 points (three unknowns).
pub fn fit_power_law(points: &[(f64, f64)]) -> Option<PowerLaw> {
    if points.len() < 3 {
        return None;
    }
    let mut best = solve(points, 0.5);
    let (mut lo, mut hi) = (1e-3, 3.0);
    for _ in 0..6 {
        let step = (hi - lo) / 200.0;
        for i in 0..=200 {
            let cand = solve(points, lo + step * i as f64);
            if cand.sse < best.sse {
                best = cand;
            }
        }
        lo = (best.alpha - 2.0 * step).max(1e-6);
        hi = best.alpha + 2.0 * step;
    }
    Some(best)
}

/// A pure power law `L = a·x^(−α)` fitted by least squares on `(ln x, ln L)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogLogFit {
    /// Scale `a`.
    pub a: f64,
    /// Exponent `α`.
    pub alpha: f64,
    /// Standard error of `α`.
    pub alpha_se: f64,
    /// 90 % interval of `α`: `α ± t(0.95, k − 2)·se`.
    pub alpha_ci90: [f64; 2],
    /// Points fitted.
    pub points: usize,
}

impl LogLogFit {
    /// `a·x^(−α)`.
    pub fn eval(&self, x: f64) -> f64 {
        self.a * x.powf(-self.alpha)
    }
}

/// Fits `points` of (x, loss), both positive; `None` with fewer than 3 points (a line through
/// two has no error to estimate) or a non-positive value.
pub fn fit_log_log(points: &[(f64, f64)]) -> Option<LogLogFit> {
    let k = points.len();
    if k < 3 || points.iter().any(|&(x, l)| x <= 0.0 || l <= 0.0) {
        return None;
    }
    let logs: Vec<(f64, f64)> = points.iter().map(|&(x, l)| (x.ln(), l.ln())).collect();
    let mean_x = logs.iter().map(|p| p.0).sum::<f64>() / k as f64;
    let mean_y = logs.iter().map(|p| p.1).sum::<f64>() / k as f64;
    let sxx: f64 = logs.iter().map(|p| (p.0 - mean_x).powi(2)).sum();
    let sxy: f64 = logs.iter().map(|p| (p.0 - mean_x) * (p.1 - mean_y)).sum();
    let slope = sxy / sxx;
    let intercept = mean_y - slope * mean_x;
    let sse: f64 = logs.iter().map(|p| (p.1 - intercept - slope * p.0).powi(2)).sum();
    let dof = k - 2;
    let alpha_se = (sse / dof as f64 / sxx).sqrt();
    let (alpha, half) = (-slope, t_95(dof) * alpha_se);
    Some(LogLogFit { a: intercept.exp(), alpha, alpha_se, alpha_ci90: [alpha - half, alpha + half], points: k })
}

/// Student's t 95th percentile (a two-sided 90 % interval) for `dof` degrees of freedom:
/// the table to 30, then the Cornish-Fisher expansion about the normal's 1.6449.
fn t_95(dof: usize) -> f64 {
    const TABLE: [f64; 30] = [
        6.3138, 2.9200, 2.3534, 2.1318, 2.0150, 1.9432, 1.8946, 1.8595, 1.8331, 1.8125, 1.7959, 1.7823, 1.7709, 1.7613, 1.7531, 1.7459, 1.7396, 1.7341, 1.7291,
        1.7247, 1.7207, 1.7171, 1.7139, 1.7109, 1.7081, 1.7056, 1.7033, 1.7011, 1.6991, 1.6973,
    ];
    match dof {
        0 => f64::INFINITY,
        d if d <= 30 => TABLE[d - 1],
        d => {
            let (z, n) = (1.6449_f64, d as f64);
            z + (z.powi(3) + z) / (4.0 * n) + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * n * n)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_known_parameters() {
        let truth = PowerLaw { a: 40.0, alpha: 0.35, c: 1.7, sse: 0.0 };
        let points: Vec<(f64, f64)> = [1e5, 3e5, 1e6, 3e6, 1e7].iter().map(|&n| (n, truth.eval(n))).collect();
        let fit = fit_power_law(&points).unwrap();
        assert!((fit.alpha - 0.35).abs() < 1e-3, "{fit:?}");
        assert!((fit.a - 40.0).abs() / 40.0 < 1e-2, "{fit:?}");
        assert!((fit.c - 1.7).abs() < 1e-3, "{fit:?}");
        assert!(fit.sse < 1e-8);
    }

    #[test]
    fn fewer_than_three_points_is_not_a_fit() {
        assert!(fit_power_law(&[(1.0, 2.0), (2.0, 1.0)]).is_none());
        assert!(fit_log_log(&[(1.0, 2.0), (2.0, 1.0)]).is_none());
    }

    /// Exact points give the law back with a zero-width interval.
    #[test]
    fn log_log_fit_recovers_an_exact_power_law() {
        let points: Vec<(f64, f64)> = [1e5, 1e6, 1e7].iter().map(|&n: &f64| (n, 30.0 * n.powf(-0.3))).collect();
        let fit = fit_log_log(&points).unwrap();
        assert!((fit.alpha - 0.3).abs() < 1e-12 && (fit.a - 30.0).abs() < 1e-9 && fit.alpha_se < 1e-12, "{fit:?}");
    }

    /// Points of a known law with 3 % multiplicative noise (a fixed stream): the exponent
    /// lies in its interval, and the interval is about as often right as it says. Over 400
    /// noisy sweeps of 5 sizes, between 85 and 95 % of the 90 % intervals hold the truth.
    #[test]
    fn the_interval_holds_the_true_exponent_as_often_as_it_says() {
        let mut state = 0x5eed_u64;
        let mut normal = || {
            // Box-Muller from two uniforms of a SplitMix64 stream.
            let mut uniform = || {
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
            };
            let (u, v) = (uniform().max(1e-300), uniform());
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        };
        let sizes = [3e5, 1e6, 3e6, 1e7, 3e7];
        let mut held = 0;
        for _ in 0..400 {
            let points: Vec<(f64, f64)> = sizes.iter().map(|&n: &f64| (n, 12.0 * n.powf(-0.25) * (0.03 * normal()).exp())).collect();
            let fit = fit_log_log(&points).unwrap();
            assert!(fit.alpha_ci90[0] < fit.alpha && fit.alpha < fit.alpha_ci90[1]);
            held += usize::from(fit.alpha_ci90[0] <= 0.25 && 0.25 <= fit.alpha_ci90[1]);
        }
        assert!((340..=380).contains(&held), "{held} of 400 intervals hold the true exponent");
    }

    #[test]
    fn t_quantiles_meet_the_normal() {
        assert_eq!(t_95(1), 6.3138);
        assert!((t_95(31) - 1.6955).abs() < 1e-3 && (t_95(1000) - 1.6464).abs() < 1e-3);
    }
}
