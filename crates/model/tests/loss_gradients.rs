//! Gradients of the two losses against central finite differences, in float64 (Flex with f64 as
//! the default float type for this test binary), on small synthetic inputs: the circle loss
//! w.r.t. both feature sets (its weights held at their detached values, as the official loss
//! treats them), and the point-matching loss through the learnable OT w.r.t. the scores and
//! alpha.

use burn::module::Param;
use burn::tensor::{Bool, Device, FloatDType, Tensor, TensorData};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use se3et_model::loss::{
    CircleWeights, LossConfig, coarse_matching_loss, feature_distances, fine_matching_labels,
    fine_matching_loss, weighted_circle_loss,
};
use se3et_model::matching::{OptimalTransportConfig, PatchPairs};
use se3et_model::supervision::NodeCorrespondences;
use se3et_model::test_util::uniform_values;

const STEP: f64 = 1e-6;

/// The f64 autodiff Flex device (the first call fixes f64 for the whole binary).
fn device() -> Device {
    let mut device = Device::flex();
    let _ = device.configure(FloatDType::F64);
    device.autodiff()
}

fn tensor<const R: usize>(shape: [usize; R], data: Vec<f64>) -> Tensor<R> {
    Tensor::from_data(TensorData::new(data, shape), &device())
}

fn host<const R: usize>(x: &Tensor<R>) -> Vec<f64> {
    x.to_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("f64 data")
}

fn scalar(x: &Tensor<1>) -> f64 {
    host(x)[0]
}

/// Compares `analytic` with central differences of `loss_at` at every entry of `base`.
fn compare(what: &str, analytic: &[f64], base: &[f64], loss_at: impl Fn(Vec<f64>) -> f64) {
    assert_eq!(analytic.len(), base.len());
    let scale = analytic.iter().fold(0.0f64, |m, g| m.max(g.abs()));
    assert!(scale > 1e-6, "{what}: gradient vanishes");
    for i in 0..base.len() {
        let mut plus = base.to_vec();
        plus[i] += STEP;
        let mut minus = base.to_vec();
        minus[i] -= STEP;
        let numeric = (loss_at(plus) - loss_at(minus)) / (2.0 * STEP);
        assert!(
            (numeric - analytic[i]).abs() <= 1e-6 * scale.max(1.0),
            "{what}[{i}]: analytic {} numeric {numeric} (scale {scale})",
            analytic[i]
        );
    }
}

