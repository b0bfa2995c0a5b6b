//! Test support: locating `../shared`, reading the golden fixtures of the official code
//! (`shared/fixtures/reference/<case>.{safetensors,json}`) into burn tensors, loading their
//! `param.<key>` entries into modules, and element-wise closeness checks.
//!
//! Public (not `#[cfg(test)]`) so that the integration tests in `tests/` can use it too; nothing in
//! the library itself depends on it. The assertion helpers panic by design.

use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, Param};
use burn::store::ModuleSnapshot;
use burn::tensor::{Device, Int, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};

use crate::ModelError;
use crate::backbone::{BackboneInput, NeighborIndices};
use crate::se3et::StackedPyramid;
use crate::weights::{LoadReport, load_module_from_bytes};

/// Uniform values in [-1, 1) from a SplitMix64 stream seeded by `seed`.
pub fn uniform_values(count: usize, seed: u64) -> Vec<f64> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
    (0..count)
        .map(|_| {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect()
}

/// Replaces every float parameter of a module with deterministic values, in the parameter's
/// dtype: matrices `U(-1, 1)/√fan_in`, vectors `1 + 0.2 U(-1, 1)` (gains and biases alike). The
/// k-th parameter visited draws from [`uniform_values`] with seed `(seed + k) · stride`.
#[derive(Debug, Clone, Copy)]
pub struct DeterministicParams {
    /// The seed, incremented before each parameter.
    pub seed: u64,
    /// The multiplier that spreads consecutive parameters' seeds apart.
    pub stride: u64,
}

impl ModuleMapper for DeterministicParams {
    fn map_float<const R: usize>(&mut self, param: Param<Tensor<R>>) -> Param<Tensor<R>> {
        let value = param.val();
        let dims = value.dims();
        self.seed += 1;
        let raw = uniform_values(dims.iter().product(), self.seed * self.stride);
        let data: Vec<f64> = if R == 1 {
            raw.iter().map(|v| 1.0 + 0.2 * v).collect()
        } else {
            let scale = 1.0 / (dims[0] as f64).sqrt();
            raw.iter().map(|v| v * scale).collect()
        };
        let data = TensorData::new(data, dims).convert_dtype(value.dtype());
        Param::from_tensor(Tensor::from_data(data, &value.device()))
    }
}

/// A tiny cloud for gradient tests: `n` points in a ball of radius 0.06, each with all points
/// as neighbours (itself first) and one sentinel column.
pub fn tiny_cloud(n: usize) -> (Vec<[f32; 3]>, NeighborIndices) {
    let points = (0..n)
        .map(|i| {
            let t = i as f32 * 2.399;
            let r = 0.02 + 0.035 * (i as f32 / n as f32);
            [r * t.cos(), r * t.sin(), 0.04 * (i as f32 * 0.7).sin()]
        })
        .collect();
    let indices = (0..n)
        .flat_map(|i| {
            std::iter::once(i)
                .chain((0..n).filter(move |&j| j != i))
                .chain([n])
        })
        .collect();
    let table = NeighborIndices {
        num_rows: n,
        num_cols: n + 1,
        indices,
        sentinel: n,
    };
    (points, table)
}

/// The `num` points of a demo cloud (`data/demo/<name>`, shipped with the repo) nearest its
/// centroid, in file order: a compact real crop.
///
/// # Panics
/// If the demo cloud cannot be read.
pub fn demo_crop(name: &str, num: usize) -> Vec<[f32; 3]> {
    let file = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../data/demo")
        .join(name);
    let points = se3et_cloud::io::read(&file).expect("demo cloud").points;
    let n = points.len() as f64;
    let c: [f64; 3] =
        std::array::from_fn(|i| points.iter().map(|p| f64::from(p[i])).sum::<f64>() / n);
    let d2 = |p: &[f32; 3]| {
        (0..3)
            .map(|i| (f64::from(p[i]) - c[i]).powi(2))
            .sum::<f64>()
    };
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| d2(&points[a]).total_cmp(&d2(&points[b])).then(a.cmp(&b)));
    order.truncate(num);
    order.sort_unstable();
    order.into_iter().map(|i| points[i]).collect()
}

/// The shared reference folder: `$SE3ET_SHARED` if set, else `<workspace root>/../shared`.
///
/// Returns `None` when the folder does not exist (a user's clone without the reference material).
pub fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("SE3ET_SHARED") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    };
    dir.is_dir().then_some(dir)
}

