//! Tests of the mapping steps with a fake pairwise registrar on a synthetic corridor.

use super::*;
use crate::pipeline::VoxelSource;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

/// A corridor 12 m long: floor and two walls, points in the world frame.
fn corridor(rng: &mut StdRng) -> Vec<[f32; 3]> {
    (0..60_000)
        .map(|k| {
            let x = rng.random_range(0.0..12.0_f32);
            let (a, b) = (
                rng.random_range(-1.0..1.0_f32),
                rng.random_range(0.0..2.5_f32),
            );
            match k % 3 {
                0 => [x, a, 0.0],
                1 => [x, -1.0, b],
                _ => [x, 1.0, b],
            }
        })
        .collect()
}

/// Ten scans walking the corridor, 1 m apart and 2.5 m deep, the last back at the start;
/// each in its own frame (`world[k]` maps it into the world).
fn scans(rng: &mut StdRng) -> (Vec<PointCloud>, Vec<Isometry3<f64>>) {
    let points = corridor(rng);
    let starts = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 0.2];
    let mut clouds = Vec::new();
    let mut world = Vec::new();
    for start in starts {
        let pose = Isometry3::from_parts(
            Translation3::new(start + 1.0, rng.random_range(-0.3..0.3), 1.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            )),
        );
        let inside: Vec<[f32; 3]> = points
            .iter()
            .filter(|p| (start as f32..start as f32 + 2.5).contains(&p[0]))
            .copied()
            .collect();
        clouds.push(PointCloud::from_points(se3::transform_points(
            &pose.inverse(),
            &inside,
        )));
        world.push(pose);
    }
    (clouds, world)
}

fn answer(ref_from_src: Isometry3<f64>, reliable: bool) -> RegistrationResult {
    RegistrationResult {
        ref_from_src,
        method: "test".into(),
        num_correspondences: 100,
        inlier_ratio: 0.5,
        timings_ms: Default::default(),
        reliable,
        warnings: Vec::new(),
        fitness: 0.5,
        inlier_rmse_m: 0.01,
        voxel_size_m: 0.05,
        voxel_size_source: VoxelSource::Auto,
        scale_factor: 1.0,
        plausibility: None,
        correspondences: None,
        hypotheses: Vec::new(),
    }
}

/// The true relative pose of every pair, slightly perturbed, except the `wrong` ones (a
/// far-off pose) and the `unreliable` ones (flagged; their pose is true); records the pairs.
struct Fake {
    world: Vec<Isometry3<f64>>,
    wrong: Vec<(usize, usize)>,
    unreliable: Vec<(usize, usize)>,
    asked: Vec<(usize, usize)>,
}

impl PairRegistrar for Fake {
    fn register(
        &mut self,
        r: usize,
        s: usize,
        _: &PointCloud,
        _: &PointCloud,
    ) -> Result<RegistrationResult, String> {
        self.asked.push((r, s));
        let mut rng = StdRng::seed_from_u64((r * 100 + s) as u64);
        let noise = Isometry3::from_parts(
            Translation3::new(
                rng.random_range(-0.01..0.01),
                rng.random_range(-0.01..0.01),
                rng.random_range(-0.01..0.01),
            ),
            UnitQuaternion::from_scaled_axis(Vector3::new(
                rng.random_range(-0.005..0.005),
                rng.random_range(-0.005..0.005),
                rng.random_range(-0.005..0.005),
            )),
        );
        let truth = self.world[r].inverse() * self.world[s];
        if self.wrong.contains(&(r, s)) {
            let off = Isometry3::from_parts(
                Translation3::new(0.8, -0.5, 0.3),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 1.2)),
            );
            return Ok(answer(off * truth, true));
        }
        Ok(answer(noise * truth, !self.unreliable.contains(&(r, s))))
    }
}

