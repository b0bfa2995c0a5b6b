//! The hand-written backward passes of the fused training path (`Autodiff<Flex>`, `f32`) against
//! the composed twins' autodiff gradients (the same module and inputs, run inside
//! `host::composed`) and against central finite differences of the fused forward, on small
//! cases; and the whole backbone's parameter gradients, fused against composed.
//!
//! Finite differences: the convolution and the linear layer are linear in each input, so with a
//! linear loss `Σ R ⊙ y` a unit step is exact up to `f32` rounding of `y`; GroupNorm (without
//! its LeakyReLU, whose kinks a step may cross) uses a step of 1e-2, max pooling 1e-2 too (its
//! inputs are 0.05 apart and 0.025 from the sentinel's zero, so no step crosses a switch). The
//! loss is accumulated in `f64` on the host.

use std::cell::RefCell;

use burn::module::{Module, ModuleVisitor, Param};
use burn::nn::LinearConfig;
use burn::prelude::*;
use burn::tensor::TensorData;
use se3et_cloud::pyramid::{PyramidConfig, build_pyramid};
use se3et_model::backbone::{
    BackboneConfig, BackboneInput, ConvGeometry, GroupNormEpn, KpConvInterSo3, NeighborIndices,
    WeightParametrization, max_pool, residual_join,
};
use se3et_model::host;
use se3et_model::test_util::{
    DeterministicParams, demo_crop, tensor_values, tiny_cloud, uniform_values,
};
use se3et_model::transformer::embedding::EmbeddingConfig;
use se3et_model::transformer::{
    AngleReduction, DEFAULT_ANGLE_TABLE_STEP, DEFAULT_DISTANCE_TABLE_STEP,
};

fn device() -> Device {
    Device::flex().autodiff()
}

fn tensor<const D: usize>(values: &[f32], shape: [usize; D]) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values.to_vec(), shape), &device())
}

/// Values drawn from a local stream, not the device's global RNG: tests run in parallel, and a
/// seed set by one could land between another's seed and its draw.
fn random(count: usize, seed: u64) -> Vec<f32> {
    uniform_values(count, seed)
        .into_iter()
        .map(|v| v as f32)
        .collect()
}

/// `Σ R ⊙ y` in `f64` on the host.
fn host_loss<const D: usize>(y: &Tensor<D>, r: &[f32]) -> f64 {
    tensor_values(y)
        .iter()
        .zip(r)
        .map(|(&y, &r)| f64::from(y) * f64::from(r))
        .sum()
}

/// `max |a − b| / max |b|`.
fn relative_error(actual: &[f32], expected: &[f32]) -> f64 {
    assert_eq!(actual.len(), expected.len());
    let scale = expected
        .iter()
        .fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
    assert!(scale > 1e-6, "the expected gradient is not trivially zero");
    let diff = actual.iter().zip(expected).fold(0.0f64, |m, (&a, &b)| {
        m.max((f64::from(a) - f64::from(b)).abs())
    });
    diff / scale
}

/// A gradient reader of one input leaf.
type Leaf = Box<dyn Fn(&burn::tensor::Gradients) -> Vec<f32>>;

/// The inputs of one module application, made into tensors of their shapes on request (as
/// gradient-tracked leaves when `track`).
struct Inputs<'a> {
    values: &'a [Vec<f32>],
    shapes: &'a [Vec<usize>],
    track: bool,
    leaves: RefCell<Vec<(usize, Leaf)>>,
}

impl Inputs<'_> {
    fn get<const D: usize>(&self, i: usize) -> Tensor<D> {
        let shape: [usize; D] = self.shapes[i].clone().try_into().expect("input rank");
        let t = tensor(&self.values[i], shape);
        if !self.track {
            return t;
        }
        let t = t.require_grad();
        let leaf = t.clone();
        self.leaves.borrow_mut().push((
            i,
            Box::new(move |grads| tensor_values(&leaf.grad(grads).expect("input gradient"))),
        ));
        t
    }
}

/// One module application (`run`, its output flattened) on inputs of the given values and
/// shapes, on the autodiff device.
struct Case<'a> {
    values: Vec<Vec<f32>>,
    shapes: Vec<Vec<usize>>,
    run: &'a dyn Fn(&Inputs<'_>) -> Tensor<1>,
}

