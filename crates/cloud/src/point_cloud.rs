//! The point cloud type shared by every crate.

/// A point cloud: xyz coordinates (metres, f32) with optional per-point attributes.
///
/// Every optional attribute, when present, has exactly one entry per point.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Point coordinates.
    pub points: Vec<[f32; 3]>,
    /// Unit normals, one per point.
    pub normals: Option<Vec<[f32; 3]>>,
    /// RGB colours, one per point.
    pub colors: Option<Vec<[u8; 3]>>,
    /// Scalar intensity (e.g. LiDAR reflectance), one per point.
    pub intensity: Option<Vec<f32>>,
}

impl PointCloud {
    /// A cloud with coordinates only.
    pub fn from_points(points: Vec<[f32; 3]>) -> Self {
        Self {
            points,
            ..Self::default()
        }
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Index of the first point with a NaN or infinite coordinate, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        self.points
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
    }

    /// The axis-aligned bounds `(min, max)` per axis, or `None` for an empty cloud.
    ///
    /// NaN coordinates are skipped (`f32::min`/`max` ignore them).
    pub fn bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        let first = *self.points.first()?;
        Some(self.points.iter().fold((first, first), |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
            )
        }))
    }

    /// The sub-cloud at `indices` (in that order), attributes included.
    ///
    /// # Panics
    /// If an index is out of bounds.
    pub fn select(&self, indices: &[usize]) -> Self {
        fn pick<T: Copy>(v: &[T], indices: &[usize]) -> Vec<T> {
            indices.iter().map(|&i| v[i]).collect()
        }
        Self {
            points: pick(&self.points, indices),
            normals: self.normals.as_deref().map(|v| pick(v, indices)),
            colors: self.colors.as_deref().map(|v| pick(v, indices)),
            intensity: self.intensity.as_deref().map(|v| pick(v, indices)),
        }
    }
}
