//! Compute devices by name. The default build has the pure-Rust `flex` CPU
//! backend; `vulkan` (Burn's wgpu / Vulkan backend) and `cuda` are opt-in
//! Cargo features. Burn 0.22's CUDA backend downloads an LLVM bundle at build
//! time, so build it only on machines with internet access.

use burn::tensor::Device;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    #[error("--device {0}: this binary was built without the {0} backend (rebuild with `--features {0}`)")]
    NotBuilt(&'static str),
    #[error("--device {0}: expected cpu, vulkan or cuda")]
    Unknown(String),
}

/// The device for `name`: `cpu`, `vulkan` or `cuda`.
pub fn by_name(name: &str) -> Result<Device, DeviceError> {
    match name {
        "cpu" => Ok(Device::flex()),
        "vulkan" => vulkan(),
        "cuda" => cuda(),
        other => Err(DeviceError::Unknown(other.to_string())),
    }
}

#[cfg(feature = "vulkan")]
fn vulkan() -> Result<Device, DeviceError> {
    Ok(Device::vulkan(burn::tensor::DeviceKind::DefaultDevice))
}

#[cfg(not(feature = "vulkan"))]
fn vulkan() -> Result<Device, DeviceError> {
    Err(DeviceError::NotBuilt("vulkan"))
}

#[cfg(feature = "cuda")]
fn cuda() -> Result<Device, DeviceError> {
    Ok(Device::cuda(0usize))
}

#[cfg(not(feature = "cuda"))]
fn cuda() -> Result<Device, DeviceError> {
    Err(DeviceError::NotBuilt("cuda"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_is_always_there_and_unbuilt_backends_say_so() {
        assert!(by_name("cpu").is_ok());
        assert!(matches!(by_name("tpu"), Err(DeviceError::Unknown(_))));
        #[cfg(not(feature = "cuda"))]
        assert!(by_name("cuda")
            .unwrap_err()
            .to_string()
            .contains("--features cuda"));
    }
}
