//! Principal component analysis of summarizer states (nalgebra's symmetric eigendecomposition of
//! the covariance matrix: the state sizes are at most a few hundred, so the d x d matrix is small).

use nalgebra::{DMatrix, SymmetricEigen};

#[derive(Clone, Debug)]
pub struct Pca {
    /// Mean of the data (length d).
    pub mean: Vec<f64>,
    /// Principal directions, unit length, by decreasing variance (k rows of length d). Each is
    /// signed so that its largest-magnitude entry is positive, so repeated runs draw alike.
    pub components: Vec<Vec<f64>>,
    /// Variance along each component.
    pub variances: Vec<f64>,
    /// Share of the total variance of each component (0 when the data has none).
    pub explained: Vec<f64>,
}

impl Pca {
    /// Fit `k` components (at most d) to the rows of `data` (all of one length d, at least one).
    pub fn fit(data: &[Vec<f64>], k: usize) -> Pca {
        let n = data.len();
        let d = data.first().map_or(0, |r| r.len());
        let mut mean = vec![0.0; d];
        for r in data {
            for (m, x) in mean.iter_mut().zip(r) {
                *m += x / n as f64;
            }
        }
        let x = DMatrix::from_fn(n, d, |i, j| data[i][j] - mean[j]);
        let cov = (x.transpose() * &x) / (n.max(2) - 1) as f64;
        let eig = SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..d).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let total: f64 = eig.eigenvalues.iter().map(|v| v.max(0.0)).sum();
        let k = k.min(d);
        let mut components = Vec::with_capacity(k);
        let mut variances = Vec::with_capacity(k);
        for &i in order.iter().take(k) {
            let mut v: Vec<f64> = eig.eigenvectors.column(i).iter().cloned().collect();
            let big = v.iter().cloned().fold(0.0f64, |a, b| if b.abs() > a.abs() { b } else { a });
            if big < 0.0 {
                v.iter_mut().for_each(|x| *x = -*x);
            }
            components.push(v);
            variances.push(eig.eigenvalues[i].max(0.0));
        }
        let explained = variances.iter().map(|v| if total > 0.0 { v / total } else { 0.0 }).collect();
        Pca { mean, components, variances, explained }
    }

    /// Coordinates of `x` along the components.
    pub fn project(&self, x: &[f64]) -> Vec<f64> {
        self.components
            .iter()
            .map(|c| c.iter().zip(x.iter().zip(&self.mean)).map(|(c, (x, m))| c * (x - m)).sum())
            .collect()
    }
}
