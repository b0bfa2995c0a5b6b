//! Weights I/O: parameter counts and state-dict keys against the official dumps
//! (`shared/reference/{param_counts,state_dict}_*`), official weights loading with typed errors
//! for every kind of mismatch, and save → load round trips.

use std::collections::BTreeMap;
use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use safetensors::SafeTensors;
use se3et_model::ModelError;
use se3et_model::config::Se3etConfig;
use se3et_model::se3et::{Se3et, Se3etInput, UNUSED_OFFICIAL_PREFIXES};
use se3et_model::test_util::{shared_file_or_skip, tensor_values};
use se3et_model::weights::module_to_bytes;

/// (config, official experiment name).
fn official_configs() -> [(Se3etConfig, &'static str); 5] {
    [
        (
            Se3etConfig::se3et_i_3dmatch().with_reference_weights(),
            "se3eti.3dmatch",
        ),
        (
            Se3etConfig::se3et_e_3dmatch().with_reference_weights(),
            "se3ete.3dmatch",
        ),
        (
            Se3etConfig::se3et_i2_3dmatch().with_reference_weights(),
            "se3eti2.3dmatch",
        ),
        (
            Se3etConfig::se3et_e2_3dmatch().with_reference_weights(),
            "se3ete2.3dmatch",
        ),
        (
            Se3etConfig::se3et_i_kitti().with_reference_weights(),
            "se3eti.kitti",
        ),
    ]
}

fn official_count(json: &serde_json::Value, key: &str) -> usize {
    json[key].as_u64().unwrap_or_else(|| panic!("no {key}")) as usize
}

#[test]
fn se3et_i_reference_mode_has_the_papers_parameter_counts() {
    let model = Se3et::init(
        &Se3etConfig::se3et_i_3dmatch().with_reference_weights(),
        &Device::flex(),
    )
    .unwrap();
    assert_eq!(model.num_params(), 13_917_697);
    assert_eq!(model.backbone.num_params(), 10_097_920);
    assert_eq!(model.transformer.num_params(), 3_819_776);
    assert_eq!(model.optimal_transport.num_params(), 1);
}

#[test]
fn every_official_config_matches_its_official_parameter_counts_and_state_dict_keys() {
    let test = "every_official_config_matches_its_official_parameter_counts_and_state_dict_keys";
    let device = Device::flex();
    for (config, experiment) in official_configs() {
        let (Some(counts), Some(state_dict)) = (
            shared_file_or_skip(&format!("reference/param_counts_{experiment}.json"), test),
            shared_file_or_skip(&format!("reference/state_dict_{experiment}.tsv"), test),
        ) else {
            return;
        };
        let counts: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(counts).unwrap()).unwrap();
        let model = Se3et::init(&config, &device).unwrap();
        // The KITTI model's official rotation_supervision / permutation_invariant modules are
        // never used in its forward pass; they are not built (41,975,041 without them).
        let unused: usize = [
            "rotation_supervision_trainable",
            "permutation_invariant_trainable",
        ]
        .iter()
        .filter_map(|key| counts[*key].as_u64())
        .sum::<u64>() as usize;
        assert_eq!(
            model.num_params(),
            official_count(&counts, "total_trainable") - unused,
            "{experiment} total"
        );
        assert_eq!(
            model.backbone.num_params(),
            official_count(&counts, "backbone_trainable"),
            "{experiment} backbone"
        );
        assert_eq!(
            model.transformer.num_params(),
            official_count(&counts, "transformer_trainable"),
            "{experiment} transformer"
        );
        if experiment == "se3eti.kitti" {
            assert_eq!(model.num_params(), 41_975_041);
        }

        // The saved file holds exactly the official keys with the official shapes.
        let bytes = module_to_bytes(&model, &model.derived_tables(), &[]).unwrap();
        let view = SafeTensors::deserialize(&bytes).unwrap();
        let ours: BTreeMap<String, Vec<usize>> = view
            .tensors()
            .into_iter()
            .map(|(name, t)| (name, t.shape().to_vec()))
            .collect();
        let official: BTreeMap<String, Vec<usize>> = std::fs::read_to_string(state_dict)
            .unwrap()
            .lines()
            .filter(|line| !line.trim().is_empty())
            .map(|line| {
                let mut fields = line.split('\t');
                let key = fields.next().unwrap().to_string();
                let shape = fields
                    .next()
                    .unwrap()
                    .trim_matches(|c| c == '(' || c == ')')
                    .split(',')
                    .filter(|s| !s.trim().is_empty())
                    .map(|s| s.trim().parse().unwrap())
                    .collect();
                (key, shape)
            })
            .filter(|(key, _)| !UNUSED_OFFICIAL_PREFIXES.iter().any(|p| key.starts_with(p)))
            .collect();
        let missing: Vec<&String> = official.keys().filter(|k| !ours.contains_key(*k)).collect();
        let extra: Vec<&String> = ours.keys().filter(|k| !official.contains_key(*k)).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "{experiment}: missing {missing:?}, extra {extra:?}"
        );
        for (key, shape) in &official {
            assert_eq!(&ours[key], shape, "{experiment}: {key}");
        }
    }
}

