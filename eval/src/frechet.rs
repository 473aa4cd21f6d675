//! The Fréchet distance between two Gaussians fitted to feature sets (FVD on I3D features):
//! `‖μ₁ − μ₂‖² + tr(Σ₁ + Σ₂ − 2·(Σ₁Σ₂)^½)`.
//!
//! Two exact routes to `tr((Σ₁Σ₂)^½)`:
//! - covariance: the sum of the square roots of the eigenvalues of the symmetric
//!   `Σ₁^½ Σ₂ Σ₁^½` (same spectrum as `Σ₁Σ₂`, and stable); `dim × dim` work.
//! - Gram: with centred rows `X₁ (n₁ × dim)` and `X₂`, `Σ₂Σ₁ = X₂ᵀ (X₂X₁ᵀ) X₁ / c` has the
//!   non-zero spectrum of `M Mᵀ / c` for `M = X₂X₁ᵀ (n₂ × n₁)`, `c = (n₁ − 1)(n₂ − 1)`, so the
//!   trace is the sum of `M`'s singular values over `√c`; `n₂ × n₁` work. With a few dozen test
//!   videos and 400 I3D features this is what makes a bootstrap over videos affordable.

use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// Mean and covariance (`n − 1` normalisation, as numpy's `np.cov`) of `rows × dim` features.
pub fn gaussian(features: &[f64], dim: usize) -> (DVector<f64>, DMatrix<f64>) {
    let (mean, centred) = centre(features, dim);
    let cov = centred.transpose() * &centred / (centred.nrows() as f64 - 1.0);
    (mean, cov)
}

/// The row mean and the rows less it, as an `n × dim` matrix.
fn centre(features: &[f64], dim: usize) -> (DVector<f64>, DMatrix<f64>) {
    let n = features.len() / dim;
    assert!(n >= 2 && features.len() == n * dim, "need at least two feature rows of width {dim}, got {} values", features.len());
    let x = DMatrix::from_row_slice(n, dim, features);
    let mean = x.row_mean().transpose();
    let centred = DMatrix::from_fn(n, dim, |i, j| x[(i, j)] - mean[j]);
    (mean, centred)
}

/// Square root of a symmetric positive semi-definite matrix (negative round-off clipped).
fn sqrt_psd(m: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = SymmetricEigen::new(m.clone());
    let roots = eig.eigenvalues.map(|v| v.max(0.0).sqrt());
    &eig.eigenvectors * DMatrix::from_diagonal(&roots) * eig.eigenvectors.transpose()
}

/// Fréchet distance between `N(mu1, s1)` and `N(mu2, s2)`.
pub fn frechet_distance(mu1: &DVector<f64>, s1: &DMatrix<f64>, mu2: &DVector<f64>, s2: &DMatrix<f64>) -> f64 {
    let r = sqrt_psd(s1);
    let inner = &r * s2 * &r;
    let inner = (&inner + inner.transpose()) * 0.5;
    let tr_sqrt: f64 = SymmetricEigen::new(inner).eigenvalues.iter().map(|v| v.max(0.0).sqrt()).sum();
    (mu1 - mu2).norm_squared() + s1.trace() + s2.trace() - 2.0 * tr_sqrt
}

/// The same distance from the feature rows through their cross-Gram matrix.
fn frechet_by_gram(a: &[f64], b: &[f64], dim: usize) -> f64 {
    let (mu1, x1) = centre(a, dim);
    let (mu2, x2) = centre(b, dim);
    let (c1, c2) = (x1.nrows() as f64 - 1.0, x2.nrows() as f64 - 1.0);
    let cross = &x2 * x1.transpose(); // [n2, n1]
    let tr_sqrt = cross.singular_values().sum() / (c1 * c2).sqrt();
    (mu1 - mu2).norm_squared() + x1.norm_squared() / c1 + x2.norm_squared() / c2 - 2.0 * tr_sqrt
}

/// FVD of two feature sets of width `dim` (rows × dim, row-major), by whichever exact route
/// is smaller: the Gram route while both sets have fewer rows than `dim`.
pub fn feature_distance(a: &[f64], b: &[f64], dim: usize) -> f64 {
    if a.len() / dim < dim && b.len() / dim < dim {
        return frechet_by_gram(a, b, dim);
    }
    let (m1, s1) = gaussian(a, dim);
    let (m2, s2) = gaussian(b, dim);
    frechet_distance(&m1, &s1, &m2, &s2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn one_dimensional_gaussians_by_hand() {
        // N(0, 1) vs N(3, 4): 9 + 1 + 4 − 2·2 = 10.
        let (m1, s1) = (DVector::from_vec(vec![0.0]), DMatrix::from_vec(1, 1, vec![1.0]));
        let (m2, s2) = (DVector::from_vec(vec![3.0]), DMatrix::from_vec(1, 1, vec![4.0]));
        assert!((frechet_distance(&m1, &s1, &m2, &s2) - 10.0).abs() < 1e-12);
        assert!(frechet_distance(&m1, &s1, &m1, &s1).abs() < 1e-12);
    }

    fn features(rows: usize, dim: usize, shift: f64, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..rows * dim).map(|i| rng.random::<f64>() * (1.0 + (i % dim) as f64 / dim as f64) + shift).collect()
    }

    /// Fewer rows than features (24 test videos, 8 samples each, 40 features): the Gram route
    /// agrees with the covariance route, which it replaces in that case.
    #[test]
    fn gram_route_equals_covariance_route() {
        let dim = 40;
        for (n1, n2, shift) in [(24, 24, 0.0), (192, 24, 0.3), (5, 9, -1.0)] {
            let (a, b) = (features(n1, dim, shift, 1), features(n2, dim, 0.0, 2));
            let (m1, s1) = gaussian(&a, dim);
            let (m2, s2) = gaussian(&b, dim);
            let by_cov = frechet_distance(&m1, &s1, &m2, &s2);
            let by_gram = frechet_by_gram(&a, &b, dim);
            // The covariance route's eigenvalues of a rank-deficient product carry round-off
            // of about 1e-8 relative; the Gram route takes the singular values of a small matrix.
            assert!((by_cov - by_gram).abs() <= 1e-6 * by_cov.abs().max(1.0), "{n1}×{n2}: {by_cov} vs {by_gram}");
        }
    }

    #[test]
    fn identical_feature_sets_are_at_distance_zero() {
        for (rows, dim) in [(24, 400), (500, 8)] {
            let a = features(rows, dim, 0.5, 3);
            let scale = a.iter().map(|x| x * x).sum::<f64>() / rows as f64;
            let d = feature_distance(&a, &a, dim);
            assert!(d.abs() <= 1e-9 * scale, "{rows}×{dim}: {d}");
        }
    }
}