/// (5, 7) comes before (6, 7) in the list: a spanning tree by order alone would start the
/// fit from it; its broken loop keeps it out.
#[test]
fn wrong_edges_are_rejected_the_loop_is_closed_and_chaining_alone_goes_astray() {
    let mut rng = StdRng::seed_from_u64(3);
    let (clouds, world) = scans(&mut rng);
    let wrong = [(3, 4), (5, 7)];
    let mut fake = Fake {
        world: world.clone(),
        wrong: wrong.to_vec(),
        unreliable: Vec::new(),
        asked: Vec::new(),
    };
    let map = build_map(&clouds, &mut fake, &MapConfig::default(), &mut ()).unwrap();
    assert_eq!(map.anchor, 0);
    assert_eq!(map.voxel_size, 0.05);
    // Window 2: every scan onto the two before it, in order.
    let sequence: Vec<(usize, usize)> = fake.asked.iter().copied().take(17).collect();
    assert_eq!(&sequence[..4], [(0, 1), (0, 2), (1, 2), (1, 3)]);
    let loops: Vec<(usize, usize)> = map
        .edges
        .iter()
        .filter(|e| e.kind == EdgeKind::Loop)
        .map(|e| (e.ref_scan, e.src_scan))
        .collect();
    // The last scan is back at the start: it closes loops with the first ones.
    assert!(
        loops.contains(&(0, 9)) && loops.contains(&(1, 9)),
        "{loops:?}"
    );
    assert!(loops.iter().all(|(i, j)| j - i > 2) && loops.len() <= 20);
    for e in &map.edges {
        let pair = (e.ref_scan, e.src_scan);
        assert_eq!(e.inlier, !wrong.contains(&pair), "edge {pair:?}");
    }
    let placed = placed_within(&map.map_from_scan, map.anchor, &world, 2.0, 0.05);
    assert!(placed.iter().all(|&p| p), "{placed:?}");
    // Chaining the consecutive answers carries the wrong one into every later scan.
    let chained = placed_within(&map.chained, 0, &world, 15.0, 0.3);
    assert_eq!(chained, (0..10).map(|k| k < 4).collect::<Vec<_>>());
}

#[test]
fn scans_joined_only_by_an_unreliable_answer_are_bridged_or_left_unplaced() {
    let mut rng = StdRng::seed_from_u64(4);
    let (clouds, world) = scans(&mut rng);
    let config = MapConfig {
        window: 1,
        bridge_scans: 0,
        loop_closures: false,
        ..MapConfig::default()
    };
    let mut fake = Fake {
        world: world.clone(),
        wrong: Vec::new(),
        unreliable: vec![(5, 6)],
        asked: Vec::new(),
    };
    let map = build_map(&clouds, &mut fake, &config, &mut ()).unwrap();
    // Groups {0..5} and {6..9}: the larger holds scan 0.
    assert_eq!(map.anchor, 0);
    let has_pose: Vec<bool> = map.map_from_scan.iter().map(Option::is_some).collect();
    assert_eq!(has_pose, (0..10).map(|k| k <= 5).collect::<Vec<_>>());
    // A chain alone drifts: the benchmark's tolerance, not the tighter one of the loop test.
    let all_placed = |map: &SequenceMap| {
        placed_within(&map.map_from_scan, map.anchor, &world, 15.0, 0.3)
            .iter()
            .all(|&p| p)
    };
    let counted = MapConfig {
        unreliable_weight: 0.5,
        ..config
    };
    let map = build_map(&clouds, &mut fake, &counted, &mut ()).unwrap();
    assert!(all_placed(&map));
    assert_eq!(map.edges[5].weight, 0.5);
    // Bridges: 2 of the unplaced group (6 and 9) against 2 placed scans (0 and 5), less the
    // pair registered before (5, 6); the wrong one, (0, 9), agrees with neither other.
    let bridged = MapConfig {
        bridge_scans: 2,
        ..config
    };
    fake.asked.clear();
    fake.wrong = vec![(0, 9)];
    let map = build_map(&clouds, &mut fake, &bridged, &mut ()).unwrap();
    assert!(all_placed(&map));
    assert_eq!(&fake.asked[9..], [(0, 6), (0, 9), (5, 9)]);
    let bridges: Vec<(f64, bool)> = map.edges[9..]
        .iter()
        .map(|e| (e.weight, e.inlier))
        .collect();
    assert_eq!(bridges, [(1.0, true), (0.0, false), (1.0, true)]);
    assert!(map.edges[9..].iter().all(|e| e.kind == EdgeKind::Bridge));
    // One bridge alone confirms nothing: the group stays unplaced.
    let single = MapConfig {
        bridge_scans: 1,
        ..config
    };
    let map = build_map(&clouds, &mut fake, &single, &mut ()).unwrap();
    assert_eq!(map.edges.len(), 10);
    assert_eq!(map.map_from_scan.iter().filter(|p| p.is_some()).count(), 6);
}

