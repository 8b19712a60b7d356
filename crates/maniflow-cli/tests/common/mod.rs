//! Helpers shared by the binary's integration tests: run `maniflow`, expect success or a
//! clear error.

use std::path::Path;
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
