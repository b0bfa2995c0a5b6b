//! Test helpers. nalgebra 0.35 implements approx 0.5 traits, not the workspace's approx 0.7, so closeness is
//! checked here by maximum absolute difference.

use nalgebra::SMatrix;

/// Values whose distance is the largest absolute difference of their entries.
pub(crate) trait MaxAbsDiff {
    /// Largest absolute entry-wise difference (NaN propagates as infinity).
    fn max_abs_diff(&self, other: &Self) -> f64;
}

impl MaxAbsDiff for f64 {
    fn max_abs_diff(&self, other: &Self) -> f64 {
        let d = (self - other).abs();
        if d.is_nan() { f64::INFINITY } else { d }
    }
}

impl<const R: usize, const C: usize> MaxAbsDiff for SMatrix<f64, R, C> {
    fn max_abs_diff(&self, other: &Self) -> f64 {
        self.iter()
            .zip(other.iter())
            .map(|(a, b)| a.max_abs_diff(b))
            .fold(0.0, f64::max)
    }
}

/// Asserts `|a - b|_max <= tol` for f64 scalars and nalgebra matrices/vectors.
macro_rules! assert_near {
    ($a:expr, $b:expr, $tol:expr) => {
        match (&$a, &$b, $tol) {
            (a, b, tol) => {
                let d = $crate::test_util::MaxAbsDiff::max_abs_diff(a, b);
                assert!(
                    d <= tol,
                    "assert_near failed: max |a - b| = {d:e} > {tol:e}\n a = {a:?}\n b = {b:?}"
                );
            }
        }
    };
}
pub(crate) use assert_near;