#[test]
fn the_merged_map_of_two_views_of_one_surface_is_that_surface_once() {
    let mut rng = StdRng::seed_from_u64(5);
    let (clouds, world) = scans(&mut rng);
    // Scans 0 and 9 cover nearly the same stretch (0–2.5 m and 0.2–2.7 m).
    let two = [clouds[0].clone(), clouds[9].clone()];
    let poses = [Some(world[0]), Some(world[9])];
    let map = merged_map(&two, &poses, 0.1).unwrap();
    let alone = merged_map(&two[..1], &poses[..1], 0.1).unwrap();
    let extra = map.len() as f64 / alone.len() as f64;
    assert!(
        (1.0..1.2).contains(&extra),
        "{} vs {}",
        map.len(),
        alone.len()
    );
    let unplaced = merged_map(&two, &[Some(world[0]), None], 0.1).unwrap();
    assert_eq!(unplaced.len(), alone.len());
    assert!(matches!(
        merged_map(&two, &poses[..1], 0.1),
        Err(RegistrationError::LengthMismatch { .. })
    ));
}

#[test]
fn placement_is_judged_relative_to_the_anchor_in_any_ground_truth_frame() {
    let mut rng = StdRng::seed_from_u64(6);
    let (_, world) = scans(&mut rng);
    let shift = Isometry3::from_parts(
        Translation3::new(5.0, -2.0, 1.0),
        UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 0.2, -1.0)),
    );
    // The estimate in scan 2's frame, the truth in another world frame.
    let estimate: Vec<Option<Isometry3<f64>>> =
        world.iter().map(|w| Some(world[2].inverse() * w)).collect();
    let truth: Vec<Isometry3<f64>> = world.iter().map(|w| shift * w).collect();
    assert!(
        placed_within(&estimate, 2, &truth, 0.1, 1e-6)
            .iter()
            .all(|&p| p)
    );
    let mut moved = estimate.clone();
    moved[7] = moved[7].map(|p| Isometry3::translation(0.0, 0.0, 0.4) * p);
    moved[8] = None;
    let placed = placed_within(&moved, 2, &truth, 15.0, 0.3);
    assert_eq!(placed.iter().filter(|&&p| !p).count(), 2);
    assert!(!placed[7] && !placed[8]);
    moved[2] = None;
    assert!(
        placed_within(&moved, 2, &truth, 15.0, 0.3)
            .iter()
            .all(|&p| !p)
    );
}

struct Failing;

impl PairRegistrar for Failing {
    fn register(
        &mut self,
        _: usize,
        _: usize,
        _: &PointCloud,
        _: &PointCloud,
    ) -> Result<RegistrationResult, String> {
        Err("no overlap".into())
    }
}

#[test]
fn bad_settings_too_few_scans_and_no_registered_pair_are_typed_errors() {
    let scan = PointCloud::from_points(vec![[0.0, 0.0, 0.0]; 3]);
    let two = [scan.clone(), scan];
    for (config, field) in [
        (
            MapConfig {
                window: 0,
                ..MapConfig::default()
            },
            "window",
        ),
        (
            MapConfig {
                loop_min_overlap: 1.5,
                ..MapConfig::default()
            },
            "loop_min_overlap",
        ),
        (
            MapConfig {
                translation_sigma_voxels: f64::NAN,
                ..MapConfig::default()
            },
            "translation_sigma_voxels",
        ),
    ] {
        let err = build_map(&two, &mut Failing, &config, &mut ()).unwrap_err();
        assert!(
            matches!(err, RegistrationError::InvalidConfig { field: f, .. } if f == field),
            "{err}"
        );
    }
    let err = build_map(&two[..1], &mut Failing, &MapConfig::default(), &mut ()).unwrap_err();
    assert!(err.to_string().contains("at least two scans"), "{err}");
    let err = build_map(&two, &mut Failing, &MapConfig::default(), &mut ()).unwrap_err();
    assert!(err.to_string().contains("could be registered"), "{err}");
}
