//! The pyramid against the official one: `fixtures/reference/grid_subsample_and_neighbors` (official
//! SE3ET commit b69907b, C++ grid subsampling and nanoflann radius search, 3DMatch settings, a
//! jittered 1200 + 1200 point crop of the demo pair; see the fixtures README).

use std::collections::HashMap;
use std::path::PathBuf;

use safetensors::{Dtype, SafeTensors};
use se3et_cloud::neighbors::squared_distance;
use se3et_cloud::pyramid::{NeighborTable, PyramidConfig, build_pyramid, radius_neighbor_table};
use se3et_cloud::voxel::{VoxelMode, voxel_subsample_points};

const CASE: &str = "fixtures/reference/grid_subsample_and_neighbors.safetensors";

fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("SE3ET_SHARED") {
        Some(dir) => PathBuf::from(dir),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    };
    dir.join(CASE).is_file().then_some(dir)
}

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn load(test: &str) -> Option<Self> {
        let Some(dir) = shared_dir() else {
            eprintln!("SKIPPED {test}: ../shared not found (needs {CASE})");
            return None;
        };
        Some(Self {
            bytes: std::fs::read(dir.join(CASE)).unwrap(),
        })
    }

    fn tensor(&self, name: &str) -> (Vec<usize>, Dtype, Vec<u8>) {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        let t = st.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        (t.shape().to_vec(), t.dtype(), t.data().to_vec())
    }

    fn points(&self, name: &str) -> Vec<[f32; 3]> {
        let (shape, dtype, data) = self.tensor(name);
        assert_eq!((dtype, shape.len(), shape[1]), (Dtype::F32, 2, 3), "{name}");
        data.chunks_exact(12)
            .map(|c| {
                std::array::from_fn(|i| f32::from_le_bytes(c[4 * i..4 * i + 4].try_into().unwrap()))
            })
            .collect()
    }

    fn ints(&self, name: &str) -> (Vec<usize>, Vec<usize>) {
        let (shape, dtype, data) = self.tensor(name);
        assert_eq!(dtype, Dtype::I64, "{name}");
        let values = data
            .chunks_exact(8)
            .map(|c| usize::try_from(i64::from_le_bytes(c.try_into().unwrap())).unwrap())
            .collect();
        (shape, values)
    }

    fn lengths(&self, stage: usize) -> [usize; 2] {
        let (_, v) = self.ints(&format!("output.lengths.{stage}"));
        [v[0], v[1]]
    }

    fn table(&self, name: &str) -> NeighborTable {
        let (shape, indices) = self.ints(name);
        NeighborTable {
            num_rows: shape[0],
            num_cols: shape[1],
            indices,
            sentinel: 0,
        }
    }
}

fn bits(p: &[f32; 3]) -> [u32; 3] {
    p.map(f32::to_bits)
}

fn sorted_bits(points: &[[f32; 3]]) -> Vec<[u32; 3]> {
    let mut v: Vec<[u32; 3]> = points.iter().map(bits).collect();
    v.sort_unstable();
    v
}

/// Position of every point of `ours` in `theirs`, matched by exact coordinates.
fn index_map(ours: &[[f32; 3]], theirs: &[[f32; 3]]) -> Vec<usize> {
    let lookup: HashMap<[u32; 3], usize> = theirs
        .iter()
        .enumerate()
        .map(|(i, p)| (bits(p), i))
        .collect();
    assert_eq!(
        lookup.len(),
        theirs.len(),
        "fixture points must be distinct"
    );
    ours.iter().map(|p| lookup[&bits(p)]).collect()
}

/// Asserts that `ours` equals `theirs` after mapping our query rows and support indices to theirs.
fn assert_table_matches(
    name: &str,
    ours: &NeighborTable,
    theirs: &NeighborTable,
    query_map: &[usize],
    support_map: &[usize],
) {
    assert_eq!(ours.num_rows, theirs.num_rows, "{name}: rows");
    assert_eq!(
        ours.num_cols, theirs.num_cols,
        "{name}: columns (min(largest count, limit))"
    );
    let sentinel = support_map.len();
    assert_eq!(ours.sentinel, sentinel, "{name}: sentinel");
    for (i, &their_row) in query_map.iter().enumerate() {
        let mapped: Vec<usize> = ours
            .row(i)
            .iter()
            .map(|&j| {
                if j == sentinel {
                    sentinel
                } else {
                    support_map[j]
                }
            })
            .collect();
        assert_eq!(
            mapped,
            theirs.row(their_row),
            "{name}: row {i} (their row {their_row})"
        );
    }
}

