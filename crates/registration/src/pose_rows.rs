//! A pose as the 4 rows of its homogeneous matrix: the form of every pose in our JSON, CSV and
//! Python outputs. Its own module so that the pipeline and the verification, which both
//! serialise poses, import it from below instead of from each other.

use nalgebra::{Isometry3, Matrix4};

/// A row-major 4x4 of an isometry.
pub fn matrix_rows(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m: Matrix4<f64> = t.to_homogeneous();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// Serde for an isometry as a row-major 4x4 `[[f64; 4]; 4]`.
pub mod isometry_rows {
    use nalgebra::{Isometry3, Matrix4};
    use serde::{Deserialize, Deserializer, Serialize, Serializer, de::Error};

    /// Writes the homogeneous matrix, one array per row.
    ///
    /// # Errors
    /// Those of the serializer.
    pub fn serialize<S: Serializer>(t: &Isometry3<f64>, s: S) -> Result<S::Ok, S::Error> {
        super::matrix_rows(t).serialize(s)
    }

    /// Reads 4 rows of 4 and checks that they are a rigid transform.
    ///
    /// # Errors
    /// When the matrix is not a rigid transform (see `se3et_geometry::se3::isometry_from_matrix`).
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Isometry3<f64>, D::Error> {
        let rows = <[[f64; 4]; 4]>::deserialize(d)?;
        let m = Matrix4::from_fn(|i, j| rows[i][j]);
        se3et_geometry::se3::isometry_from_matrix(&m).map_err(D::Error::custom)
    }
}
