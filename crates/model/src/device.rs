//! Where the model runs: `cpu` (burn's Flex backend, always built) or `cuda` / `cuda:N` (burn's
//! CUDA backend, in a build with `--features cuda`). Every command that builds a model takes one
//! of these (`--device`, or the training config's `device`), so the same code path runs on both.

use std::fmt;
use std::str::FromStr;

use burn::prelude::Device;

/// A device named on the command line or in a config.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceSpec {
    /// burn-flex on the host's cores (the host kernels in `kernels` apply here only).
    Cpu,
    /// CUDA GPU N (`cuda` is GPU 0).
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(i)) => Ok(Self::Cuda(i)),
                _ => Err(format!("unknown device {other:?}: expected cpu, cuda or cuda:N")),
            },
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(i) => write!(f, "cuda:{i}"),
        }
    }
}

impl DeviceSpec {
    /// A comma-separated list (`cuda:0,cuda:1`), at least one device, none twice.
    pub fn parse_list(s: &str) -> Result<Vec<Self>, String> {
        let list = s.split(',').map(str::parse).collect::<Result<Vec<Self>, _>>()?;
        for (i, d) in list.iter().enumerate() {
            if list[..i].contains(d) && *d != Self::Cpu {
                return Err(format!("device {d} is listed twice in {s:?}"));
            }
        }
        Ok(list)
    }

    /// The burn device (without autodiff; `.autodiff()` it for training). A CUDA device in a
    /// build without the `cuda` feature is an error that says how to build one.
    pub fn device(self) -> Result<Device, String> {
        match self {
            Self::Cpu => Ok(Device::flex()),
            Self::Cuda(i) => cuda(i),
        }
    }
}

#[cfg(feature = "cuda")]
fn cuda(index: usize) -> Result<Device, String> {
    use cudarc::driver::result;
    // SAFETY: only tries to open the driver library by its known names (libloading).
    if !unsafe { cudarc::driver::sys::is_culib_present() } {
        return Err(format!(
            "device cuda:{index}: no CUDA driver on this machine (libcuda.so was not found; \
             it comes with the NVIDIA driver — is LD_LIBRARY_PATH set?)"
        ));
    }
    let count = result::init()
        .and_then(|_| result::device::get_count())
        .map_err(|e| format!("device cuda:{index}: the CUDA driver did not start: {e}"))?;
    if index >= count as usize {
        return Err(format!("device cuda:{index}: this machine has {count} CUDA device(s)"));
    }
    Ok(Device::cuda(index))
}

#[cfg(not(feature = "cuda"))]
fn cuda(index: usize) -> Result<Device, String> {
    Err(format!(
        "device cuda:{index}: this binary was built without CUDA; build it with \
         `scripts/setup-gpu-build.sh && cargo build --release -p pidrive --features cuda` (README, *GPU*)"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_names_and_lists() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!(" cuda:3".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(3)));
        assert!("gpu".parse::<DeviceSpec>().unwrap_err().contains("expected cpu, cuda or cuda:N"));
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
        assert_eq!(DeviceSpec::parse_list("cuda:0,cuda:1"), Ok(vec![DeviceSpec::Cuda(0), DeviceSpec::Cuda(1)]));
        // Replicas may share the one CPU device, not a GPU.
        assert_eq!(DeviceSpec::parse_list("cpu,cpu"), Ok(vec![DeviceSpec::Cpu, DeviceSpec::Cpu]));
        assert!(DeviceSpec::parse_list("cuda:1,cuda:1").unwrap_err().contains("twice"));
        assert_eq!(DeviceSpec::Cuda(2).to_string(), "cuda:2");
        assert_eq!(DeviceSpec::Cpu.device(), Ok(Device::flex()));
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_build_it() {
        let err = DeviceSpec::Cuda(0).device().unwrap_err();
        assert!(err.contains("--features cuda"), "{err}");
    }
}
