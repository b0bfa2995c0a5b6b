//! The Sinkhorn loop of the training path: the log-domain iterations that keep every
//! potential ([`sinkhorn_entry`]) and their backward in the scaling form, as one autodiff node
//! ([`SinkhornOp`]).

use burn::prelude::*;

use super::{INF, ScalingKernel, transposed};

/// Floats of one batch entry's potentials in [`sinkhorn_entry`]: `v_0 .. v_T`, then
/// `u_1 .. u_T`.
pub(super) fn potentials_len(rows: usize, cols: usize, num_iterations: usize) -> usize {
    (num_iterations + 1) * cols + num_iterations * rows
}

/// The Sinkhorn iterations of one `(R, C)` matrix on a copy that stays in cache, with the
/// composed path's max-shifted log-sum-exp; `z` becomes `z + u_T + v_T - norm`. Both updates
/// run along the rows of `z` or of its transpose, element-wise over the other axis, so that
/// they vectorise. Every iteration's potentials are left in `potentials` (zeroed on entry,
/// [`potentials_len`] long), which the backward pass replays.
pub(super) fn sinkhorn_entry(
    z: &mut [f32],
    (log_mu, log_nu): (&[f32], &[f32]),
    norm: f32,
    cols: usize,
    num_iterations: usize,
    potentials: &mut [f32],
) {
    let rows = z.len() / cols;
    let z_t = transposed(z, rows, cols);
    let (vs, us) = potentials.split_at_mut((num_iterations + 1) * cols);
    let mut scratch = (vec![0.0f32; rows.max(cols)], vec![0.0f32; rows.max(cols)]);
    for t in 0..num_iterations {
        let (v_done, v_next) = vs.split_at_mut((t + 1) * cols);
        let u = &mut us[t * rows..][..rows];
        log_marginal_update(u, log_mu, &z_t, &v_done[t * cols..], &mut scratch);
        log_marginal_update(&mut v_next[..cols], log_nu, z, u, &mut scratch);
    }
    // u_T (0 without iterations) and v_T.
    let u = num_iterations
        .checked_sub(1)
        .map(|t| &us[t * rows..][..rows]);
    let v = &vs[num_iterations * cols..][..cols];
    for (i, row) in z.chunks_exact_mut(cols).enumerate() {
        let ui = u.map_or(0.0, |u| u[i]);
        for (x, &vj) in row.iter_mut().zip(v) {
            *x = *x + ui + vj - norm;
        }
    }
}

/// The Sinkhorn loop of [`LearnableLogOptimalTransport::forward`] as one autodiff node on the
/// fused training path ([`crate::backward`]); inputs `(Z, log_mu, log_nu, norm)` with `Z` the
/// padded, masked scores, batch entries stacked along the rows. Only `Z` gets a gradient (the
/// marginals are constants of the masks).
///
/// Backward: the unrolled iterations in reverse, as autodiff would replay them. With
/// `P_t = softmax_j(Z + v_{t-1})` (rows) and `Q_t = softmax_i(Z + u_t)` (columns), and adjoints
/// `ū_T = Σ_j G`, `v̄_T = Σ_i G` of the output gradient `G`: for `t = T .. 1`,
/// `dZ -= v̄_t ⊙ Q_t`, `ū_t -= Σ_j v̄_t Q_t`, then `dZ -= ū_t ⊙ P_t`, `v̄_{t-1} = -Σ_i ū_t P_t`;
/// `dZ` starts at `G`. It runs in the scaling form ([`sinkhorn_entry_backward`]).
///
/// [`LearnableLogOptimalTransport::forward`]: super::LearnableLogOptimalTransport::forward
#[derive(Debug)]
pub(super) struct SinkhornOp {
    /// `[B, R, C]` of the padded scores.
    pub(super) shape: [usize; 3],
    pub(super) num_iterations: usize,
}

/// What [`SinkhornOp`] keeps for its backward: `Z`, then the marginals `log_mu`, `log_nu` and
/// every batch entry's potentials.
type SinkhornSaved = (Tensor<2>, std::sync::Arc<[Vec<f32>; 3]>);

