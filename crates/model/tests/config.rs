//! The shipped `configs/*.toml` equal the built-in configs, round-trip through TOML, and bad
//! values are rejected with errors naming the key.

use std::path::{Path, PathBuf};

use se3et_model::ModelError;
use se3et_model::config::Se3etConfig;

const NAMES: [&str; 6] = [
    "se3et_i_3dmatch",
    "se3et_e_3dmatch",
    "se3et_i2_3dmatch",
    "se3et_e2_3dmatch",
    "se3et_i_kitti",
    "tiny",
];

fn config_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../configs/{name}.toml"))
}

fn error_text(text: &str) -> String {
    match Se3etConfig::from_toml_str(text, Path::new("test.toml")) {
        Ok(_) => panic!("config was accepted:\n{text}"),
        Err(error) => error.to_string(),
    }
}

fn i_text() -> String {
    std::fs::read_to_string(config_path("se3et_i_3dmatch")).unwrap()
}

#[test]
fn shipped_config_files_equal_the_builtin_configs() {
    for name in NAMES {
        let from_file = Se3etConfig::from_file(&config_path(name)).unwrap();
        assert_eq!(from_file, Se3etConfig::builtin(name).unwrap(), "{name}");
        assert_eq!(from_file.name, name);
    }
    assert!(Se3etConfig::builtin("se3et_x").is_none());
}

#[test]
fn configs_round_trip_through_toml() {
    for name in NAMES {
        let config = Se3etConfig::builtin(name).unwrap();
        let text = config.to_toml_string().unwrap();
        let parsed = Se3etConfig::from_toml_str(&text, Path::new("round_trip.toml")).unwrap();
        assert_eq!(parsed, config, "{name}");
    }
}

#[test]
fn official_values_are_those_of_the_reference_tables() {
    let e = Se3etConfig::se3et_e_3dmatch();
    let i = Se3etConfig::se3et_i_3dmatch();
    let kitti = Se3etConfig::se3et_i_kitti();
    assert_eq!(e.geotransformer.n_level_equiv, 2);
    assert_eq!(e.geotransformer.blocks.len(), 10);
    assert_eq!(i.geotransformer.blocks.len(), 6);
    assert_eq!(i.geotransformer.input_dim, 1024);
    assert_eq!(
        Se3etConfig::se3et_i2_3dmatch().geotransformer.input_dim,
        512
    );
    assert_eq!(kitti.backbone.num_stages, 5);
    assert_eq!(kitti.geotransformer.input_dim, 2048);
    assert_eq!(kitti.geotransformer.hidden_dim, 128);
    assert_eq!(kitti.model.num_points_in_patch, 128);
    assert_eq!(kitti.fine_matching.topk, 2);
    assert_eq!(kitti.fine_matching.acceptance_radius, 0.6);
    let pyramid = i.pyramid_config();
    assert_eq!(pyramid.neighbor_limits, vec![38, 36, 36, 38]);
    assert_eq!(pyramid.num_stages, 4);
    assert_eq!(pyramid.last_stage_max_points, Some(2000));
}

#[test]
fn invalid_configs_are_rejected_with_the_offending_key() {
    let text = i_text();
    let cases = [
        ("hidden_dim = 256", "hidden_dim = 254", "hidden_dim"),
        (
            "blocks = [\"self_eq\", \"cross\", \"self_eq\", \"cross\", \"self_eq\", \"cross\"]",
            "blocks = [\"self_eq\", \"crosss\"]",
            "crosss",
        ),
        ("num_stages = 4", "num_stages = 5", "neighbor_limits"),
        (
            "input_dim = 1024",
            "input_dim = 1000",
            "geotransformer.input_dim",
        ),
        (
            "neighbor_limits = [38, 36, 36, 38]",
            "neighbor_limits = [38, 36, 0, 38]",
            "neighbor_limits[2]",
        ),
        ("topk = 3", "topk = 100", "fine_matching.topk"),
        ("kanchor = 6", "kanchor = 12", "epn"),
        ("group_norm = 32", "group_norm = 7", "group_norm"),
        (
            "num_heads = 4",
            "num_heads = 4\nnum_layers = 2",
            "num_layers",
        ),
        ("use_dustbin = false", "use_dustbin = true", "use_dustbin"),
    ];
    for (from, to, needle) in cases {
        assert!(text.contains(from), "{from}");
        let message = error_text(&text.replacen(from, to, 1));
        assert!(
            message.contains(needle) && message.contains("test.toml"),
            "{to}: {message}"
        );
    }
}

#[test]
fn missing_or_malformed_config_files_are_typed_errors() {
    let missing = Path::new("/nonexistent/se3et.toml");
    assert!(matches!(
        Se3etConfig::from_file(missing),
        Err(ModelError::Io { path, .. }) if path == missing
    ));
    let dir = tempfile::tempdir().unwrap();
    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, "[backbone\nnum_stages = ").unwrap();
    assert!(matches!(
        Se3etConfig::from_file(&broken),
        Err(ModelError::ConfigFile { path, .. }) if path == broken
    ));
}