fn official_i2_weights(test: &str) -> Option<(Vec<u8>, std::path::PathBuf)> {
    let path = shared_file_or_skip(
        "fixtures/reference/se3eti2_random_weights.safetensors",
        test,
    )?;
    Some((std::fs::read(&path).unwrap(), path))
}

/// Rewrites safetensors bytes with `edit` applied to the (name, dtype, shape, data) list.
fn rewrite(
    bytes: &[u8],
    edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>),
) -> Vec<u8> {
    let view = SafeTensors::deserialize(bytes).unwrap();
    let mut entries: Vec<_> = view
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    edit(&mut entries);
    let views: Vec<_> = entries
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, None).unwrap()
}

#[test]
fn official_weights_with_missing_unexpected_misshapen_or_altered_entries_are_typed_errors() {
    let test =
        "official_weights_with_missing_unexpected_misshapen_or_altered_entries_are_typed_errors";
    let Some((bytes, path)) = official_i2_weights(test) else {
        return;
    };
    let device = Device::flex();
    let config = Se3etConfig::se3et_i2_3dmatch().with_reference_weights();
    let load = |bytes: Vec<u8>| {
        Se3et::load_bytes(
            &config,
            bytes,
            "param.",
            Path::new("w.safetensors"),
            &device,
        )
    };
    assert!(Se3et::load_bytes(&config, bytes.clone(), "param.", &path, &device).is_ok());

    let key = "param.transformer.in_proj.weight";
    let missing = rewrite(&bytes, |e| e.retain(|entry| entry.0 != key));
    match load(missing) {
        Err(ModelError::MissingKeys { keys, .. }) => {
            assert_eq!(keys, vec![key.to_string()]);
        }
        other => panic!("expected MissingKeys, got {other:?}"),
    }

    let unexpected = rewrite(&bytes, |e| {
        e.push((
            "param.transformer.bogus.weight".into(),
            safetensors::Dtype::F32,
            vec![1],
            vec![0; 4],
        ));
    });
    match load(unexpected) {
        Err(ModelError::UnexpectedKeys { keys, .. }) => {
            assert_eq!(keys, vec!["transformer.bogus.weight".to_string()]);
        }
        other => panic!("expected UnexpectedKeys, got {other:?}"),
    }

    let misshapen = rewrite(&bytes, |e| {
        let entry = e
            .iter_mut()
            .find(|entry| entry.0 == "param.optimal_transport.alpha")
            .unwrap();
        entry.2 = vec![1, 1];
    });
    match load(misshapen) {
        Err(ModelError::ShapeMismatch { mismatches, .. }) => {
            assert!(
                mismatches
                    .iter()
                    .any(|m| m.contains("optimal_transport.alpha")),
                "{mismatches:?}"
            );
        }
        other => panic!("expected ShapeMismatch, got {other:?}"),
    }

    let frozen = "param.backbone.encoder2_2.interso3.conv.kernel_points";
    let altered = rewrite(&bytes, |e| {
        let entry = e.iter_mut().find(|entry| entry.0 == frozen).unwrap();
        entry.3[0..4].copy_from_slice(&1.5f32.to_le_bytes());
    });
    match load(altered) {
        Err(ModelError::DerivedTableMismatch { key, .. }) => assert_eq!(key, frozen),
        other => panic!("expected DerivedTableMismatch, got {other:?}"),
    }

    assert!(matches!(
        Se3et::load(&config, Path::new("/nonexistent/w.safetensors"), &device),
        Err(ModelError::Io { .. })
    ));
    assert!(matches!(
        load(b"not a safetensors file".to_vec()),
        Err(ModelError::Safetensors { .. })
    ));
}

fn demo_crop(name: &str, count: usize) -> Vec<[f32; 3]> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    let points = se3et_cloud::io::read(&path).unwrap().points;
    // The `count` points nearest the cloud's first point: a compact, overlapping crop.
    let centre = points[0];
    let mut indexed: Vec<(f32, [f32; 3])> = points
        .iter()
        .map(|p| ((0..3).map(|d| (p[d] - centre[d]).powi(2)).sum(), *p))
        .collect();
    indexed.sort_by(|a, b| a.0.total_cmp(&b.0));
    indexed.into_iter().take(count).map(|(_, p)| p).collect()
}