/// A file under the shared folder, or `None` (after printing the `SKIPPED` line for `test_name`)
/// when the shared folder or the file is absent.
pub fn shared_file_or_skip(relative: &str, test_name: &str) -> Option<PathBuf> {
    let found = shared_dir()
        .map(|dir| dir.join(relative))
        .filter(|path| path.is_file());
    if found.is_none() {
        eprintln!("SKIPPED {test_name}: ../shared not found (needs {relative})");
    }
    found
}

/// One golden fixture case: its safetensors bytes and its JSON sidecar.
pub struct Fixture {
    /// The case name, e.g. `matching_sinkhorn`.
    pub case: String,
    /// Path of the `.safetensors` file.
    pub path: PathBuf,
    bytes: Vec<u8>,
    /// The parsed sidecar (`<case>.json`).
    pub sidecar: serde_json::Value,
}

impl Fixture {
    /// Opens `fixtures/reference/<case>` under the shared folder, or returns `None` after printing
    /// `SKIPPED <test_name>: ../shared not found (needs fixtures/reference/<case>.safetensors)`.
    ///
    /// # Panics
    /// If the files exist but cannot be read or parsed (a broken fixture is a test failure).
    pub fn open_or_skip(case: &str, test_name: &str) -> Option<Self> {
        let relative = format!("fixtures/reference/{case}.safetensors");
        let path = shared_file_or_skip(&relative, test_name)?;
        Some(Self::open(&path).unwrap_or_else(|error| panic!("{error}")))
    }

    /// Opens a fixture from its `.safetensors` path (the sidecar is the `.json` beside it).
    ///
    /// # Errors
    /// [`ModelError::Io`] if a file cannot be read, [`ModelError::Safetensors`] if the tensors or
    /// the sidecar are malformed.
    pub fn open(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        SafeTensors::deserialize(&bytes).map_err(|error| ModelError::Safetensors {
            path: path.to_path_buf(),
            message: error.to_string(),
        })?;
        let sidecar_path = path.with_extension("json");
        let text = std::fs::read_to_string(&sidecar_path).map_err(|source| ModelError::Io {
            path: sidecar_path.clone(),
            source,
        })?;
        let sidecar = serde_json::from_str(&text).map_err(|error| ModelError::Safetensors {
            path: sidecar_path,
            message: format!("sidecar is not JSON: {error}"),
        })?;
        let case = path
            .file_stem()
            .map(|stem| stem.to_string_lossy().into_owned())
            .unwrap_or_default();
        Ok(Self {
            case,
            path: path.to_path_buf(),
            bytes,
            sidecar,
        })
    }

    fn view(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("validated in Fixture::open")
    }

