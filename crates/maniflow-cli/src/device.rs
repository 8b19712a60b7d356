//! Device selection from the command line.

use anyhow::{bail, Result};
use burn::tensor::Device;

/// `cpu` (Burn's Flex backend) or `cuda[:N]` (needs the `cuda` feature).
pub fn parse(name: &str) -> Result<Device> {
    match name {
        "cpu" | "flex" => Ok(Device::flex()),
        #[cfg(feature = "cuda")]
        n if n == "cuda" || n.starts_with("cuda:") => {
            let idx: usize = n
                .strip_prefix("cuda:")
                .map(|s| s.parse())
                .transpose()?
                .unwrap_or(0);
            Ok(Device::cuda(idx))
        }
        n if n.starts_with("cuda") => bail!("device `{n}` needs a build with `--features cuda`"),
        other => bail!("unknown device `{other}` (expected cpu or cuda[:N])"),
    }
}
