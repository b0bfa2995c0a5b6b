//! Layers that choose their path per call: the fused inference kernel ([`crate::host`]), the
//! fused training op with its hand-written backward ([`crate::backward`]), or burn's module
//! (autodiff on other backends, `f64`, [`crate::host::composed`]). The dispatch sits above both
//! kernel modules, so that neither imports the other.

use burn::nn::Linear;
use burn::prelude::*;

use crate::host;

/// `layer(x)` over the last axis: the fused kernel, the fused training op, or `Linear::forward`.
///
/// # Shapes
/// `x`: `[..., in]` -> `[..., out]`.
pub fn linear<const D: usize>(layer: &Linear, x: Tensor<D>) -> Tensor<D> {
    if host::trainable(&x) {
        crate::backward::linear(layer, x)
    } else if host::enabled(&x) {
        host::linear_fused(layer, x)
    } else {
        layer.forward(x)
    }
}
