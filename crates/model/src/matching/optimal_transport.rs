//! Learnable log-domain optimal transport with a dustbin row and column (reference §5 step 4;
//! official `modules/sinkhorn/learnable_sinkhorn.py::LearnableLogOptimalTransport`).

use burn::module::{Module, Param};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

/// The masking value of the official code: masked scores and marginals are set to `-INF`.
pub const INF: f32 = 1e12;

/// Settings of [`LearnableLogOptimalTransport`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimalTransportConfig {
    /// Sinkhorn iterations (official `model.num_sinkhorn_iterations`, 100).
    pub num_iterations: usize,
    /// Initial dustbin score alpha (official init 1.0).
    pub init_alpha: f32,
}

impl Default for OptimalTransportConfig {
    fn default() -> Self {
        Self {
            num_iterations: 100,
            init_alpha: 1.0,
        }
    }
}

impl OptimalTransportConfig {
    /// Builds the module with alpha set to `init_alpha`.
    pub fn init(&self, device: &Device) -> LearnableLogOptimalTransport {
        LearnableLogOptimalTransport {
            alpha: Param::from_tensor(Tensor::from_data(
                TensorData::new(vec![self.init_alpha], [1]),
                device,
            )),
            num_iterations: self.num_iterations,
        }
    }
}

/// Log-domain Sinkhorn with one learnable dustbin score (state-dict key `alpha`, official shape
/// `[]`, stored here as `[1]`).
#[derive(Module, Debug)]
pub struct LearnableLogOptimalTransport {
    /// The dustbin score alpha, shape `[1]`.
    pub alpha: Param<Tensor<1>>,
    /// Number of Sinkhorn iterations.
    #[module(skip)]
    pub num_iterations: usize,
}

/// `log Σ_dim exp(x)`, with the max subtracted (detached) for stability.
pub(crate) fn logsumexp<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let max = x.clone().detach().max_dim(dim);
    (x - max.clone()).exp().sum_dim(dim).log() + max
}

impl LearnableLogOptimalTransport {
    /// The log assignment of every score matrix, with the dustbin row and column appended.
    ///
    /// Rows/columns whose mask is false are filled with `-1e12` (as are their marginals), so the
    /// output at entries touching them is about `-1e12`. The result is `Z + u + v - norm` with
    /// `norm = -log(n_valid_rows + n_valid_cols)` (official semantics).
    ///
    /// # Shapes
    /// - `scores`: `[B, M, N]`
    /// - `row_valid`: `[B, M]` (true = valid row), `col_valid`: `[B, N]`
    /// - returns `[B, M + 1, N + 1]`
    pub fn forward(
        &self,
        scores: Tensor<3>,
        row_valid: Tensor<2, Bool>,
        col_valid: Tensor<2, Bool>,
    ) -> Tensor<3> {
        let [batch, num_rows, num_cols] = scores.dims();
        let device = scores.device();
        let alpha = self.alpha.val().reshape([1, 1, 1]);

        // Padded score matrix Z: scores | alpha column, then an alpha row.
        let padded_col = alpha.clone().expand([batch, num_rows, 1]);
        let padded_row = alpha.expand([batch, 1, num_cols + 1]);
        let padded = Tensor::cat(
            vec![Tensor::cat(vec![scores, padded_col], 2), padded_row],
            1,
        );
        let dustbin_valid = Tensor::<2, Bool>::full([batch, 1], true, &device);
        let row_valid_padded = Tensor::cat(vec![row_valid.clone(), dustbin_valid.clone()], 1);
        let col_valid_padded = Tensor::cat(vec![col_valid.clone(), dustbin_valid], 1);
        let entry_valid = row_valid_padded
            .clone()
            .reshape([batch, num_rows + 1, 1])
            .expand([batch, num_rows + 1, num_cols + 1])
            .bool_and(
                col_valid_padded
                    .clone()
                    .reshape([batch, 1, num_cols + 1])
                    .expand([batch, num_rows + 1, num_cols + 1]),
            );
        let padded = padded.mask_fill(entry_valid.bool_not(), -INF);

        // Marginals: norm = -log(n_r + n_c); log_mu = [norm]*M ++ [log n_c + norm], likewise nu.
        let num_valid_rows = row_valid.float().sum_dim(1); // [B, 1]
        let num_valid_cols = col_valid.float().sum_dim(1);
        let norm = (num_valid_rows.clone() + num_valid_cols.clone())
            .log()
            .neg(); // [B, 1]
        let log_mu = Tensor::cat(
            vec![
                norm.clone().expand([batch, num_rows]),
                num_valid_cols.log() + norm.clone(),
            ],
            1,
        )
        .mask_fill(row_valid_padded.bool_not(), -INF);
        let log_nu = Tensor::cat(
            vec![
                norm.clone().expand([batch, num_cols]),
                num_valid_rows.log() + norm.clone(),
            ],
            1,
        )
        .mask_fill(col_valid_padded.bool_not(), -INF);

        // Log-domain Sinkhorn iterations, starting from u = v = 0.
        if crate::host::enabled(&padded) {
            let shape = [batch, num_rows + 1, num_cols + 1];
            use crate::host::HostView;
            let (log_mu, log_nu, norm) = (
                HostView::new(&log_mu),
                HostView::new(&log_nu),
                HostView::new(&norm),
            );
            return crate::host::in_place(padded, |z| {
                sinkhorn_fused(
                    z,
                    log_mu.values(),
                    log_nu.values(),
                    norm.values(),
                    shape,
                    self.num_iterations,
                );
            });
        }
        let log_mu = log_mu.reshape([batch, num_rows + 1, 1]);
        let log_nu = log_nu.reshape([batch, 1, num_cols + 1]);
        let mut u = Tensor::<3>::zeros([batch, num_rows + 1, 1], &device);
        let mut v = Tensor::<3>::zeros([batch, 1, num_cols + 1], &device);
        for _ in 0..self.num_iterations {
            u = log_mu.clone() - logsumexp(padded.clone() + v.clone(), 2);
            v = log_nu.clone() - logsumexp(padded.clone() + u.clone(), 1);
        }
        padded + u + v - norm.reshape([batch, 1, 1])
    }
}