#[test]
fn saved_weights_load_back_and_give_identical_outputs() {
    let device = Device::flex();
    let config = Se3etConfig::tiny().with_reference_weights();
    let model = Se3et::init(&config, &device).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.safetensors");
    model.save(&path).unwrap();
    let loaded = Se3et::load(&config, &path, &device).unwrap();
    let ref_points = demo_crop("ref.npy", 1500);
    let src_points = demo_crop("src.npy", 1500);
    let run = |m: &Se3et| {
        m.forward(
            Se3etInput::Clouds {
                ref_points: ref_points.clone(),
                src_points: src_points.clone(),
            },
            &device,
        )
        .unwrap()
    };
    let (a, b) = (run(&model), run(&loaded));
    assert_eq!(tensor_values(&a.ref_feats_c), tensor_values(&b.ref_feats_c));
    assert_eq!(a.coarse, b.coarse);
    assert_eq!(a.correspondences, b.correspondences);
    assert_eq!(a.ref_from_src, b.ref_from_src);

    // A file for another config is rejected by shape.
    let other = Se3etConfig {
        backbone: se3et_model::backbone::BackboneConfig {
            init_dim: 16,
            ..config.backbone.clone()
        },
        geotransformer: se3et_model::transformer::TransformerConfig {
            input_dim: 256,
            ..config.geotransformer.clone()
        },
        ..config.clone()
    };
    assert!(matches!(
        Se3et::load(&other, &path, &device),
        Err(ModelError::ShapeMismatch { .. })
    ));
}

#[test]
fn forward_drops_the_per_stage_features_unless_asked_to_keep_them() {
    let device = Device::flex();
    device.seed(5);
    let config = Se3etConfig::tiny();
    let model = Se3et::init(&config, &device).unwrap();
    let input = || Se3etInput::Clouds {
        ref_points: demo_crop("ref.npy", 1500),
        src_points: demo_crop("src.npy", 1500),
    };
    let lean = model.forward(input(), &device).unwrap();
    let kept = model.forward_keeping_stages(input(), &device).unwrap();
    assert!(lean.backbone.stage_equivariant.is_empty());
    assert!(lean.backbone.stage_invariant.is_empty() && lean.backbone.decoder.is_empty());
    let stages = config.backbone.num_stages;
    assert_eq!(kept.backbone.stage_equivariant.len(), stages);
    assert_eq!(kept.backbone.stage_invariant.len(), stages);
    assert!(!kept.backbone.decoder.is_empty());
    assert_eq!(lean.ref_from_src, kept.ref_from_src);
    assert_eq!(
        tensor_values(&lean.backbone.feats_c),
        tensor_values(&kept.backbone.feats_c)
    );
}

/// safetensors keeps file metadata in a hash map; the same weights must still give the same bytes
/// (checkpoints are compared bit for bit), so the header is written with its keys sorted.
#[test]
fn the_same_weights_serialise_to_the_same_bytes_with_a_sorted_header() {
    let model = Se3et::init(&Se3etConfig::tiny(), &Device::flex()).unwrap();
    let metadata = [("format", "pt"), ("model", "tiny"), ("a", "1"), ("z", "2")];
    let first = module_to_bytes(&model, &model.derived_tables(), &metadata).unwrap();
    for _ in 0..8 {
        let again = module_to_bytes(&model, &model.derived_tables(), &metadata).unwrap();
        assert!(again == first, "two serialisations of one model differ");
    }
    let header_len = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
    assert_eq!(header_len % 8, 0, "header not padded to 8 bytes");
    let header = std::str::from_utf8(&first[8..8 + header_len]).unwrap();
    let keys: Vec<usize> = ["\"a\"", "\"format\"", "\"model\"", "\"z\""]
        .iter()
        .map(|key| header.find(key).unwrap())
        .collect();
    assert!(keys.is_sorted(), "metadata keys not sorted: {header:.200}");
    // Still a valid file whose tensors load back into a model.
    let mut loaded = Se3et::init(&Se3etConfig::tiny(), &Device::flex()).unwrap();
    se3et_model::weights::load_module_from_bytes(&mut loaded, first.clone(), "", Path::new("mem"))
        .unwrap();
    let reloaded = module_to_bytes(&loaded, &loaded.derived_tables(), &metadata).unwrap();
    assert!(reloaded == first, "a reloaded model serialises differently");
    let (_, metadata_read) = SafeTensors::read_metadata(&first).unwrap();
    assert_eq!(
        metadata_read
            .metadata()
            .as_ref()
            .and_then(|m| m.get("z"))
            .map(String::as_str),
        Some("2")
    );
}