/// The f32 centroid as the reference computes it for a small voxel (exact for the 2- and 3-point
/// voxels where the tie differences occur: the f64 sum of a few f32 values is exact).
fn reference_centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let inv = (1.0 / points.len() as f64) as f32;
    std::array::from_fn(|a| points.iter().map(|p| f64::from(p[a])).sum::<f64>() as f32 * inv)
}

/// Official stage-2 ties: `analysis_grid_subsampling.stage2.voxels_with_equidistant_candidates_float32`.
const OFFICIAL_STAGE2_TIE_VOXELS: usize = 7;

/// The official stage >= 2 points depend on the order of the official stage-1 points (a libstdc++
/// `unordered_map` order): "first on a tie" picks a different point of an exactly equidistant pair
/// than our "smallest index". So the whole pyramid matches through stage 1 (sets and all four tables
/// that use only stages 0 and 1); at stage 2 the sets differ exactly in tie voxels (checked: 4 of the
/// official 7), and later stages and tables inherit that. The rule itself is checked exactly, stage
/// by stage in the official order, by the other tests of this file.
#[test]
fn pyramid_built_from_the_fixture_stage0_points_matches_the_official_pyramid_up_to_grid_ties() {
    let test =
        "pyramid_built_from_the_fixture_stage0_points_matches_the_official_pyramid_up_to_grid_ties";
    let Some(fx) = Fixture::load(test) else {
        return;
    };
    let ref_points = fx.points("input.ref_points");
    let src_points = fx.points("input.src_points");
    let config = PyramidConfig::three_dmatch();
    let pyramid = build_pyramid(&ref_points, &src_points, &config).unwrap();
    assert_eq!(pyramid.num_stages(), 4);
    let theirs: Vec<Vec<[f32; 3]>> = (0..4)
        .map(|s| fx.points(&format!("output.points.{s}")))
        .collect();
    for stage in 0..4 {
        assert_eq!(
            pyramid.lengths[stage],
            fx.lengths(stage),
            "stage {stage} lengths"
        );
    }
    for (stage, their_points) in theirs.iter().enumerate().take(2) {
        let lengths = fx.lengths(stage);
        assert_eq!(
            sorted_bits(pyramid.ref_points(stage)),
            sorted_bits(&their_points[..lengths[0]])
        );
        assert_eq!(
            sorted_bits(pyramid.src_points(stage)),
            sorted_bits(&their_points[lengths[0]..])
        );
    }
    let map0 = index_map(&pyramid.points[0], &theirs[0]);
    let map1 = index_map(&pyramid.points[1], &theirs[1]);
    let table = |name: &str| fx.table(&format!("output.{name}"));
    assert_table_matches(
        "neighbors.0",
        &pyramid.neighbors[0],
        &table("neighbors.0"),
        &map0,
        &map0,
    );
    assert_table_matches(
        "neighbors.1",
        &pyramid.neighbors[1],
        &table("neighbors.1"),
        &map1,
        &map1,
    );
    assert_table_matches(
        "subsampling.0",
        &pyramid.subsampling[0],
        &table("subsampling.0"),
        &map1,
        &map0,
    );
    assert_table_matches(
        "upsampling.0",
        &pyramid.upsampling[0],
        &table("upsampling.0"),
        &map0,
        &map1,
    );

    // Stage 2: per voxel of the (identical) stage-1 sets, our pick equals theirs or ties with it.
    let voxel = config.voxel_size_m(2);
    let ours2: HashMap<[u32; 3], ()> = pyramid.points[2].iter().map(|p| (bits(p), ())).collect();
    let theirs2: HashMap<[u32; 3], ()> = theirs[2].iter().map(|p| (bits(p), ())).collect();
    let mut tie_differences = 0;
    for (cloud, stage1) in [
        ("ref", pyramid.ref_points(1)),
        ("src", pyramid.src_points(1)),
    ] {
        let mut voxels: std::collections::BTreeMap<[i64; 3], Vec<[f32; 3]>> = Default::default();
        for p in stage1 {
            voxels
                .entry(se3et_cloud::voxel::voxel_cell(p, voxel))
                .or_default()
                .push(*p);
        }
        for members in voxels.values() {
            let pick = |set: &HashMap<[u32; 3], ()>| {
                let picked: Vec<&[f32; 3]> = members
                    .iter()
                    .filter(|p| set.contains_key(&bits(p)))
                    .collect();
                assert_eq!(picked.len(), 1, "{cloud}: one stage-2 point per voxel");
                *picked[0]
            };
            let (a, b) = (pick(&ours2), pick(&theirs2));
            if a != b {
                let c = reference_centroid(members);
                let da = squared_distance(&a, &c).sqrt();
                let db = squared_distance(&b, &c).sqrt();
                assert_eq!(
                    da, db,
                    "{cloud}: stage-2 pick differs without a tie: {a:?} vs {b:?}"
                );
                tie_differences += 1;
            }
        }
    }
    eprintln!(
        "{test}: {tie_differences} stage-2 voxels resolve an exact tie differently from the official order"
    );
    assert!(
        tie_differences <= OFFICIAL_STAGE2_TIE_VOXELS,
        "{tie_differences} tie differences"
    );
}

