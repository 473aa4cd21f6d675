//! Least-squares fit of a scaling law `L(N) = a·N^(−α) + c`.
//!
//! For a fixed α the model is linear in (a, c), so α is found by a coarse-to-fine search and
//! (a, c) by ordinary least squares at each candidate.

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
    }
}
