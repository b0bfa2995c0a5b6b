//! The SE3ET network on burn (paper §IV): the E2PN backbone over the octahedral group, the
//! equivariant transformer, superpoint and fine matching with optimal transport, and pose by LGR.
//!
//! ```text
//! config (TOML) ─▶ Se3et::init / Se3et::load (official safetensors keys)
//! ref, src ─▶ pyramid ─▶ backbone ─▶ transformer ─▶ superpoint matching ─▶ patches ─▶ OT
//!          ─▶ fine matching ─▶ LGR (or RANSAC) ─▶ ref_from_src + correspondences + timings
//! ```
//!
//! Shape legend: `N` points, `A` anchors (6), `G` group elements (24), `C` channels,
//! `K` neighbours or patch points, `H` heads.
//!
//! Backends: CPU (burn Flex) always; `vulkan` and `cuda` cargo features add burn's GPU backends
//! (never on by default). [`select_device`] picks one by name.

pub mod backbone;
mod backward;
pub mod config;
pub mod error;
pub mod host;
pub mod layers;
pub mod loss;
pub mod matching;
pub mod profile;
pub mod se3et;
pub mod supervision;
pub mod test_util;
pub mod transformer;
pub mod weights;

pub use burn;
pub use error::ModelError;

use burn::tensor::Device;

/// The device to run on by name: `"cpu"` (burn Flex), and with the matching cargo feature
/// `"cuda"` / `"cuda:N"` or `"vulkan"`.
///
/// # Errors
/// [`ModelError::Config`] for an unknown name or a backend this build lacks.
pub fn select_device(name: &str) -> Result<Device, ModelError> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        cuda if cuda == "cuda" || cuda.starts_with("cuda:") => {
            let index = cuda
                .strip_prefix("cuda:")
                .map(|i| {
                    i.parse::<usize>().map_err(|_| {
                        ModelError::Config(format!("bad CUDA device index in {cuda:?}"))
                    })
                })
                .transpose()?
                .unwrap_or(0);
            Ok(Device::cuda(index))
        }
        #[cfg(feature = "vulkan")]
        "vulkan" => Ok(Device::vulkan(burn::tensor::DeviceKind::DiscreteGpu(0))),
        other => Err(ModelError::Config(format!(
            "unknown device {other:?} (this build supports: cpu{}{})",
            if cfg!(feature = "cuda") {
                ", cuda[:N]"
            } else {
                ""
            },
            if cfg!(feature = "vulkan") {
                ", vulkan"
            } else {
                ""
            },
        ))),
    }
}

/// The device named by `$SE3ET_DEVICE`, or the CPU (burn Flex) when unset or unknown.
pub fn default_device() -> Device {
    std::env::var("SE3ET_DEVICE")
        .ok()
        .and_then(|name| select_device(&name).ok())
        .unwrap_or_else(Device::flex)
}

/// Peak resident set size of this process (Linux `VmHWM`), bytes; `None` where
/// `/proc/self/status` is unreadable or lacks it.
pub fn peak_memory_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: u64 = status
        .lines()
        .find_map(|line| line.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kib * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn select_device_accepts_cpu_and_names_unknown_backends() {
        assert!(select_device("cpu").is_ok());
        let message = select_device("tpu").unwrap_err().to_string();
        assert!(
            message.contains("tpu") && message.contains("cpu"),
            "{message}"
        );
    }
}