/// The fused-kernel path of the Sinkhorn loop (see [`crate::host`]): the iterations of
/// [`LearnableLogOptimalTransport::forward`] per batch entry, on a matrix that stays in cache,
/// with the same max-shifted log-sum-exp; `z` becomes `z + u + v - norm`. Both updates run
/// along the rows of `z` or of its transpose, element-wise over the other axis, so that they
/// vectorise.
///
/// # Shapes
/// - `z`: `[B, R, C]` row-major, `log_mu`: `[B, R]`, `log_nu`: `[B, C]`, `norm`: `[B]`.
fn sinkhorn_fused(
    z: &mut [f32],
    log_mu: &[f32],
    log_nu: &[f32],
    norm: &[f32],
    [_, rows, cols]: [usize; 3],
    num_iterations: usize,
) {
    use rayon::prelude::*;
    z.par_chunks_mut(rows * cols)
        .enumerate()
        .for_each(|(b, z)| {
            let (mu, nu) = (&log_mu[b * rows..][..rows], &log_nu[b * cols..][..cols]);
            let mut z_t = vec![0.0f32; rows * cols];
            for (i, row) in z.chunks_exact(cols).enumerate() {
                for (j, &x) in row.iter().enumerate() {
                    z_t[j * rows + i] = x;
                }
            }
            let mut u = vec![0.0f32; rows];
            let mut v = vec![0.0f32; cols];
            let mut scratch = (vec![0.0f32; rows.max(cols)], vec![0.0f32; rows.max(cols)]);
            for _ in 0..num_iterations {
                log_marginal_update(&mut u, mu, &z_t, &v, &mut scratch);
                log_marginal_update(&mut v, nu, z, &u, &mut scratch);
            }
            for (row, &ui) in z.chunks_exact_mut(cols).zip(&u) {
                for (x, &vj) in row.iter_mut().zip(&v) {
                    *x = *x + ui + vj - norm[b];
                }
            }
        });
}