#[test]
fn voxel_subsampling_of_each_official_stage_gives_the_next_official_stage_set() {
    let Some(fx) =
        Fixture::load("voxel_subsampling_of_each_official_stage_gives_the_next_official_stage_set")
    else {
        return;
    };
    for stage in 1..4 {
        let coarse = fx.points(&format!("output.points.{stage}"));
        let coarse_lengths = fx.lengths(stage);
        let fine = fx.points(&format!("output.points.{}", stage - 1));
        let fine_lengths = fx.lengths(stage - 1);
        let voxel = PyramidConfig::three_dmatch().voxel_size_m(stage);
        // In the official (unordered_map) order of the finer stage, so "first on a tie" is theirs.
        let (fine_ref, fine_src) = fine.split_at(fine_lengths[0]);
        let (coarse_ref, coarse_src) = coarse.split_at(coarse_lengths[0]);
        for (name, fine, coarse) in [("ref", fine_ref, coarse_ref), ("src", fine_src, coarse_src)] {
            let ours = voxel_subsample_points(fine, voxel, VoxelMode::NearestToCentroid).unwrap();
            assert_eq!(
                sorted_bits(&ours),
                sorted_bits(coarse),
                "stage {stage} {name}"
            );
        }
    }
}

#[test]
fn radius_tables_on_the_official_stage_points_equal_the_official_tables() {
    let Some(fx) =
        Fixture::load("radius_tables_on_the_official_stage_points_equal_the_official_tables")
    else {
        return;
    };
    let config = PyramidConfig::three_dmatch();
    let points: Vec<_> = (0..4)
        .map(|s| fx.points(&format!("output.points.{s}")))
        .collect();
    let lengths: Vec<_> = (0..4).map(|s| fx.lengths(s)).collect();
    let limits = &config.neighbor_limits;
    let check = |name: String, q: usize, s: usize, radius: f32, limit: usize| {
        let ours = radius_neighbor_table(
            &points[q], lengths[q], &points[s], lengths[s], radius, limit,
        )
        .unwrap();
        let mut theirs = fx.table(&name);
        theirs.sentinel = points[s].len();
        assert_eq!(ours, theirs, "{name}");
    };
    for i in 0..4 {
        check(
            format!("output.neighbors.{i}"),
            i,
            i,
            config.radius_m(i),
            limits[i],
        );
        if i < 3 {
            check(
                format!("output.subsampling.{i}"),
                i + 1,
                i,
                config.radius_m(i),
                limits[i],
            );
            check(
                format!("output.upsampling.{i}"),
                i,
                i + 1,
                2.0 * config.radius_m(i),
                limits[i + 1],
            );
        }
    }
}
