//! Conversions between Python values (numpy arrays, paths, 4x4 guesses) and ours.

use std::path::PathBuf;

use nalgebra::{Isometry3, Matrix4};
use numpy::ndarray::Array2;
use numpy::{PyArray2, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use se3et::PointCloud;
use se3et::registration::pose_rows::matrix_rows;

use crate::errors::BindingError;
use crate::runtime::compute;

/// Copies an (N, 3) float32 or float64 array of any layout into points, naming `what` in errors.
pub(crate) fn points_from_array(array: &Bound<'_, PyAny>, what: &str) -> PyResult<Vec<[f32; 3]>> {
    let copy = |shape: &[usize], values: &mut dyn Iterator<Item = f32>| -> PyResult<_> {
        if shape.len() != 2 || shape[1] != 3 {
            return Err(BindingError::invalid(format!(
                "{what}: expected an (N, 3) array of points, got shape {shape:?}"
            )));
        }
        let flat: Vec<f32> = values.collect();
        Ok(flat
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect::<Vec<_>>())
    };
    let points = if let Ok(a) = array.extract::<PyReadonlyArrayDyn<'_, f32>>() {
        copy(a.shape(), &mut a.as_array().iter().copied())?
    } else if let Ok(a) = array.extract::<PyReadonlyArrayDyn<'_, f64>>() {
        copy(a.shape(), &mut a.as_array().iter().map(|&v| v as f32))?
    } else {
        let dtype = array
            .getattr("dtype")
            .and_then(|d| d.str().map(|s| s.to_string()))
            .unwrap_or_else(|_| "not an array".into());
        return Err(BindingError::invalid(format!(
            "{what}: expected a float32 or float64 array, got dtype {dtype}"
        )));
    };
    if points.is_empty() {
        return Err(BindingError::invalid(format!("{what}: the cloud is empty")));
    }
    if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(BindingError::invalid(format!(
            "{what}: point {index} has a non-finite coordinate {:?}",
            points[index]
        )));
    }
    Ok(points)
}

/// A cloud given as an array or a path (`str` or `os.PathLike`).
pub(crate) fn cloud_from(
    py: Python<'_>,
    obj: &Bound<'_, PyAny>,
    what: &str,
) -> PyResult<PointCloud> {
    if let Ok(path) = obj.extract::<PathBuf>() {
        return compute(py, move || {
            se3et::read_cloud(&path).map_err(anyhow::Error::from)
        });
    }
    Ok(PointCloud::from_points(points_from_array(obj, what)?))
}

pub(crate) fn points_to_array<'py>(
    py: Python<'py>,
    points: &[[f32; 3]],
) -> Bound<'py, PyArray2<f32>> {
    rows_to_array(py, points.iter().flatten().copied().collect(), 3)
}

/// Row-major `values` as a `(len / width, width)` array (an empty one if they do not fill
/// whole rows).
pub(crate) fn rows_to_array<'py, T: numpy::Element + Default>(
    py: Python<'py>,
    values: Vec<T>,
    width: usize,
) -> Bound<'py, PyArray2<T>> {
    let rows = values.len() / width.max(1);
    let array = Array2::from_shape_vec((rows, width), values)
        .unwrap_or_else(|_| Array2::default((0, width)));
    PyArray2::from_owned_array(py, array)
}

pub(crate) fn matrix_to_array<'py>(
    py: Python<'py>,
    t: &Isometry3<f64>,
) -> Bound<'py, PyArray2<f64>> {
    let rows = matrix_rows(t);
    let array = Array2::from_shape_fn((4, 4), |(i, j)| rows[i][j]);
    PyArray2::from_owned_array(py, array)
}

/// A 4x4 `ref_from_src` given as `what` (`init`, `gt`: any numeric array-like), checked to be
/// a rigid transform.
pub(crate) fn transform_from(
    value: Option<&Bound<'_, PyAny>>,
    what: &str,
) -> PyResult<Option<Isometry3<f64>>> {
    let Some(value) = value else {
        return Ok(None);
    };
    let rows: Vec<Vec<f64>> = value.extract().map_err(|e| {
        BindingError::invalid(format!("{what} must be a 4x4 array of numbers: {e}"))
    })?;
    if rows.len() != 4 || rows.iter().any(|r| r.len() != 4) {
        return Err(BindingError::invalid(format!(
            "{what} must be a 4x4 matrix, got {} rows of lengths {:?}",
            rows.len(),
            rows.iter().map(Vec::len).collect::<Vec<_>>()
        )));
    }
    let m = Matrix4::from_fn(|i, j| rows[i][j]);
    se3et::geometry::se3::isometry_from_matrix(&m)
        .map(Some)
        .map_err(|e| BindingError::invalid(format!("{what} is not a rigid transform: {e}")))
}