/// `out[i] = target[i] − log Σ_k exp(matrix[k, i] + shift[k])`, with the log-sum-exp shifted
/// by its maximum; `matrix` is `(len(shift), len(out))` row-major.
fn log_marginal_update(
    out: &mut [f32],
    target: &[f32],
    matrix: &[f32],
    shift: &[f32],
    (maxes, sums): &mut (Vec<f32>, Vec<f32>),
) {
    let n = out.len();
    let (maxes, sums) = (&mut maxes[..n], &mut sums[..n]);
    maxes.fill(f32::NEG_INFINITY);
    for (row, &s) in matrix.chunks_exact(n).zip(shift) {
        for (m, &x) in maxes.iter_mut().zip(row) {
            *m = m.max(x + s);
        }
    }
    sums.fill(0.0);
    for (row, &s) in matrix.chunks_exact(n).zip(shift) {
        for ((sum, &x), &m) in sums.iter_mut().zip(row).zip(maxes.iter()) {
            *sum += crate::host::exp(x + s - m);
        }
    }
    for (((o, &t), &sum), &m) in out
        .iter_mut()
        .zip(target)
        .zip(sums.iter())
        .zip(maxes.iter())
    {
        *o = t - (sum.ln() + m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{Fixture, assert_close_slice, tensor_values};

    fn bool_tensor(values: &[bool], shape: [usize; 2], device: &Device) -> Tensor<2, Bool> {
        Tensor::from_data(TensorData::new(values.to_vec(), shape), device)
    }

    /// Plain f64 Sinkhorn following the official code line by line.
    fn naive_log_ot(
        scores: &[f64],
        rows: usize,
        cols: usize,
        alpha: f64,
        row_valid: &[bool],
        col_valid: &[bool],
        iterations: usize,
    ) -> Vec<f64> {
        let inf = 1e12;
        let (r1, c1) = (rows + 1, cols + 1);
        let mut z = vec![0.0; r1 * c1];
        for i in 0..r1 {
            for j in 0..c1 {
                let row_ok = i == rows || row_valid[i];
                let col_ok = j == cols || col_valid[j];
                z[i * c1 + j] = if !(row_ok && col_ok) {
                    -inf
                } else if i < rows && j < cols {
                    scores[i * cols + j]
                } else {
                    alpha
                };
            }
        }
        let nr = row_valid.iter().filter(|&&v| v).count() as f64;
        let nc = col_valid.iter().filter(|&&v| v).count() as f64;
        let norm = -(nr + nc).ln();
        let mu: Vec<f64> = (0..r1)
            .map(|i| match i {
                i if i == rows => nc.ln() + norm,
                i if row_valid[i] => norm,
                _ => -inf,
            })
            .collect();
        let nu: Vec<f64> = (0..c1)
            .map(|j| match j {
                j if j == cols => nr.ln() + norm,
                j if col_valid[j] => norm,
                _ => -inf,
            })
            .collect();
        let lse = |values: &mut dyn Iterator<Item = f64>| {
            let values: Vec<f64> = values.collect();
            let max = values.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            max + values.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
        };
        let (mut u, mut v) = (vec![0.0; r1], vec![0.0; c1]);
        for _ in 0..iterations {
            for i in 0..r1 {
                u[i] = mu[i] - lse(&mut (0..c1).map(|j| z[i * c1 + j] + v[j]));
            }
            for j in 0..c1 {
                v[j] = nu[j] - lse(&mut (0..r1).map(|i| z[i * c1 + j] + u[i]));
            }
        }
        (0..r1 * c1)
            .map(|k| z[k] + u[k / c1] + v[k % c1] - norm)
            .collect()
    }

    #[test]
    fn log_optimal_transport_matches_official_fixture_on_valid_entries() {
        let Some(fx) = Fixture::open_or_skip(
            "matching_sinkhorn",
            "log_optimal_transport_matches_official_fixture_on_valid_entries",
        ) else {
            return;
        };
        let device = Device::flex();
        let mut ot = OptimalTransportConfig::default().init(&device);
        let report = fx.load_params(&mut ot, "").expect("alpha loads");
        assert!(report.unused_keys.is_empty(), "{:?}", report.unused_keys);
        let scores = fx.float::<3>("input.scores", &device);
        let row_valid = fx.int::<2>("input.row_masks", &device).equal_elem(1);
        let col_valid = fx.int::<2>("input.col_masks", &device).equal_elem(1);
        let output = tensor_values(&ot.forward(scores, row_valid, col_valid));
        let (expected, _) = fx.f32_values("output.log_assignment");
        let (valid, _) = fx.bool_values("buffer.valid_entries");
        let pick = |values: &[f32], keep: bool| -> Vec<f32> {
            values
                .iter()
                .zip(&valid)
                .filter(|(_, v)| **v == keep)
                .map(|(x, _)| *x)
                .collect()
        };
        let (atol, rtol) = fx.tolerance("output.log_assignment");
        assert_close_slice(
            &pick(&output, true),
            &pick(&expected, true),
            atol,
            rtol,
            "log_assignment (valid entries)",
        );
        assert!(pick(&output, false).iter().all(|&x| x < -1e11));
    }

    #[test]
    fn log_optimal_transport_matches_naive_f64_sinkhorn_and_its_marginals() {
        // Plain CPU: the fused loop; autodiff: the composed ops.
        for device in [Device::flex(), Device::flex().autodiff()] {
            check_against_naive(&device);
        }
    }

    fn check_against_naive(device: &Device) {
        let (rows, cols) = (4, 5);
        let scores: Vec<f32> = (0..rows * cols)
            .map(|k| ((k * 7 % 11) as f32 - 5.0) * 0.4)
            .collect();
        let row_valid = [true, true, false, true];
        let col_valid = [true, false, true, true, true];
        let mut ot = OptimalTransportConfig::default().init(device);
        ot.alpha = Param::from_tensor(Tensor::from_data(
            TensorData::new(vec![0.7f32], [1]),
            device,
        ));
        let output = tensor_values(&ot.forward(
            Tensor::from_data(TensorData::new(scores.clone(), [1, rows, cols]), device),
            bool_tensor(&row_valid, [1, rows], device),
            bool_tensor(&col_valid, [1, cols], device),
        ));
        let scores64: Vec<f64> = scores.iter().map(|&s| f64::from(s)).collect();
        let expected = naive_log_ot(&scores64, rows, cols, 0.7, &row_valid, &col_valid, 100);
        for (k, (&o, &e)) in output.iter().zip(&expected).enumerate() {
            if e > -1e10 {
                assert!((f64::from(o) - e).abs() < 2e-5, "entry {k}: {o} vs {e}");
            } else {
                assert!(o < -1e11, "masked entry {k} = {o}");
            }
        }
        // After the final column update the column marginals hold exactly: Σ_i exp(out) = nu·e^-norm.
        let norm = -((3 + 4) as f64).ln();
        for j in 0..=cols {
            let sum: f64 = (0..=rows)
                .map(|i| f64::from(output[i * (cols + 1) + j]).exp())
                .sum();
            let expected_sum = if j == cols {
                3.0
            } else if col_valid[j] {
                1.0
            } else {
                0.0
            };
            assert!(
                (sum - expected_sum).abs() < 1e-4,
                "column {j}: {sum} vs {expected_sum} (norm {norm})"
            );
        }
    }

    #[test]
    fn log_optimal_transport_gradients_match_central_differences() {
        let device = Device::flex().autodiff();
        let (rows, cols) = (3, 4);
        let scores: Vec<f32> = (0..rows * cols)
            .map(|k| ((k * 5 % 7) as f32 - 3.0) * 0.3)
            .collect();
        let weights: Vec<f32> = (0..(rows + 1) * (cols + 1))
            .map(|k| ((k * 3 % 5) as f32) * 0.25 - 0.4)
            .collect();
        let row_valid = [true, true, true];
        let col_valid = [true, true, false, true];
        let loss = |scores: &[f32], alpha: f32| {
            let ot = OptimalTransportConfig {
                num_iterations: 20,
                init_alpha: alpha,
            }
            .init(&device);
            let scores_tensor =
                Tensor::<3>::from_data(TensorData::new(scores.to_vec(), [1, rows, cols]), &device)
                    .require_grad();
            let out = ot.forward(
                scores_tensor.clone(),
                bool_tensor(&row_valid, [1, rows], &device),
                bool_tensor(&col_valid, [1, cols], &device),
            );
            // Weighted sum of the assignment probabilities (finite, smooth in scores and alpha).
            let w = Tensor::<3>::from_data(
                TensorData::new(weights.clone(), [1, rows + 1, cols + 1]),
                &device,
            );
            ((out.exp() * w).sum(), scores_tensor, ot)
        };
        let alpha = 0.9f32;
        let (value, scores_tensor, ot) = loss(&scores, alpha);
        let grads = value.backward();
        let grad_scores = scores_tensor.grad(&grads).expect("score gradient");
        let grad_scores = tensor_values(&grad_scores);
        let grad_alpha = tensor_values(&ot.alpha.val().grad(&grads).expect("alpha gradient"))[0];
        let eval = |scores: &[f32], alpha: f32| -> f64 {
            f64::from(tensor_values(&loss(scores, alpha).0)[0])
        };
        let h = 1e-2f32;
        for k in 0..rows * cols {
            let (mut plus, mut minus) = (scores.clone(), scores.clone());
            plus[k] += h;
            minus[k] -= h;
            let numeric = (eval(&plus, alpha) - eval(&minus, alpha)) / (2.0 * f64::from(h));
            let analytic = f64::from(grad_scores[k]);
            assert!(
                (numeric - analytic).abs() < 2e-3 + 2e-2 * numeric.abs(),
                "d/dscore[{k}]: analytic {analytic}, numeric {numeric}"
            );
        }
        let numeric = (eval(&scores, alpha + h) - eval(&scores, alpha - h)) / (2.0 * f64::from(h));
        assert!(
            (numeric - f64::from(grad_alpha)).abs() < 2e-3 + 2e-2 * numeric.abs(),
            "d/dalpha: analytic {grad_alpha}, numeric {numeric}"
        );
        // The masked column carries no gradient.
        assert!(grad_scores[2].abs() < 1e-6 && grad_scores[cols + 2].abs() < 1e-6);
    }
}