impl crate::backward::FusedOp<4> for SinkhornOp {
    type Saved = SinkhornSaved;

    fn forward(&self, [z, log_mu, log_nu, norm]: [Tensor<2>; 4]) -> (Tensor<2>, Self::Saved) {
        use crate::host::HostView;
        use rayon::prelude::*;
        let [batch, rows, cols] = self.shape;
        let per_entry = potentials_len(rows, cols, self.num_iterations);
        let (mu, nu, norm) = (
            HostView::new(&log_mu),
            HostView::new(&log_nu),
            HostView::new(&norm),
        );
        let mut out = HostView::new(&z).values().to_vec();
        let mut potentials = vec![0.0f32; batch * per_entry];
        out.par_chunks_mut(rows * cols)
            .zip(potentials.par_chunks_mut(per_entry))
            .enumerate()
            .for_each(|(b, (z, potentials))| {
                let marginals = (
                    &mu.values()[b * rows..][..rows],
                    &nu.values()[b * cols..][..cols],
                );
                let norm = norm.values()[b];
                sinkhorn_entry(z, marginals, norm, cols, self.num_iterations, potentials);
            });
        let out = crate::host::from_host(out, [batch * rows, cols], &z.device());
        let saved = [mu.values().to_vec(), nu.values().to_vec(), potentials];
        (out, (z, std::sync::Arc::new(saved)))
    }

    fn backward(
        self,
        (z, saved): Self::Saved,
        grad: Tensor<2>,
        [want_z, ..]: [bool; 4],
    ) -> [Option<Tensor<2>>; 4] {
        use crate::host::HostView;
        use rayon::prelude::*;
        if !want_z {
            return [None, None, None, None];
        }
        let [batch, rows, cols] = self.shape;
        let [log_mu, log_nu, potentials] = &*saved;
        let per_entry = potentials_len(rows, cols, self.num_iterations);
        let z_values = HostView::new(&z);
        let mut dz = HostView::new(&grad).values().to_vec();
        dz.par_chunks_mut(rows * cols)
            .zip(z_values.values().par_chunks(rows * cols))
            .zip(potentials.par_chunks(per_entry))
            .enumerate()
            .for_each(|(b, ((dz, z), potentials))| {
                let marginals = (&log_mu[b * rows..][..rows], &log_nu[b * cols..][..cols]);
                sinkhorn_entry_backward(dz, z, marginals, potentials, self.num_iterations);
            });
        let dz = crate::host::from_host(dz, [batch * rows, cols], &grad.device());
        [Some(dz), None, None, None]
    }
}