impl Case<'_> {
    fn inputs<'b>(&'b self, values: &'b [Vec<f32>], track: bool) -> Inputs<'b> {
        Inputs {
            values,
            shapes: &self.shapes,
            track,
            leaves: RefCell::new(Vec::new()),
        }
    }

    fn output(&self, values: &[Vec<f32>]) -> Tensor<1> {
        (self.run)(&self.inputs(values, false))
    }

    /// The gradients of `Σ R ⊙ y` with respect to every input.
    fn gradients(&self, r: &[f32]) -> Vec<Vec<f32>> {
        let inputs = self.inputs(&self.values, true);
        let y = (self.run)(&inputs);
        let grads = (y * tensor(r, [r.len()])).sum().backward();
        let mut leaves = inputs.leaves.into_inner();
        leaves.sort_by_key(|(i, _)| *i);
        assert_eq!(leaves.len(), self.values.len(), "every input is used once");
        leaves.iter().map(|(_, leaf)| leaf(&grads)).collect()
    }

    /// Checks fused against composed gradients (relative `composed_tol`) and, given
    /// `(step, fd_tol)`, fused against central differences of the fused forward with `step`
    /// (relative `fd_tol`).
    fn check(&self, seed: u64, composed_tol: f64, finite_differences: Option<(f32, f64)>) {
        let out_len = tensor_values(&self.output(&self.values)).len();
        let r = random(out_len, seed);
        let fused = self.gradients(&r);
        let composed = host::composed(|| self.gradients(&r));
        for (i, (f, c)) in fused.iter().zip(&composed).enumerate() {
            let e = relative_error(f, c);
            assert!(
                e <= composed_tol,
                "input {i}: fused vs composed error {e:e}"
            );
        }
        let Some((step, fd_tol)) = finite_differences else {
            return;
        };
        for (i, analytic) in fused.iter().enumerate() {
            let numeric: Vec<f32> = (0..self.values[i].len())
                .map(|k| {
                    let mut shifted = self.values.clone();
                    shifted[i][k] += step;
                    let plus = host_loss(&self.output(&shifted), &r);
                    shifted[i][k] -= 2.0 * step;
                    let minus = host_loss(&self.output(&shifted), &r);
                    ((plus - minus) / (2.0 * f64::from(step))) as f32
                })
                .collect();
            let e = relative_error(analytic, &numeric);
            assert!(
                e <= fd_tol,
                "input {i}: fused vs finite differences error {e:e}"
            );
        }
    }
}

fn conv_case(parametrization: WeightParametrization, cin: usize, seed: u64) {
    let (points, table) = tiny_cloud(7);
    let geometry =
        ConvGeometry::new(&points, &points, &table, 0.0625, 0.05, &device()).expect("geometry");
    let cout = 3;
    let shape = parametrization.weight_shape(cin, cout);
    let run = |t: &Inputs<'_>| {
        let x = t.get::<3>(0);
        let conv = KpConvInterSo3::from_weights(t.get(1), parametrization);
        conv.forward(x, &geometry).reshape([-1])
    };
    let case = Case {
        values: vec![
            random(7 * 6 * cin, seed),
            random(shape.iter().product(), seed + 1),
        ],
        shapes: vec![vec![7, 6, cin], shape.to_vec()],
        run: &run,
    };
    case.check(seed + 2, 1e-5, Some((1.0, 1e-4)));
}

#[test]
fn conv_backward_through_the_weight_row_sums_matches_composed_and_finite_differences() {
    conv_case(WeightParametrization::Equivariant, 6, 10);
    conv_case(WeightParametrization::Reference, 5, 20);
}

#[test]
fn conv_backward_through_the_expanded_weight_matches_composed_and_finite_differences() {
    conv_case(WeightParametrization::Equivariant, 2, 30);
    conv_case(WeightParametrization::Reference, 1, 40);
}

#[test]
fn linear_backward_matches_composed_and_finite_differences() {
    let layer = LinearConfig::new(5, 4).init(&device());
    let run = |t: &Inputs<'_>| {
        let x = t.get::<3>(0);
        let mut layer = layer.clone();
        layer.weight = Param::from_tensor(t.get(1));
        layer.bias = Some(Param::from_tensor(t.get(2)));
        se3et_model::layers::linear(&layer, x).reshape([-1])
    };
    let case = Case {
        values: vec![random(30, 50), random(20, 51), random(4, 52)],
        shapes: vec![vec![3, 2, 5], vec![5, 4], vec![4]],
        run: &run,
    };
    case.check(53, 1e-5, Some((1.0, 1e-4)));
}

