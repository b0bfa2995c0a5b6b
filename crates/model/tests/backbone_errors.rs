//! Configuration checks, parameter counts against the official models, and typed errors for bad
//! backbone input.

use burn::module::Module;
use burn::prelude::*;
use se3et_model::ModelError;
use se3et_model::backbone::{
    BackboneConfig, BackboneInput, ConvGeometry, NeighborIndices, WeightParametrization,
};

fn table(rows: usize, cols: usize, sentinel: usize) -> NeighborIndices {
    NeighborIndices {
        num_rows: rows,
        num_cols: cols,
        indices: vec![0; rows * cols],
        sentinel,
    }
}

#[test]
fn reference_backbones_have_the_official_parameter_counts() {
    // reference §8 (param_counts_*.json): SE3ET-I 10,097,920 (= paper 10.10 M), I2 2,532,480.
    let device = Device::flex();
    let count = |c: BackboneConfig| {
        c.with_parametrization(WeightParametrization::Reference)
            .init(&device)
            .expect("config")
            .num_params()
    };
    assert_eq!(count(BackboneConfig::se3et_3dmatch()), 10_097_920);
    assert_eq!(count(BackboneConfig::se3et2_3dmatch()), 2_532_480);
}

#[test]
fn equivariant_backbone_ties_each_convolution_to_27_of_36_weight_rows() {
    let device = Device::flex();
    let config = BackboneConfig::se3et2_3dmatch();
    let reference = config
        .clone()
        .with_parametrization(WeightParametrization::Reference)
        .init(&device)
        .expect("config");
    let equivariant = config.init(&device).expect("config");
    let conv = |m: &se3et_model::backbone::E2pn| m.encoder2_2.interso3.conv.weights.dims();
    assert_eq!(conv(&reference), [6, 6, 32, 32]);
    assert_eq!(conv(&equivariant), [27, 1, 32, 32]);
    assert!(equivariant.num_params() < reference.num_params());
}

#[test]
fn config_round_trips_through_toml_with_official_keys() {
    let config =
        BackboneConfig::se3et_kitti().with_parametrization(WeightParametrization::Reference);
    let text = toml::to_string(&config).expect("serialise");
    assert!(
        text.contains("init_radius = 1.275") && text.contains("parametrization = \"reference\"")
    );
    let back: BackboneConfig = toml::from_str(&text).expect("parse");
    assert_eq!(back, config);
    let official = "num_stages = 4\ninit_voxel_size = 0.025\ninit_radius = 0.0625\ninit_sigma = 0.05\n\
                    group_norm = 32\ninput_dim = 1\ninit_dim = 64\noutput_dim = 256\n";
    let parsed: BackboneConfig = toml::from_str(official).expect("official keys parse");
    assert_eq!(parsed, BackboneConfig::se3et_3dmatch());
    assert_eq!(parsed.parametrization, WeightParametrization::Equivariant);
}

#[test]
fn invalid_configs_are_rejected_with_the_offending_key() {
    let bad_groups = BackboneConfig {
        group_norm: 24,
        ..BackboneConfig::se3et_3dmatch()
    };
    assert!(
        matches!(bad_groups.validate(), Err(ModelError::Config(m)) if m.contains("group_norm"))
    );
    let bad_stages = BackboneConfig {
        num_stages: 3,
        ..BackboneConfig::se3et_3dmatch()
    };
    assert!(
        matches!(bad_stages.validate(), Err(ModelError::Config(m)) if m.contains("num_stages"))
    );
    let bad_radius = BackboneConfig {
        init_radius: f64::NAN,
        ..BackboneConfig::se3et_3dmatch()
    };
    assert!(
        matches!(bad_radius.init(&Device::flex()), Err(ModelError::Config(m)) if m.contains("init_radius"))
    );
}

#[test]
fn malformed_pyramids_and_points_give_typed_errors() {
    let device = Device::flex();
    let pts = vec![[0.0f32; 3]; 4];
    // Wrong sentinel.
    let err = BackboneInput::new(
        vec![pts.clone()],
        vec![table(4, 2, 3)],
        vec![],
        vec![],
        &device,
    )
    .unwrap_err();
    assert!(
        matches!(err, ModelError::InvalidInput(m) if m.contains("neighbors[0]") && m.contains("sentinel"))
    );
    // Index out of range.
    let mut t = table(4, 2, 4);
    t.indices[3] = 9;
    let err = BackboneInput::new(vec![pts.clone()], vec![t], vec![], vec![], &device).unwrap_err();
    assert!(matches!(err, ModelError::InvalidInput(m) if m.contains("out of range")));
    // Empty stage.
    let err = BackboneInput::new(vec![vec![]], vec![table(0, 1, 0)], vec![], vec![], &device)
        .unwrap_err();
    assert!(matches!(err, ModelError::InvalidInput(m) if m.contains("no points")));
    // Missing tables.
    let err = BackboneInput::new(
        vec![pts.clone(), pts.clone()],
        vec![table(4, 2, 4)],
        vec![],
        vec![],
        &device,
    )
    .unwrap_err();
    assert!(matches!(err, ModelError::InvalidInput(m) if m.contains("2 point stages")));
    // Non-finite point.
    let mut nan = pts.clone();
    nan[1][2] = f32::NAN;
    let err = ConvGeometry::new(&nan, &nan, &table(4, 2, 4), 0.0625, 0.05, &device).unwrap_err();
    assert!(matches!(err, ModelError::InvalidInput(m) if m.contains("not finite")));
    // A 1-stage pyramid fed to a 4-stage backbone.
    let input = BackboneInput::new(vec![pts], vec![table(4, 2, 4)], vec![], vec![], &device)
        .expect("valid 1-stage input");
    let backbone = BackboneConfig::se3et2_3dmatch()
        .init(&device)
        .expect("config");
    assert!(
        matches!(backbone.forward(&input), Err(ModelError::InvalidInput(m)) if m.contains("stages"))
    );
}
