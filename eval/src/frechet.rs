//! The Fréchet distance between two Gaussians fitted to feature sets (FVD on I3D features):
//! `‖μ₁ − μ₂‖² + tr(Σ₁ + Σ₂ − 2·(Σ₁Σ₂)^½)`, with `tr((Σ₁Σ₂)^½)` taken as the sum of the square
//! roots of the eigenvalues of the symmetric `Σ₁^½ Σ₂ Σ₁^½` (same spectrum, and stable).

use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// Mean and covariance (`n − 1` normalisation, as numpy's `np.cov`) of `rows × dim` features.
pub fn gaussian(features: &[f64], dim: usize) -> (DVector<f64>, DMatrix<f64>) {
    let n = features.len() / dim;
    assert!(n >= 2 && features.len() == n * dim, "need at least two feature rows of width {dim}");
    let x = DMatrix::from_row_slice(n, dim, features);
    let mean = x.row_mean().transpose();
    let centred = DMatrix::from_fn(n, dim, |i, j| x[(i, j)] - mean[j]);
    let cov = centred.transpose() * &centred / (n as f64 - 1.0);
    (mean, cov)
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

/// FVD of two feature sets of width `dim`.
pub fn feature_distance(a: &[f64], b: &[f64], dim: usize) -> f64 {
    let (m1, s1) = gaussian(a, dim);
    let (m2, s2) = gaussian(b, dim);
    frechet_distance(&m1, &s1, &m2, &s2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dimensional_gaussians_by_hand() {
        // N(0, 1) vs N(3, 4): 9 + 1 + 4 − 2·2 = 10.
        let (m1, s1) = (DVector::from_vec(vec![0.0]), DMatrix::from_vec(1, 1, vec![1.0]));
        let (m2, s2) = (DVector::from_vec(vec![3.0]), DMatrix::from_vec(1, 1, vec![4.0]));
        assert!((frechet_distance(&m1, &s1, &m2, &s2) - 10.0).abs() < 1e-12);
        assert!(frechet_distance(&m1, &s1, &m1, &s1).abs() < 1e-12);
    }
}
