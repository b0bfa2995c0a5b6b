//! The fused-kernel inference path.
//!
//! Gathers, small batched products and chains of element-wise ops cost far more than their
//! arithmetic on burn's Flex CPU backend (each op is a separate pass over memory, the neighbour
//! gather of a stage-0 convolution alone is ~1 GB). For inference on Flex the hot spots therefore
//! run as fused Rust kernels over the tensors' host buffers ([`crate::backbone::host`],
//! the embedding's table lookup); GEMMs stay in burn. Everywhere else (autodiff devices, GPU
//! backends, `f64`) the same functions run as composed burn ops, which is the differentiable
//! definition; tests check that both paths agree.

use burn::tensor::{DType, Device, Tensor, TensorData};

/// Whether `tensor` takes the fused-kernel path: an `f32` tensor on the Flex device without
/// autodiff.
pub fn enabled<const D: usize>(tensor: &Tensor<D>) -> bool {
    let device = tensor.device();
    tensor.dtype() == DType::F32 && !device.is_autodiff() && device == Device::flex()
}

/// The host buffer of a tensor, to read with [`values`] ([`in_place`] edits one). No copy when
/// the buffer is not shared, unlike converting it to a `Vec`, which re-allocates to drop burn's
/// alignment.
pub(crate) fn host_data<const D: usize>(tensor: Tensor<D>) -> TensorData {
    tensor.into_data()
}

/// The `f32` values of a host buffer, row-major.
///
/// # Panics
/// If the buffer is not `f32` (callers check [`enabled`] first).
pub(crate) fn values(data: &TensorData) -> &[f32] {
    data.as_slice::<f32>()
        .expect("the fused path runs on f32 tensors")
}

/// The `f32` values of a host buffer, mutable.
///
/// # Panics
/// As [`values`].
fn values_mut(data: &mut TensorData) -> &mut [f32] {
    data.as_mut_slice::<f32>()
        .expect("the fused path runs on f32 tensors")
}

/// Runs `kernel` on the values of `tensor` in place and returns the tensor (no copy when the
/// buffer is not shared).
pub(crate) fn in_place<const D: usize>(
    tensor: Tensor<D>,
    kernel: impl FnOnce(&mut [f32]),
) -> Tensor<D> {
    let device = tensor.device();
    let mut data = host_data(tensor);
    kernel(values_mut(&mut data));
    Tensor::from_data(data, &device)
}

/// A tensor of `shape` from row-major values.
pub(crate) fn from_host<const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}
