//! Learnable log-domain optimal transport with a dustbin row and column (reference §5 step 4;
//! official `modules/sinkhorn/learnable_sinkhorn.py::LearnableLogOptimalTransport`).

use burn::module::{Module, Param};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

mod training;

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
        let shape = [batch, num_rows + 1, num_cols + 1];
        if crate::host::enabled(&padded) {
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
        if crate::host::trainable(&padded) {
            let rows = batch * (num_rows + 1);
            let op = training::SinkhornOp {
                shape,
                num_iterations: self.num_iterations,
            };
            let out = crate::backward::apply(
                op,
                [padded.reshape([rows, num_cols + 1]), log_mu, log_nu, norm],
            );
            return out.reshape(shape);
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
/// [`LearnableLogOptimalTransport::forward`] per batch entry, in the scaling form
/// ([`sinkhorn_scaling_entry`]; inference keeps no potentials for a backward); `z` becomes
/// `z + u + v - norm`.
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
            let marginals = (&log_mu[b * rows..][..rows], &log_nu[b * cols..][..cols]);
            sinkhorn_scaling_entry(z, marginals, norm[b], cols, num_iterations);
        });
}

/// The iterates of [`training::sinkhorn_entry`] computed in the scaling form (Cuturi 2013), in `f64`:
/// with the row maxima `m_i` and `K = exp(z - m)` (at most 1, computed once),
/// `u_i = log_mu_i - m_i - ln Σ_j K_ij e^{v_j}` and `v_j = log_nu_j - ln Σ_i K_ij e^{u_i + m_i}`
/// are the log-domain updates exactly, with two matrix-vector products per iteration instead
/// of an `exp` per entry. A masked column (all its entries `-INF`) sums to 0; its potential is
/// kept finite as in the log domain, to within `ln R` (it reaches only its own `-INF` entries).
/// Any other row or column whose sum underflows to 0 takes the log-domain update.
fn sinkhorn_scaling_entry(
    z: &mut [f32],
    (log_mu, log_nu): (&[f32], &[f32]),
    norm: f32,
    cols: usize,
    num_iterations: usize,
) {
    let rows = z.len() / cols;
    let ScalingKernel {
        maxima,
        kernel,
        kernel_t,
    } = ScalingKernel::new(z, cols);
    // Columns masked in every row (their entries all -INF).
    let masked_cols: Vec<bool> = (0..cols)
        .map(|j| (0..rows).all(|i| z[i * cols + j] <= -INF / 2.0))
        .collect();
    // e^{log_mu} and e^{log_nu}: then e^{u_i + m_i} = mu_i / row_sum_i and e^{v_j} = nu_j / col_sum_j,
    // a division where the potential's own exp was (the logs are still needed for the output).
    let mu: Vec<f64> = log_mu.iter().map(|&x| f64::from(x).exp()).collect();
    let nu: Vec<f64> = log_nu.iter().map(|&x| f64::from(x).exp()).collect();
    let (mut u, mut v) = (vec![0.0f64; rows], vec![0.0f64; cols]);
    let (mut scaled_u, mut exp_v) = (vec![0.0f64; rows], vec![1.0f64; cols]);
    let (mut row_sums, mut col_sums) = (vec![0.0f64; rows], vec![0.0f64; cols]);
    for _ in 0..num_iterations {
        // Sums along the contiguous axis of K^T (rows) and K (columns), so the loops vectorise.
        row_sums.fill(0.0);
        for (k_col, &e) in kernel_t.chunks_exact(rows).zip(&exp_v) {
            row_sums
                .iter_mut()
                .zip(k_col)
                .for_each(|(s, &k)| *s += k * e);
        }
        for i in 0..rows {
            if row_sums[i] > 0.0 {
                u[i] = f64::from(log_mu[i]) - (maxima[i] + row_sums[i].ln());
                scaled_u[i] = mu[i] / row_sums[i];
            } else {
                u[i] = f64::from(log_mu[i])
                    - log_sum_exp((0..cols).map(|j| f64::from(z[i * cols + j]) + v[j]));
                scaled_u[i] = (u[i] + maxima[i]).exp();
            }
        }
        col_sums.fill(0.0);
        for (k_row, &a) in kernel.chunks_exact(cols).zip(&scaled_u) {
            col_sums
                .iter_mut()
                .zip(k_row)
                .for_each(|(s, &k)| *s += k * a);
        }
        let max_u = u.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        for j in 0..cols {
            if col_sums[j] > 0.0 {
                v[j] = f64::from(log_nu[j]) - col_sums[j].ln();
                exp_v[j] = nu[j] / col_sums[j];
                continue;
            }
            v[j] = f64::from(log_nu[j])
                - if masked_cols[j] {
                    // -INF + LSE(u), to within ln(rows): this potential reaches only entries of
                    // its own column, which stay -INF in f32 either way.
                    -f64::from(INF) + max_u
                } else {
                    log_sum_exp((0..rows).map(|i| f64::from(z[i * cols + j]) + u[i]))
                };
            exp_v[j] = v[j].exp();
        }
    }
    for (row, &ui) in z.chunks_exact_mut(cols).zip(&u) {
        for (x, &vj) in row.iter_mut().zip(&v) {
            *x = (f64::from(*x) + ui + vj - f64::from(norm)) as f32;
        }
    }
}