#[test]
fn group_norm_and_leaky_relu_backward_match_composed_and_finite_differences() {
    for (leaky, seed) in [(true, 60), (false, 70)] {
        let run = |t: &Inputs<'_>| {
            let x = t.get::<3>(0);
            let mut norm = GroupNormEpn::new(2, 4, &device());
            norm.norm.weight = Param::from_tensor(t.get(1));
            norm.norm.bias = Param::from_tensor(t.get(2));
            let y = if leaky {
                norm.forward_leaky(x)
            } else {
                norm.forward(x)
            };
            y.reshape([-1])
        };
        let gamma = random(4, seed + 1).iter().map(|v| 1.0 + 0.3 * v).collect();
        let case = Case {
            values: vec![random(120, seed), gamma, random(4, seed + 2)],
            shapes: vec![vec![5, 6, 4], vec![4], vec![4]],
            run: &run,
        };
        // LeakyReLU's kinks make differences unreliable wherever a step crosses one, so the
        // activation is checked against the composed twin only.
        case.check(seed + 3, 1e-5, (!leaky).then_some((1e-2, 2e-3)));
    }
}

/// The table embedding of the transformer (distance and angle tables from `proj_d`, `proj_a`,
/// Hermite-interpolated per pair and angle, the angles reduced by max or mean): the gradients
/// of both projections' weights and biases. `num_points` = 140 gives 19,600 pairs, more than
/// one partial sum of the backward's table scatter.
fn embedding_case(reduction: AngleReduction, num_points: usize, seed: u64, fd: Option<(f32, f64)>) {
    let d = 8;
    let config = EmbeddingConfig {
        hidden_dim: d,
        sigma_d: 0.2,
        sigma_a: 15.0,
        angle_k: 3,
        reduction_a: reduction,
        n_level_equiv: 0,
        angle_table_step: DEFAULT_ANGLE_TABLE_STEP,
        distance_table_step: DEFAULT_DISTANCE_TABLE_STEP,
    };
    let coordinates = random(3 * num_points, seed);
    let points: Vec<[f32; 3]> = coordinates
        .chunks_exact(3)
        .map(|p| [p[0], 0.8 * p[1], 0.6 * p[2]])
        .collect();
    let embedding = config.init(Vec::new(), &device());
    let run = |t: &Inputs<'_>| {
        let mut embedding = embedding.clone();
        embedding.proj_d.weight = Param::from_tensor(t.get(0));
        embedding.proj_d.bias = Some(Param::from_tensor(t.get(1)));
        embedding.proj_a.weight = Param::from_tensor(t.get(2));
        embedding.proj_a.bias = Some(Param::from_tensor(t.get(3)));
        let out = embedding.forward(&points).expect("embedding");
        out.embeddings.reshape([-1])
    };
    let case = Case {
        values: vec![
            random(d * d, seed + 1),
            random(d, seed + 2),
            random(d * d, seed + 3),
            random(d, seed + 4),
        ],
        shapes: vec![vec![d, d], vec![d], vec![d, d], vec![d]],
        run: &run,
    };
    case.check(seed + 5, 1e-4, fd);
}

#[test]
fn embedding_backward_matches_composed_and_finite_differences() {
    // Linear in the projections with the mean; the max switches where a step crosses a tie,
    // so it is compared with the composed twin only.
    embedding_case(AngleReduction::Mean, 20, 80, Some((1e-2, 2e-3)));
    embedding_case(AngleReduction::Max, 20, 90, None);
    embedding_case(AngleReduction::Max, 140, 100, None);
}

