//! The training forward on the tiny config: a finite loss on a synthetic pair, gradients for
//! every parameter group (backbone, transformer, OT alpha) on the composed autodiff path, and
//! supervision that sees the pair's overlap.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Gradients, Tensor};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use se3et_cloud::pyramid::build_pyramid;
use se3et_model::config::Se3etConfig;
use se3et_model::se3et::{Se3et, StackedPyramid};
use se3et_model::test_util::{demo_crop, tensor_values};

/// A partial synthetic pair: a demo crop as ref, and as src the same points minus a slab,
/// expressed in a frame rotated and shifted by `ref_from_src⁻¹`.
fn synthetic_pair(
    num_points: usize,
    device: &Device,
) -> (Se3etConfig, StackedPyramid, Isometry3<f64>) {
    let config = Se3etConfig::tiny();
    let ref_points = demo_crop("ref.npy", num_points);
    let ref_from_src = Isometry3::from_parts(
        Translation3::new(0.3, -0.1, 0.2),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.4, -0.9, 0.6)),
    );
    let min_x = ref_points
        .iter()
        .map(|p| p[0])
        .fold(f32::INFINITY, f32::min);
    let src_from_ref = ref_from_src.inverse();
    let src_points: Vec<[f32; 3]> = ref_points
        .iter()
        .filter(|p| p[0] > min_x + 0.05)
        .map(|p| {
            let q = src_from_ref
                * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            [q.x as f32, q.y as f32, q.z as f32]
        })
        .collect();
    let pyramid = build_pyramid(&ref_points, &src_points, &config.pyramid_config()).unwrap();
    (
        config,
        StackedPyramid::from_pyramid(&pyramid, device).unwrap(),
        ref_from_src,
    )
}

/// Per parameter (by module path): whether it has a gradient with a non-zero finite entry.
struct GradientCensus<'a> {
    grads: &'a Gradients,
    path: Vec<String>,
    with_gradient: Vec<String>,
    without_gradient: Vec<String>,
}

impl ModuleVisitor for GradientCensus<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let name = self.path.join(".");
        let values = param
            .val()
            .grad(self.grads)
            .map(|g| tensor_values(&g))
            .unwrap_or_default();
        assert!(
            values.iter().all(|v| v.is_finite()),
            "{name}: non-finite gradient"
        );
        if values.iter().any(|&v| v != 0.0) {
            self.with_gradient.push(name);
        } else {
            self.without_gradient.push(name);
        }
    }
}

#[test]
fn forward_train_gives_a_finite_loss_and_gradients_for_every_parameter() {
    let device = Device::flex().autodiff();
    device.seed(5);
    let (config, pyramid, ref_from_src) = synthetic_pair(2500, &device);
    let model = Se3et::init(&config, &device).unwrap();
    let output = model.forward_train(&pyramid, &ref_from_src, 11).unwrap();
    let metrics = &output.metrics;
    assert!(output.coarse_loss.is_finite() && output.coarse_loss > 0.0);
    assert!(output.fine_loss.is_finite() && output.fine_loss > 0.0);
    let total = f64::from(tensor_values(&output.loss)[0]);
    let expected = f64::from(config.loss.weight_coarse_loss) * output.coarse_loss
        + f64::from(config.loss.weight_fine_loss) * output.fine_loss;
    assert!(
        (total - expected).abs() <= 1e-5 * expected,
        "{total} vs {expected}"
    );
    assert!(metrics.num_gt_node_pairs > 0, "{metrics:?}");
    assert!(
        metrics.num_target_pairs > 0
            && metrics.num_target_pairs <= config.coarse_matching.num_targets
            && metrics.num_target_pairs
                == metrics
                    .num_positive_pairs
                    .min(config.coarse_matching.num_targets),
        "{metrics:?}"
    );
    assert!((0.0..=1.0).contains(&metrics.pir) && (0.0..=1.0).contains(&metrics.ir));

    let grads = output.loss.backward();
    let mut census = GradientCensus {
        grads: &grads,
        path: Vec::new(),
        with_gradient: Vec::new(),
        without_gradient: Vec::new(),
    };
    model.visit(&mut census);
    // `q·b_p` is constant along the keys, so the softmax cancels it: proj_p's bias has an exact
    // zero gradient (the fused attention node gives it that; composed ops give rounding noise).
    let (cancelled, missing): (Vec<&String>, Vec<&String>) = census
        .without_gradient
        .iter()
        .partition(|name| name.ends_with("attention.attention.proj_p.bias"));
    assert!(
        missing.is_empty(),
        "parameters without gradient: {missing:?}"
    );
    assert!(
        !cancelled.is_empty(),
        "the tiny model has self-attention layers"
    );
    for group in ["backbone", "transformer", "optimal_transport.alpha"] {
        assert!(
            census.with_gradient.iter().any(|p| p.starts_with(group)),
            "{group}: no gradient among {:?}",
            census.with_gradient
        );
    }
}

#[test]
fn forward_train_is_deterministic_and_runs_without_autodiff() {
    let device = Device::flex();
    device.seed(6);
    let (config, pyramid, ref_from_src) = synthetic_pair(1500, &device);
    let model = Se3et::init(&config, &device).unwrap();
    let a = model.forward_train(&pyramid, &ref_from_src, 3).unwrap();
    let b = model.forward_train(&pyramid, &ref_from_src, 3).unwrap();
    assert_eq!(a.coarse_loss.to_bits(), b.coarse_loss.to_bits());
    assert_eq!(a.fine_loss.to_bits(), b.fine_loss.to_bits());
    assert_eq!(a.metrics, b.metrics);
    assert!(a.coarse_loss.is_finite() && a.fine_loss.is_finite());
    // A transform that moves src far away leaves no GT pair: the fine loss is empty (0).
    let far = Isometry3::translation(100.0, 0.0, 0.0) * ref_from_src;
    let apart = model.forward_train(&pyramid, &far, 3).unwrap();
    assert_eq!(apart.metrics.num_gt_node_pairs, 0);
    assert_eq!(apart.fine_loss, 0.0);
    assert!(apart.coarse_loss == 0.0, "no positive: no informative row");
}
