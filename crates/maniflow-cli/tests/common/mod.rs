//! Helpers shared by the binary's integration tests: run `maniflow`, expect success or a
//! clear error, convert the reference fixtures.
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs the `maniflow` binary with `args`.
pub fn maniflow(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_maniflow"))
        .args(args)
        .output()
        .expect("run maniflow")
}

/// Runs `maniflow args`, which must succeed; its stdout and stderr.
pub fn ok(args: &[&str]) -> String {
    let out = maniflow(args);
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "maniflow {args:?} failed:\n{text}");
    text
}

/// Runs `maniflow args`, which must fail with an `error:` line; its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = maniflow(args);
    let text = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "maniflow {args:?} should fail");
    assert!(text.contains("error:"), "{text}");
    text
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The reference parity fixture `case` (a folder of `maniflow/tests/fixtures/parity`).
pub fn fixture(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../maniflow/tests/fixtures/parity")
        .join(case)
}

/// Converts the reference fixture in `fx` into a checkpoint at `out`.
pub fn convert_fixture(fx: &Path, out: &Path) {
    convert_fixture_with(fx, out, &[]);
}

/// As [`convert_fixture`], with more arguments.
pub fn convert_fixture_with(fx: &Path, out: &Path, extra: &[&str]) {
    let (sd, cfg) = (fx.join("state_dict.safetensors"), fx.join("config.toml"));
    let mut args = vec![
        "convert-reference",
        "--state-dict",
        s(&sd),
        "--config",
        s(&cfg),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    ok(&args);
}