/// The backward pass of [`sinkhorn_entry`] on one `(R, C)` matrix (see [`SinkhornOp`]): `dz`
/// holds the output gradient on entry and the gradient of `z` on return.
///
/// It runs in the scaling form, in `f64`: with the row maxima `m_i` and `K = exp(Z - m)`
/// (computed once), the softmax weights of the iterations are rank-one rescalings of `K`,
/// `ū_t ⊙ P_t = diag(a_t) K diag(b_t)` with `a_t = ū_t e^{u_t + m - log_mu}`, `b_t = e^{v_{t-1}}`,
/// and `v̄_t ⊙ Q_t = diag(c_t) K diag(d_t)` with `c_t = e^{u_t + m}`, `d_t = v̄_t e^{v_t - log_nu}`
/// (the saved potentials give the log-sum-exps: `LSE_j(Z + v_{t-1}) = log_mu - u_t`). So each
/// iteration costs two matrix-vector products with `K` instead of an `exp` per entry, and
/// `dZ = G - K ⊙ Σ_t (a_t b_tᵀ + c_t d_tᵀ)` is one product at the end. Masked rows and columns
/// (marginal `-INF`) get no weight: their outputs are `-1e12` whatever the scores, so a
/// gradient reaching them has no effect on the valid entries in exact arithmetic (in the log
/// domain's `f32` it would, through their uniform softmax).
fn sinkhorn_entry_backward(
    dz: &mut [f32],
    z: &[f32],
    (log_mu, log_nu): (&[f32], &[f32]),
    potentials: &[f32],
    num_iterations: usize,
) {
    let (rows, cols) = (log_mu.len(), log_nu.len());
    let valid = |marginal: f32| marginal > -INF / 2.0;
    let ScalingKernel {
        maxima,
        kernel,
        kernel_t,
    } = ScalingKernel::new(z, cols);
    let (vs, us) = potentials.split_at((num_iterations + 1) * cols);
    let mut u_bar: Vec<f64> = dz
        .chunks_exact(cols)
        .map(|row| row.iter().map(|&g| f64::from(g)).sum())
        .collect();
    let mut v_bar = vec![0.0f64; cols];
    for row in dz.chunks_exact(cols) {
        v_bar
            .iter_mut()
            .zip(row)
            .for_each(|(s, &g)| *s += f64::from(g));
    }
    // The factors of the rank-one terms: row t of `left` (R long) and of `right` (C long).
    let terms = 2 * num_iterations;
    let mut left = vec![0.0f64; terms * rows];
    let mut right = vec![0.0f64; terms * cols];
    let mut sums = vec![0.0f64; rows.max(cols)];
    for t in (0..num_iterations).rev() {
        let u = &us[t * rows..][..rows];
        let (v_prev, v_next) = (&vs[t * cols..][..cols], &vs[(t + 1) * cols..][..cols]);
        let (c, a) = left[2 * t * rows..][..2 * rows].split_at_mut(rows);
        let (d, b) = right[2 * t * cols..][..2 * cols].split_at_mut(cols);
        // v_{t+1} = log_nu - LSE_i(Z + u_{t+1}): ū -= c ⊙ K d.
        for i in 0..rows {
            c[i] = if valid(log_mu[i]) {
                (f64::from(u[i]) + maxima[i]).exp()
            } else {
                0.0
            };
        }
        for j in 0..cols {
            d[j] = if valid(log_nu[j]) {
                v_bar[j] * (f64::from(v_next[j]) - f64::from(log_nu[j])).exp()
            } else {
                0.0
            };
        }
        let k_d = &mut sums[..rows];
        k_d.fill(0.0);
        for (k_col, &dj) in kernel_t.chunks_exact(rows).zip(d.iter()) {
            k_d.iter_mut().zip(k_col).for_each(|(s, &k)| *s += k * dj);
        }
        for i in 0..rows {
            u_bar[i] -= c[i] * k_d[i];
        }
        // u_{t+1} = log_mu - LSE_j(Z + v_t): v̄_t = -b ⊙ Kᵀ a.
        for i in 0..rows {
            a[i] = if valid(log_mu[i]) {
                u_bar[i] * (f64::from(u[i]) + maxima[i] - f64::from(log_mu[i])).exp()
            } else {
                0.0
            };
        }
        for j in 0..cols {
            b[j] = if valid(log_nu[j]) {
                f64::from(v_prev[j]).exp()
            } else {
                0.0
            };
        }
        let k_a = &mut sums[..cols];
        k_a.fill(0.0);
        for (k_row, &ai) in kernel.chunks_exact(cols).zip(a.iter()) {
            k_a.iter_mut().zip(k_row).for_each(|(s, &k)| *s += k * ai);
        }
        for j in 0..cols {
            v_bar[j] = -b[j] * k_a[j];
        }
        u_bar.fill(0.0);
    }
    let mut weights = vec![0.0f64; rows * cols];
    faer::linalg::matmul::matmul(
        faer::MatMut::from_row_major_slice_mut(&mut weights, rows, cols),
        faer::Accum::Replace,
        faer::MatRef::from_row_major_slice(&left, terms, rows).transpose(),
        faer::MatRef::from_row_major_slice(&right, terms, cols),
        1.0,
        faer::Par::Seq,
    );
    for ((d, &k), &w) in dz.iter_mut().zip(&kernel).zip(&weights) {
        *d = (f64::from(*d) - k * w) as f32;
    }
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