/// The scaling form's kernel of one `(R, C)` matrix `z`, in `f64`: the row maxima `m_i`,
/// `K = exp(z - m)` (at most 1) and `Kᵀ`, so that sums along either axis run over contiguous
/// rows. The forward iterations and the training backward both use it.
struct ScalingKernel {
    maxima: Vec<f64>,
    kernel: Vec<f64>,
    kernel_t: Vec<f64>,
}

impl ScalingKernel {
    fn new(z: &[f32], cols: usize) -> Self {
        let maxima: Vec<f64> = z
            .chunks_exact(cols)
            .map(|row| f64::from(row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x))))
            .collect();
        let kernel: Vec<f64> = z
            .chunks_exact(cols)
            .zip(&maxima)
            .flat_map(|(row, &m)| row.iter().map(move |&x| (f64::from(x) - m).exp()))
            .collect();
        let kernel_t = transposed(&kernel, maxima.len(), cols);
        Self {
            maxima,
            kernel,
            kernel_t,
        }
    }
}

/// `ln Σ e^x`, shifted by the maximum.
fn log_sum_exp(values: impl Iterator<Item = f64> + Clone) -> f64 {
    let max = values.clone().fold(f64::NEG_INFINITY, f64::max);
    max + values.map(|x| (x - max).exp()).sum::<f64>().ln()
}

/// `z` transposed: `(rows, cols)` row-major in, `(cols, rows)` row-major out.
fn transposed<T: Copy + Default>(z: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut z_t = vec![T::default(); rows * cols];
    for (i, row) in z.chunks_exact(cols).enumerate() {
        for (j, &x) in row.iter().enumerate() {
            z_t[j * rows + i] = x;
        }
    }
    z_t
}

#[cfg(test)]
mod tests {
    use super::training::{potentials_len, sinkhorn_entry};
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

    /// The output and the gradients of scores and alpha of `Σ exp(out) · w` for a batch of two
    /// score matrices with masked rows and columns, 100 iterations, on the current path.
    fn ot_gradients(device: &Device) -> (Vec<f32>, Vec<f32>, f32) {
        let (batch, rows, cols) = (2, 9, 7);
        let scores: Vec<f32> = (0..batch * rows * cols)
            .map(|k| (((k * 37 + 11) % 29) as f32 - 14.0) * 0.21)
            .collect();
        let weights: Vec<f32> = (0..batch * (rows + 1) * (cols + 1))
            .map(|k| ((k * 13 % 17) as f32) * 0.1 - 0.6)
            .collect();
        let row_valid: Vec<bool> = (0..batch * rows).map(|k| k % 5 != 3).collect();
        let col_valid: Vec<bool> = (0..batch * cols).map(|k| k % 4 != 1).collect();
        let ot = OptimalTransportConfig {
            num_iterations: 100,
            init_alpha: 0.7,
        }
        .init(device);
        let scores_tensor =
            Tensor::<3>::from_data(TensorData::new(scores, [batch, rows, cols]), device)
                .require_grad();
        let out = ot.forward(
            scores_tensor.clone(),
            bool_tensor(&row_valid, [batch, rows], device),
            bool_tensor(&col_valid, [batch, cols], device),
        );
        let w = Tensor::<3>::from_data(
            TensorData::new(weights, [batch, rows + 1, cols + 1]),
            device,
        );
        let grads = (out.clone().exp() * w).sum().backward();
        let grad_scores = tensor_values(&scores_tensor.grad(&grads).expect("score gradient"));
        let grad_alpha = tensor_values(&ot.alpha.val().grad(&grads).expect("alpha gradient"))[0];
        (tensor_values(&out), grad_scores, grad_alpha)
    }

