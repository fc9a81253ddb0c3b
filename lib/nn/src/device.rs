//! `--device cpu|cuda|auto`.

use std::str::FromStr;

/// Which device to run on; `Auto` picks CUDA when one is present.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    Cpu,
    Cuda,
    #[default]
    Auto,
}

impl FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" | "gpu" => Ok(DeviceChoice::Cuda),
            "auto" => Ok(DeviceChoice::Auto),
            _ => Err(format!("device '{s}' is not one of cpu, cuda, auto")),
        }
    }
}

impl DeviceChoice {
    /// The tch device, or an error when CUDA was asked for and none is available.
    pub fn resolve(self) -> Result<tch::Device, String> {
        match self {
            DeviceChoice::Cpu => Ok(tch::Device::Cpu),
            DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            DeviceChoice::Cuda => {
                Err("--device cuda: no CUDA device is available (libtorch sees none)".into())
            }
            DeviceChoice::Auto => Ok(tch::Device::cuda_if_available()),
        }
    }
}
