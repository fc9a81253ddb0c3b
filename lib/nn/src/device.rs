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

/// Whether this CPU multiplies bfloat16 in hardware (AVX-512 BF16, which every AMX CPU also has,
/// or Arm's BF16 extension). Without such units libtorch emulates bfloat16 products in float32
/// arithmetic, one dot product at a time, and a bfloat16 pass runs many times slower than a
/// float32 one (17× for `refine --bf16` ranking on an AVX2-only host).
pub fn cpu_has_bf16_units() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("bf16")
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Whether a bfloat16 network on `device` runs emulated: on the CPU, without bfloat16 units.
pub fn bf16_is_emulated(device: tch::Device) -> bool {
    device == tch::Device::Cpu && !cpu_has_bf16_units()
}

/// The note `predict --bf16` and `refine --bf16` print where [`bf16_is_emulated`].
pub const NO_BF16_UNITS: &str = "this CPU has no bfloat16 units (AVX-512 BF16, AMX); libtorch emulates bfloat16 and runs many times slower than float32: leave out --bf16 here";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bf16_check_agrees_with_the_cpu_flags_linux_reports() {
        let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
            return;
        };
        let Some(flags) = info
            .lines()
            .find(|l| l.starts_with("flags") || l.starts_with("Features"))
        else {
            return;
        };
        let has = flags
            .split_whitespace()
            .any(|f| f == "avx512_bf16" || f == "bf16");
        assert_eq!(cpu_has_bf16_units(), has, "{flags}");
    }
}
