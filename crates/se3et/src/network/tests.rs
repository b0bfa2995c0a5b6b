use super::*;

fn demo_crop(name: &str, count: usize) -> PointCloud {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    let mut cloud = se3et_cloud::io::read(&path).unwrap();
    let centre = cloud.points[0];
    let d2 = |p: &[f32; 3]| (0..3).map(|i| (p[i] - centre[i]).powi(2)).sum::<f32>();
    cloud.points.sort_by(|a, b| d2(a).total_cmp(&d2(b)));
    cloud.points.truncate(count);
    PointCloud::from_points(cloud.points)
}

/// Random initialisation seeds the device's one RNG: tests that draw weights take turns.
static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn tiny_options() -> NetworkOptions {
    NetworkOptions {
        model: None,
        config_path: Some(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/tiny.toml"),
        ),
        weights_path: None,
        random_init: true,
        seed: 5,
        profile: true,
        scale: InputScale::Factor(1.0),
    }
}

#[test]
fn register_se3et_with_random_weights_warns_and_profiles_every_stage() {
    let _turn = DEVICE_RNG
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let ref_ = demo_crop("ref.npy", 1500);
    let src = demo_crop("src.npy", 1500);
    let result = register_se3et(&ref_, &src, &tiny_options()).unwrap();
    assert_eq!(result.method, "se3et");
    assert!(!result.reliable);
    assert!(result.warnings.iter().any(|w| w.contains("random weights")));
    for key in [
        "backbone",
        "transformer",
        "matching",
        "pose",
        "peak_memory_bytes",
        "total",
    ] {
        assert!(
            result.timings_ms.contains_key(key),
            "{key}: {:?}",
            result.timings_ms
        );
    }
    assert!(result.num_correspondences > 0);
    assert!((0.0..=1.0).contains(&result.inlier_ratio));
    // Same seed, same weights, same answer.
    let again = register_se3et(&ref_, &src, &tiny_options()).unwrap();
    assert_eq!(again.ref_from_src, result.ref_from_src);
}

#[test]
fn a_pair_scaled_by_a_power_of_two_registers_to_the_unscaled_pose_mapped_back() {
    let _turn = DEVICE_RNG
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let ref_ = demo_crop("ref.npy", 1500);
    let src = demo_crop("src.npy", 1500);
    // The demo pair has the density of the model's training data: auto leaves it alone.
    assert_eq!(
        input_scale_factor(&ref_, &src, 0.025, InputScale::Auto).unwrap(),
        1.0
    );
    let unscaled = register_se3et(&ref_, &src, &tiny_options()).unwrap();
    assert_eq!(unscaled.scale_factor, 1.0);
    for f in [0.125f64, 8.0] {
        let times_f = |c: &PointCloud| PointCloud::from_points(scaled(&c.points, f));
        let options = NetworkOptions {
            scale: InputScale::Auto,
            ..tiny_options()
        };
        let result = register_se3et(&times_f(&ref_), &times_f(&src), &options).unwrap();
        // Auto undoes the scaling exactly, so the network sees the unscaled clouds bit for bit.
        assert_eq!(result.scale_factor, 1.0 / f);
        assert_eq!(result.ref_from_src.rotation, unscaled.ref_from_src.rotation);
        assert_eq!(
            result.ref_from_src.translation.vector,
            unscaled.ref_from_src.translation.vector * f
        );
        assert_eq!(result.voxel_size_m, 0.025 * f);
        assert!((result.inlier_rmse_m - unscaled.inlier_rmse_m * f).abs() < 1e-9 * f);
        assert!(
            result
                .warnings
                .iter()
                .any(|w| w.contains("input scaled by"))
        );
    }
    assert!(
        input_scale_factor(&ref_, &src, 0.025, InputScale::Factor(0.0)).is_err(),
        "a zero factor is refused"
    );
}

#[test]
fn register_se3et_refuses_to_run_without_weights_or_random_init() {
    let cloud = demo_crop("ref.npy", 500);
    let options = NetworkOptions {
        random_init: false,
        ..tiny_options()
    };
    let message = register_se3et(&cloud, &cloud, &options)
        .unwrap_err()
        .to_string();
    assert!(message.contains("--weights"), "{message}");
    let missing = NetworkOptions {
        config_path: Some("/nonexistent/model.toml".into()),
        ..tiny_options()
    };
    assert!(register_se3et(&cloud, &cloud, &missing).is_err());
}

#[test]
fn the_shipped_model_loads_without_files_and_config_without_weights_is_refused() {
    // Loading initialises the parameters before overwriting them: it draws from the RNG too.
    let _turn = DEVICE_RNG
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let shipped = NetworkOptions {
        config_path: None,
        random_init: false,
        ..tiny_options()
    };
    let device = se3et_model::default_device();
    let model = load_model(&shipped, &device).unwrap();
    let on_disk = Se3etConfig::from_file(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models")
            .join(DEFAULT_MODEL)
            .join("model.toml"),
    )
    .unwrap();
    assert_eq!(model.config(), &on_disk);
    let by_name = NetworkOptions {
        model: Some("se3et-i2-synth".into()),
        ..shipped.clone()
    };
    let synth = load_model(&by_name, &device).unwrap();
    assert_eq!(
        synth.config(),
        &shipped_model(Some("se3et-i2-synth"))
            .unwrap()
            .config()
            .unwrap()
    );
    let message = NetworkOptions {
        model: Some("se3et-i2-synth".into()),
        ..tiny_options()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(message.contains("not both"), "{message}");
    let message = NetworkOptions {
        random_init: false,
        ..tiny_options()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(message.contains("shipped model"), "{message}");
    let both = NetworkOptions {
        weights_path: Some("w.safetensors".into()),
        ..shipped
    };
    assert!(
        both.validate().is_ok(),
        "weights alone go with the shipped config"
    );
    let message = NetworkOptions {
        random_init: true,
        ..both
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(message.contains("not both"), "{message}");
}

#[test]
fn one_forward_serves_every_pose_estimator_and_lgr_equals_the_plain_run() {
    let _turn = DEVICE_RNG
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let ref_ = demo_crop("ref.npy", 1500);
    let src = demo_crop("src.npy", 1500);
    let options = tiny_options();
    let network = LoadedNetwork::load(&options).unwrap();
    let (model, device) = (&network.model, &network.device);
    let plain = network.register(&ref_, &src, &options).unwrap();
    let poses = [
        PoseChoice::Ransac(50),
        PoseChoice::Lgr,
        PoseChoice::Ransac(5000),
    ];
    let results = register_with_model_poses(model, device, &ref_, &src, &options, &poses).unwrap();
    assert_eq!(results.len(), 3);
    assert_eq!(results[1].ref_from_src, plain.ref_from_src);
    assert_eq!(results[1].inlier_ratio, plain.inlier_ratio);
    for r in &results {
        assert!(!r.reliable, "random weights are never reliable");
        assert!(r.plausibility.is_some());
        assert!(r.timings_ms.contains_key("pose"));
        assert_eq!(r.num_correspondences, plain.num_correspondences);
    }
    // The top 50 is a strict subset of the correspondences.
    assert!(
        plain.num_correspondences > 50,
        "{}",
        plain.num_correspondences
    );
    let again = register_with_model_poses(model, device, &ref_, &src, &options, &poses).unwrap();
    for (a, b) in results.iter().zip(&again) {
        assert_eq!(a.ref_from_src, b.ref_from_src, "seeded RANSAC repeats");
    }
    assert!(register_with_model_poses(model, device, &ref_, &src, &options, &[]).is_err());
}