    /// The inference kernel's scaling form against the log-domain iterations of the training
    /// kernel, on scores with masked rows and columns.
    #[test]
    fn scaling_sinkhorn_matches_the_log_domain_iterations() {
        let (rows, cols) = (9usize, 7usize);
        let values = crate::test_util::uniform_values(rows * cols, 3);
        // Row 2 and column 4 masked (as `forward` masks them, marginals included); the last row
        // and column are the dustbins.
        let masked = |i: usize, j: usize| i == 2 || j == 4;
        let z: Vec<f32> = (0..rows * cols)
            .map(|k| {
                if masked(k / cols, k % cols) {
                    -INF
                } else {
                    3.0 * values[k] as f32
                }
            })
            .collect();
        let log_mu: Vec<f32> = (0..rows)
            .map(|i| if i == 2 { -INF } else { -2.5 })
            .collect();
        let log_nu: Vec<f32> = (0..cols)
            .map(|j| if j == 4 { -INF } else { -2.2 })
            .collect();
        let (norm, iterations) = (-2.6f32, 100);
        let mut log_domain = z.clone();
        let mut potentials = vec![0.0f32; potentials_len(rows, cols, iterations)];
        sinkhorn_entry(
            &mut log_domain,
            (&log_mu, &log_nu),
            norm,
            cols,
            iterations,
            &mut potentials,
        );
        let mut scaling = z;
        sinkhorn_scaling_entry(&mut scaling, (&log_mu, &log_nu), norm, cols, iterations);
        for (k, (&a, &b)) in scaling.iter().zip(&log_domain).enumerate() {
            if masked(k / cols, k % cols) {
                assert!(a < -1e11 && b < -1e11, "masked entry {k}: {a} vs {b}");
            } else {
                assert!(
                    (a - b).abs() < 1e-4,
                    "entry {k}: scaling {a}, log domain {b}"
                );
            }
        }
    }

    /// The fused training node (forward kernel, unrolled backward) against its composed twin's
    /// autodiff.
    #[test]
    fn fused_training_sinkhorn_matches_the_composed_twin_and_its_gradients() {
        let device = Device::flex().autodiff();
        let (out, grad_scores, grad_alpha) = ot_gradients(&device);
        let (out_c, grad_scores_c, grad_alpha_c) = crate::host::composed(|| ot_gradients(&device));
        // Valid entries only: masked ones are about -1e12 on both paths.
        let valid: Vec<(f32, f32)> = out
            .iter()
            .zip(&out_c)
            .filter(|(a, _)| **a > -1e6)
            .map(|(&a, &b)| (a, b))
            .collect();
        assert!(valid.len() > out.len() / 2);
        for (a, b) in valid {
            assert!((a - b).abs() < 1e-4 * (1.0 + b.abs()), "output {a} vs {b}");
        }
        let scale = grad_scores_c.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 1e-3, "degenerate test: gradients vanish");
        for (k, (a, b)) in grad_scores.iter().zip(&grad_scores_c).enumerate() {
            assert!(
                (a - b).abs() < 1e-4 * scale,
                "d/dscore[{k}]: fused {a}, composed {b}"
            );
        }
        assert!(
            (grad_alpha - grad_alpha_c).abs() < 1e-4 * (1.0 + grad_alpha_c.abs()),
            "d/dalpha: fused {grad_alpha}, composed {grad_alpha_c}"
        );
    }

    #[test]
    fn log_optimal_transport_gradients_match_central_differences() {
        let device = Device::flex().autodiff();
        // The fused training node, then the composed twin.
        check_gradients_by_central_differences(&device);
        crate::host::composed(|| check_gradients_by_central_differences(&device));
    }

    fn check_gradients_by_central_differences(device: &Device) {
        let device = device.clone();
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