/// `n` unit rows of width `c`.
fn unit_rows(n: usize, c: usize, seed: u64) -> Vec<f64> {
    uniform_values(n * c, seed)
        .chunks_exact(c)
        .flat_map(|row| {
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt();
            row.iter().map(move |v| v / norm).collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn circle_loss_gradients_match_finite_differences() {
    let (n, m, c) = (5, 6, 4);
    let config = LossConfig::default();
    let gt = NodeCorrespondences {
        ref_indices: vec![0, 1, 2, 3, 4, 4],
        src_indices: vec![0, 2, 1, 3, 5, 0],
        overlaps: vec![0.5, 0.3, 0.05, 0.8, 0.2, 0.6],
    };
    let ref0 = unit_rows(n, c, 1);
    let src0 = unit_rows(m, c, 2);
    let ref_feats = tensor([n, c], ref0.clone()).require_grad();
    let src_feats = tensor([m, c], src0.clone()).require_grad();
    let loss = coarse_matching_loss(ref_feats.clone(), src_feats.clone(), &gt, &config).unwrap();
    let grads = loss.backward();
    let grad_ref = host(&ref_feats.grad(&grads).expect("ref gradient"));
    let grad_src = host(&src_feats.grad(&grads).expect("src gradient"));

    // The weights of the base point, held fixed under the perturbations.
    let distances = feature_distances(tensor([n, c], ref0.clone()), tensor([m, c], src0.clone()));
    let d: Vec<f32> = host(&distances).iter().map(|&v| v as f32).collect();
    let weights = CircleWeights::new(&d, [n, m], &gt, &config).unwrap();
    assert!(
        !weights.rows.is_empty() && !weights.cols.is_empty(),
        "informative rows and columns"
    );
    assert!(weights.positive.iter().any(|&w| w > 0.0) && weights.negative.iter().any(|&w| w > 0.0));
    let loss_at = |r: Vec<f64>, s: Vec<f64>| {
        scalar(
            &weighted_circle_loss(
                feature_distances(tensor([n, c], r), tensor([m, c], s)),
                &weights,
                &config,
            )
            .unwrap(),
        )
    };
    assert!((loss_at(ref0.clone(), src0.clone()) - scalar(&loss)).abs() < 1e-12);
    compare("dL/dref", &grad_ref, &ref0, |r| loss_at(r, src0.clone()));
    compare("dL/dsrc", &grad_src, &src0, |s| loss_at(ref0.clone(), s));
}

/// Two patch pairs of `k` points: pair 0 maps ref points onto most src points (with a few
/// unmatched on each side and one invalid slot per side), pair 1 has no partner at all.
fn patch_pairs(k: usize, ref_from_src: &Isometry3<f64>) -> PatchPairs {
    let noise = uniform_values(2 * k * 3, 9);
    let mut ref_points = Vec::new();
    let mut src_points = Vec::new();
    for p in 0..2 {
        for i in 0..k {
            let r = [
                0.1 * i as f64 + 0.3 * p as f64,
                0.05 * (i % 3) as f64,
                0.02 * p as f64,
            ];
            ref_points.push(r.map(|v| v as f32));
            // src slot j = k-1-i mirrors ref slot i within 1 cm; in pair 1 it is 1 m away.
            let offset = if p == 0 { 0.0 } else { 1.0 };
            let target = Point3::new(
                r[0] + 0.01 * noise[(p * k + i) * 3] + offset,
                r[1] + 0.01 * noise[(p * k + i) * 3 + 1],
                r[2] + 0.01 * noise[(p * k + i) * 3 + 2],
            );
            let s = ref_from_src.inverse() * target;
            src_points.push([s.x as f32, s.y as f32, s.z as f32]);
        }
        // Reverse the src order of this pair so that matches are off the diagonal.
        let start = src_points.len() - k;
        src_points[start..].reverse();
    }
    // Push one src point of pair 0 out of reach, and mark one slot per side invalid.
    src_points[1] = [5.0, 5.0, 5.0];
    let mut ref_valid = vec![true; 2 * k];
    let mut src_valid = vec![true; 2 * k];
    ref_valid[k - 1] = false;
    src_valid[2 * k - 1] = false;
    PatchPairs {
        num_points: k,
        ref_points,
        src_points,
        ref_valid,
        src_valid,
    }
}

#[test]
fn point_matching_loss_gradients_through_the_optimal_transport_match_finite_differences() {
    let (p, k) = (2, 4);
    let ref_from_src = Isometry3::from_parts(
        Translation3::new(0.2, -0.3, 0.1),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 0.5, -0.2)),
    );
    let patches = patch_pairs(k, &ref_from_src);
    let labels = fine_matching_labels(&patches, &ref_from_src, 0.05).unwrap();
    let k1 = k + 1;
    let (mut matched, mut slack_rows, mut slack_cols) = (0, 0, 0);
    for &l in &labels {
        let (i, j) = ((l % (k1 * k1)) / k1, l % k1);
        match (i == k, j == k) {
            (false, false) => matched += 1,
            (false, true) => slack_rows += 1,
            (true, false) => slack_cols += 1,
            (true, true) => panic!("the dustbin corner is never a label"),
        }
    }
    // Pair 0: ref 0, 1 match src 3, 2; ref 2 lost src 1; src 0's partner (ref 3) is invalid.
    // Pair 1: nothing matches (4 valid ref, 3 valid src).
    assert_eq!((matched, slack_rows, slack_cols), (2, 1 + 4, 2 + 3));

    let config = LossConfig::default();
    let mask = |valid: &[bool]| -> Tensor<2, Bool> {
        Tensor::from_data(TensorData::new(valid.to_vec(), [p, k]), &device())
    };
    let loss_of = |scores: Tensor<3>, alpha: Tensor<1>| {
        let mut ot = OptimalTransportConfig {
            num_iterations: 10,
            init_alpha: 1.0,
        }
        .init(&device());
        ot.alpha = Param::from_tensor(alpha);
        let assignment = ot.forward(scores, mask(&patches.ref_valid), mask(&patches.src_valid));
        fine_matching_loss(assignment, &patches, &ref_from_src, &config).unwrap()
    };
    let scores0 = uniform_values(p * k * k, 4);
    let alpha0 = vec![0.7];
    let scores = tensor([p, k, k], scores0.clone()).require_grad();
    let alpha = tensor([1], alpha0.clone()).require_grad();
    let grads = loss_of(scores.clone(), alpha.clone()).backward();
    let grad_scores = host(&scores.grad(&grads).expect("score gradient"));
    let grad_alpha = host(&alpha.grad(&grads).expect("alpha gradient"));
    let at = |s: Vec<f64>, a: Vec<f64>| scalar(&loss_of(tensor([p, k, k], s), tensor([1], a)));
    compare("dL/dscores", &grad_scores, &scores0, |s| {
        at(s, alpha0.clone())
    });
    compare("dL/dalpha", &grad_alpha, &alpha0, |a| {
        at(scores0.clone(), a)
    });
}
