//! Device selection from the command line.

use burn::tensor::Device;

/// A `--device` value: `cpu` (Burn's Flex backend) or `cuda[:N]` (needs the `cuda` feature),
/// parsed when the command line is, so that a bad name stops the command before it does anything.
#[derive(Debug, Clone)]
pub struct DeviceArg {
    /// The name as given.
    pub name: String,
    /// The device it names.
    pub device: Device,
}

impl std::str::FromStr for DeviceArg {
    type Err = String;

    fn from_str(name: &str) -> Result<Self, String> {
        Ok(Self {
            name: name.to_string(),
            device: parse(name)?,
        })
    }
}

impl std::fmt::Display for DeviceArg {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name)
    }
}

fn parse(name: &str) -> Result<Device, String> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        n if n == "cuda" || n.starts_with("cuda:") => {
            let idx: usize = n
                .strip_prefix("cuda:")
                .map(|s| s.parse())
                .transpose()
                .map_err(|e| format!("bad CUDA device index in `{n}`: {e}"))?
                .unwrap_or(0);
            Ok(Device::cuda(idx))
        }
        n if n.starts_with("cuda") => {
            Err(format!("device `{n}` needs a build with `--features cuda`"))
        }
        other => Err(format!(
            "unknown device `{other}` (expected cpu or cuda[:N])"
        )),
    }
}