#[test]
fn max_pool_backward_matches_composed_and_finite_differences() {
    let (points, _) = tiny_cloud(8);
    // Three queries over overlapping neighbour sets, one padded with the sentinel.
    let table = NeighborIndices {
        num_rows: 3,
        num_cols: 4,
        indices: vec![0, 1, 2, 3, 2, 4, 5, 8, 6, 7, 1, 0],
        sentinel: 8,
    };
    let geometry = ConvGeometry::new(&points[..3], &points, &table, 0.0625, 0.05, &device())
        .expect("geometry");
    // Distinct values 0.05 apart (shuffled), so every maximum is unique and stable.
    let x: Vec<f32> = (0..8 * 6 * 2)
        .map(|i| ((i * 37) % 96) as f32 * 0.05 - 2.375)
        .collect();
    let run = |t: &Inputs<'_>| max_pool(t.get(0), &geometry).reshape([-1]);
    let case = Case {
        values: vec![x],
        shapes: vec![vec![8, 6, 2]],
        run: &run,
    };
    case.check(80, 1e-6, Some((1e-2, 1e-4)));
}

#[test]
fn residual_join_backward_matches_composed_and_finite_differences() {
    let y = random(5 * 6 * 4, 90);
    // Sums at least 0.1 from LeakyReLU's kink, so no step of the differences crosses it.
    let shortcut: Vec<f32> = random(y.len(), 91)
        .iter()
        .zip(&y)
        .map(|(&r, &y)| r.signum() * (0.1 + r.abs()) - y)
        .collect();
    let run = |t: &Inputs<'_>| residual_join(t.get(0), t.get(1)).reshape([-1]);
    let case = Case {
        values: vec![y, shortcut],
        shapes: vec![vec![5, 6, 4], vec![5, 6, 4]],
        run: &run,
    };
    case.check(92, 1e-6, Some((1e-2, 1e-4)));
}

/// Collects every float parameter's gradient, in visiting order.
struct Gradients<'a> {
    grads: &'a burn::tensor::Gradients,
    out: Vec<Vec<f32>>,
}

impl ModuleVisitor for Gradients<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let grad = param.val().grad(self.grads).expect("parameter gradient");
        self.out.push(tensor_values(&grad));
    }
}

#[test]
fn backbone_parameter_gradients_fused_match_composed() {
    let pyramid = build_pyramid(
        &demo_crop("ref.npy", 400),
        &demo_crop("src.npy", 400),
        &PyramidConfig::three_dmatch(),
    )
    .expect("pyramid");
    let input = BackboneInput::from_pyramid(&pyramid, &device()).expect("input");
    for parametrization in [
        WeightParametrization::Equivariant,
        WeightParametrization::Reference,
    ] {
        let config = BackboneConfig {
            init_dim: 8,
            output_dim: 16,
            group_norm: 2,
            ..BackboneConfig::se3et_3dmatch()
        }
        .with_parametrization(parametrization);
        let backbone = config
            .init(&device())
            .expect("config")
            .map(&mut DeterministicParams {
                seed: 90,
                stride: 7919,
            });
        let gradients = || {
            let out = backbone.forward(&input).expect("forward");
            let (f, c) = (out.feats_f, out.feats_c);
            let (rf, rc) = (
                tensor(&random(f.dims().iter().product(), 91), f.dims()),
                tensor(&random(c.dims().iter().product(), 92), c.dims()),
            );
            let grads = ((f * rf).sum() + (c * rc).sum()).backward();
            let mut visitor = Gradients {
                grads: &grads,
                out: Vec::new(),
            };
            backbone.visit(&mut visitor);
            visitor.out
        };
        let fused = gradients();
        let composed = host::composed(gradients);
        assert_eq!(fused.len(), composed.len());
        for (i, (f, c)) in fused.iter().zip(&composed).enumerate() {
            // Both paths are f32 and sum in different orders. Backpropagated through the 14
            // GroupNorms the differences grow to 3e-3 in the first stage's parameters here
            // (~1e-6 in the last stage's; over seven seeds of `rf`, 2e-4 to 6.3e-3, hence the
            // bound 1e-2); a wrong backward is off by O(1).
            let e = relative_error(f, c);
            assert!(
                e <= 1e-2,
                "{parametrization:?} parameter {i}: fused vs composed error {e:e}"
            );
        }
    }
}

#[test]
fn the_fused_training_path_is_taken_for_f32_autodiff_flex_tensors_outside_composed() {
    let t = Tensor::<1>::zeros([2], &device());
    assert!(host::trainable(&t));
    assert!(!host::enabled(&t));
    assert!(!host::composed(|| host::trainable(&t)));
    assert!(!host::trainable(&Tensor::<1>::zeros([2], &Device::flex())));
}