    /// All tensor names in the file, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .view()
            .names()
            .into_iter()
            .map(str::to_string)
            .collect();
        names.sort();
        names
    }

    /// Whether the file holds a tensor called `name`.
    pub fn contains(&self, name: &str) -> bool {
        self.view().tensor(name).is_ok()
    }

    /// Shape of tensor `name`.
    ///
    /// # Panics
    /// If there is no such tensor.
    pub fn shape(&self, name: &str) -> Vec<usize> {
        self.tensor_view(name).shape().to_vec()
    }

    fn tensor_view(&self, name: &str) -> safetensors::tensor::TensorView<'_> {
        self.view()
            .tensor(name)
            .unwrap_or_else(|_| panic!("fixture {}: no tensor {name}", self.case))
    }

    /// The raw values of an `F32` tensor and its shape.
    ///
    /// # Panics
    /// If there is no such tensor or it is not `F32`.
    pub fn f32_values(&self, name: &str) -> (Vec<f32>, Vec<usize>) {
        let view = self.tensor_view(name);
        assert_eq!(
            view.dtype(),
            Dtype::F32,
            "fixture {}: {name} is not F32",
            self.case
        );
        let values = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (values, view.shape().to_vec())
    }

    /// The raw values of an `I64` tensor (official ints and 0/1 masks) and its shape.
    ///
    /// # Panics
    /// If there is no such tensor or it is not `I64`.
    pub fn i64_values(&self, name: &str) -> (Vec<i64>, Vec<usize>) {
        let view = self.tensor_view(name);
        assert_eq!(
            view.dtype(),
            Dtype::I64,
            "fixture {}: {name} is not I64",
            self.case
        );
        let values = view
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
            .collect();
        (values, view.shape().to_vec())
    }

    /// An `I64` 0/1 mask as booleans (true where the stored value is non-zero).
    ///
    /// # Panics
    /// If there is no such tensor or it is not `I64`.
    pub fn bool_values(&self, name: &str) -> (Vec<bool>, Vec<usize>) {
        let (values, shape) = self.i64_values(name);
        (values.into_iter().map(|v| v != 0).collect(), shape)
    }

    /// Tensor `name` (`F32`) as a float tensor of rank `D` on `device`.
    ///
    /// # Panics
    /// If there is no such tensor, it is not `F32` or its rank is not `D`.
    pub fn float<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D> {
        let (values, shape) = self.f32_values(name);
        assert_eq!(
            shape.len(),
            D,
            "fixture {}: {name} has rank {}",
            self.case,
            shape.len()
        );
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    /// Tensor `name` (`I64`) as an int tensor of rank `D` on `device`.
    ///
    /// # Panics
    /// If there is no such tensor, it is not `I64` or its rank is not `D`.
    pub fn int<const D: usize>(&self, name: &str, device: &Device) -> Tensor<D, Int> {
        let (values, shape) = self.i64_values(name);
        assert_eq!(
            shape.len(),
            D,
            "fixture {}: {name} has rank {}",
            self.case,
            shape.len()
        );
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    /// The suggested `(atol, rtol)` of output `name` from the sidecar's `tolerance` table.
    ///
    /// Matches the key `name` exactly, or a key that starts with `name` followed by a space (the
    /// sidecars qualify some keys, e.g. `output.log_assignment (entries where ...)`).
    ///
    /// # Panics
    /// If the sidecar has no numeric tolerance for `name`.
    pub fn tolerance(&self, name: &str) -> (f64, f64) {
        let table = self.sidecar["tolerance"]
            .as_object()
            .unwrap_or_else(|| panic!("fixture {}: sidecar has no tolerance table", self.case));
        let qualified = format!("{name} ");
        table
            .iter()
            .filter(|(key, _)| *key == name || key.starts_with(&qualified))
            .find_map(|(_, value)| Some((value["atol"].as_f64()?, value["rtol"].as_f64()?)))
            .unwrap_or_else(|| panic!("fixture {}: no numeric tolerance for {name}", self.case))
    }

    /// A value of the sidecar's `config` object.
    ///
    /// # Panics
    /// If the key is absent.
    pub fn config(&self, key: &str) -> &serde_json::Value {
        let value = &self.sidecar["config"][key];
        assert!(
            !value.is_null(),
            "fixture {}: config has no {key}",
            self.case
        );
        value
    }

    /// Loads the fixture's `param.<prefix><key>` tensors into `module`, whose parameter paths
    /// must be the official keys with `<prefix>` removed (PyTorch layout: Linear weights are
    /// transposed and norm `weight`/`bias` map to burn's `gamma`/`beta`).
    ///
    /// Use `prefix = ""` for module-level cases and e.g. `"backbone."` to take the backbone out of
    /// `se3eti2_random_weights`. Parameters of the module that the file lacks, and shape
    /// mismatches, are errors; the report lists the `param.` keys the module did not take (the
    /// frozen geometry tables, or other parts of a full-model file).
    ///
    /// # Errors
    /// [`ModelError::MissingKeys`], [`ModelError::ShapeMismatch`] or [`ModelError::Safetensors`].
    pub fn load_params<M: Module + ModuleSnapshot>(
        &self,
        module: &mut M,
        prefix: &str,
    ) -> Result<LoadReport, ModelError> {
        let full_prefix = format!("param.{prefix}");
        load_module_from_bytes(module, self.bytes.clone(), &full_prefix, &self.path)
    }
}

/// The stacked pyramid stored in `grid_subsample_and_neighbors` (official collate of the cropped
/// demo pair), as the network consumes it; the end-to-end and backbone cases take their input
/// from it.
///
/// # Panics
/// If the fixture lacks a table or the tables do not fit together.
pub fn fixture_pyramid(fx: &Fixture, device: &Device) -> StackedPyramid {
    let num_stages = (0..)
        .take_while(|i| fx.contains(&format!("output.points.{i}")))
        .count();
    let points = |i: usize| -> Vec<[f32; 3]> {
        fx.f32_values(&format!("output.points.{i}"))
            .0
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect()
    };
    let stage_points: Vec<Vec<[f32; 3]>> = (0..num_stages).map(points).collect();
    let table = |name: String, support: usize| -> NeighborIndices {
        let (values, shape) = fx.i64_values(&name);
        NeighborIndices {
            num_rows: shape[0],
            num_cols: shape[1],
            indices: values.iter().map(|&v| v as usize).collect(),
            sentinel: support,
        }
    };
    let neighbors = (0..num_stages)
        .map(|i| table(format!("output.neighbors.{i}"), stage_points[i].len()))
        .collect();
    let subsampling = (0..num_stages - 1)
        .map(|i| table(format!("output.subsampling.{i}"), stage_points[i].len()))
        .collect();
    let upsampling = (0..num_stages - 1)
        .map(|i| table(format!("output.upsampling.{i}"), stage_points[i + 1].len()))
        .collect();
    let lengths = (0..num_stages)
        .map(|i| {
            let (l, _) = fx.i64_values(&format!("output.lengths.{i}"));
            [l[0] as usize, l[1] as usize]
        })
        .collect();
    let input = BackboneInput::new(stage_points, neighbors, subsampling, upsampling, device)
        .expect("fixture pyramid fits together");
    StackedPyramid::new(input, lengths).expect("fixture lengths fit the stages")
}

/// Asserts `|actual - expected| <= atol + rtol * |expected|` element-wise, panicking with the
/// worst entry (index, both values, excess over the bound) and the number of violations.
///
/// # Panics
/// If the lengths differ, any entry violates the bound, or a value is NaN on one side only.
pub fn assert_close_slice(actual: &[f32], expected: &[f32], atol: f64, rtol: f64, what: &str) {
    assert_eq!(
        actual.len(),
        expected.len(),
        "{what}: {} values, expected {}",
        actual.len(),
        expected.len()
    );
    let mut worst: Option<(usize, f64)> = None;
    let mut num_bad = 0usize;
    for (index, (&a, &e)) in actual.iter().zip(expected).enumerate() {
        let (a, e) = (f64::from(a), f64::from(e));
        let excess = if a.is_nan() || e.is_nan() {
            if a.is_nan() && e.is_nan() {
                0.0
            } else {
                f64::INFINITY
            }
        } else {
            (a - e).abs() - (atol + rtol * e.abs())
        };
        if excess > 0.0 {
            num_bad += 1;
            if worst.is_none_or(|(_, w)| excess > w) {
                worst = Some((index, excess));
            }
        }
    }
    if let Some((index, excess)) = worst {
        panic!(
            "{what}: {num_bad} of {} entries outside atol {atol:e} + rtol {rtol:e}; worst at flat \
             index {index}: actual {} expected {} (|diff| {:e}, exceeds bound by {excess:e})",
            actual.len(),
            actual[index],
            expected[index],
            (f64::from(actual[index]) - f64::from(expected[index])).abs()
        );
    }
}

/// [`assert_close_slice`] on two float tensors of the same shape.
///
/// # Panics
/// If the shapes differ or any entry is outside the bound.
pub fn assert_close<const D: usize>(
    actual: &Tensor<D>,
    expected: &Tensor<D>,
    atol: f64,
    rtol: f64,
    what: &str,
) {
    assert_eq!(
        actual.dims(),
        expected.dims(),
        "{what}: shape {:?}, expected {:?}",
        actual.dims(),
        expected.dims()
    );
    assert_close_slice(
        &tensor_values(actual),
        &tensor_values(expected),
        atol,
        rtol,
        what,
    );
}

/// The values of a float tensor, row-major, as `f32`.
pub fn tensor_values<const D: usize>(tensor: &Tensor<D>) -> Vec<f32> {
    tensor
        .to_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("converted to f32")
}

/// The values of an int tensor, row-major, as `i64`.
pub fn int_values<const D: usize>(tensor: &Tensor<D, Int>) -> Vec<i64> {
    tensor
        .to_data()
        .convert::<i64>()
        .try_into_vec::<i64>()
        .expect("converted to i64")
}
