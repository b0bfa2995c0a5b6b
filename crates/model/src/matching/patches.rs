//! Point-to-node partition: every fine point joins its nearest superpoint, and each superpoint's
//! patch is its `K` nearest assigned points (reference §2.2; official
//! `modules/ops/pointcloud_partition.py::point_to_node_partition`).

use crate::ModelError;

/// The patches of one cloud.
#[derive(Debug, Clone, PartialEq)]
pub struct NodePartition {
    /// Number of patch slots per node (`K`).
    pub point_limit: usize,
    /// Nearest node of every fine point.
    pub point_to_node: Vec<usize>,
    /// Per node: true when at least one point is assigned to it.
    pub node_valid: Vec<bool>,
    /// Row-major `[num_nodes, K]`: the node's nearest assigned points, ascending distance; slots
    /// without one hold the sentinel `num_points` (a padded zero point / feature).
    pub node_knn_indices: Vec<usize>,
    /// Row-major `[num_nodes, K]`: true where `node_knn_indices` is a real assigned point.
    pub node_knn_valid: Vec<bool>,
}

fn squared_distance(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    (0..3)
        .map(|d| (f64::from(a[d]) - f64::from(b[d])).powi(2))
        .sum()
}

/// Partitions `points` among `nodes` (official semantics: argmin over nodes of the squared
/// distance, first node on a tie; per node the `point_limit` nearest assigned points, ties by
/// point index; unassigned slots get the sentinel `points.len()`).
///
/// # Shapes
/// - `points`: `N` fine points, `nodes`: `M` superpoints
/// - output tables: `[M, point_limit]`
///
/// # Errors
/// [`ModelError::InvalidInput`] if there are no nodes or `point_limit` is zero.
pub fn point_to_node_partition(
    points: &[[f32; 3]],
    nodes: &[[f32; 3]],
    point_limit: usize,
) -> Result<NodePartition, ModelError> {
    if nodes.is_empty() || point_limit == 0 {
        return Err(ModelError::InvalidInput(format!(
            "point-to-node partition needs nodes and a positive patch size (got {} nodes, K = {point_limit})",
            nodes.len()
        )));
    }
    let point_to_node: Vec<usize> = points
        .iter()
        .map(|p| {
            let mut best = (f64::INFINITY, 0);
            for (m, node) in nodes.iter().enumerate() {
                let d = squared_distance(p, node);
                if d < best.0 {
                    best = (d, m);
                }
            }
            best.1
        })
        .collect();
    let mut members: Vec<Vec<(f64, usize)>> = vec![Vec::new(); nodes.len()];
    for (n, (&m, p)) in point_to_node.iter().zip(points).enumerate() {
        members[m].push((squared_distance(p, &nodes[m]), n));
    }
    let sentinel = points.len();
    let mut node_knn_indices = Vec::with_capacity(nodes.len() * point_limit);
    let mut node_knn_valid = Vec::with_capacity(nodes.len() * point_limit);
    for patch in &mut members {
        patch.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for slot in 0..point_limit {
            match patch.get(slot) {
                Some(&(_, n)) => {
                    node_knn_indices.push(n);
                    node_knn_valid.push(true);
                }
                None => {
                    node_knn_indices.push(sentinel);
                    node_knn_valid.push(false);
                }
            }
        }
    }
    Ok(NodePartition {
        point_limit,
        point_to_node,
        node_valid: members.iter().map(|m| !m.is_empty()).collect(),
        node_knn_indices,
        node_knn_valid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::Fixture;

    fn points3(values: &[f32]) -> Vec<[f32; 3]> {
        values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    #[test]
    fn point_to_node_partition_matches_official_fixture_exactly() {
        let Some(fx) = Fixture::open_or_skip(
            "matching_point_to_node",
            "point_to_node_partition_matches_official_fixture_exactly",
        ) else {
            return;
        };
        let limit = fx.config("point_limit").as_u64().unwrap() as usize;
        let partition = point_to_node_partition(
            &points3(&fx.f32_values("input.points").0),
            &points3(&fx.f32_values("input.nodes").0),
            limit,
        )
        .unwrap();
        let as_usize = |name: &str| -> Vec<usize> {
            fx.i64_values(name).0.iter().map(|&i| i as usize).collect()
        };
        assert_eq!(partition.point_to_node, as_usize("output.point_to_node"));
        assert_eq!(partition.node_valid, fx.bool_values("output.node_masks").0);
        assert_eq!(
            partition.node_knn_indices,
            as_usize("output.node_knn_indices")
        );
        assert_eq!(
            partition.node_knn_valid,
            fx.bool_values("output.node_knn_masks").0
        );
    }

    #[test]
    fn point_to_node_partition_pads_small_patches_with_the_sentinel() {
        let points = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let nodes = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [-9.0, 0.0, 0.0]];
        let partition = point_to_node_partition(&points, &nodes, 3).unwrap();
        assert_eq!(partition.point_to_node, vec![0, 0, 1]);
        assert_eq!(partition.node_valid, vec![true, true, false]);
        assert_eq!(partition.node_knn_indices, vec![0, 1, 3, 2, 3, 3, 3, 3, 3]);
        assert_eq!(
            partition.node_knn_valid,
            vec![true, true, false, true, false, false, false, false, false]
        );
        assert!(point_to_node_partition(&points, &[], 3).is_err());
    }
}
