//! The project's Python environment for MetaWorld (created by `scripts/setup_python.sh`).

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context, Result};

/// `$MANIFLOW_PYTHON` when it is set to something (empty or blank counts as unset, as for
/// most tools' variables, never as a path).
pub fn from_env() -> Option<String> {
    std::env::var("MANIFLOW_PYTHON")
        .ok()
        .filter(|p| !p.trim().is_empty())
}

/// The Python interpreter of `.venv-metaworld`: `$MANIFLOW_PYTHON`, or the venv found in the
/// current directory or one of its parents.
pub fn interpreter() -> Result<PathBuf> {
    if let Some(p) = from_env() {
        return Ok(PathBuf::from(p));
    }
    let cwd = std::env::current_dir()?;
    if let Some(py) = cwd
        .ancestors()
        .map(|d| d.join(".venv-metaworld/bin/python"))
        .find(|p| p.is_file())
    {
        return Ok(py);
    }
    bail!("no MetaWorld Python environment found (.venv-metaworld); run scripts/setup_python.sh from the repository root, or set MANIFLOW_PYTHON")
}

/// Runs `python -m <module> <args>` in that environment, streaming its output.
pub fn run_module(module: &str, args: &[String]) -> Result<()> {
    let py = interpreter()?;
    let status = Command::new(&py)
        .arg("-m")
        .arg(module)
        .args(args)
        .status()
        .with_context(|| format!("starting {}", py.display()))?;
    if !status.success() {
        bail!("`{} -m {module}` failed ({status})", py.display());
    }
    Ok(())
}
