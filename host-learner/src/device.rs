//! Which libtorch device the learner runs on.

use std::fmt;
use std::str::FromStr;

/// The compute device requested on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CPU (the default; every machine has one).
    #[default]
    Cpu,
    /// The first CUDA device; an error where none exists.
    Cuda,
}

impl DeviceChoice {
    /// The `tch` device, or an error naming what is missing.
    pub fn resolve(self) -> anyhow::Result<tch::Device> {
        match self {
            Self::Cpu => Ok(tch::Device::Cpu),
            Self::Cuda if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            Self::Cuda => anyhow::bail!(
                "--device cuda was asked for, but libtorch sees no CUDA device on this machine"
            ),
        }
    }
}

impl FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda),
            other => Err(format!(
                "unknown device `{other}` (expected `cpu` or `cuda`)"
            )),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
        })
    }
}

/// One line describing the libtorch the learner is linked against.
pub fn libtorch_summary() -> String {
    format!(
        "libtorch threads {}, CUDA available: {}",
        tch::get_num_threads(),
        tch::Cuda::is_available()
    )
}
