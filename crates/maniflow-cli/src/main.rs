//! `maniflow`: train, evaluate and serve ManiFlow policies from one binary.
//!
//! The binary is thin glue: arguments are parsed and validated here, the work is done by the
//! `maniflow` library. Errors are printed once with their chain and a `hint:` line.

#[cfg(feature = "mimalloc")]
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod cmd;
mod device;
mod envs;
mod metaworld;
mod python;
mod record;

use clap::{Parser, Subcommand};

/// ManiFlow: consistency flow training of a DiT-X manipulation policy.
#[derive(Parser, Debug)]
#[command(name = "maniflow", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Record demos in the built-in sim, train ManiFlow and a regression baseline on them,
    /// evaluate both closed-loop and print a table (the main job).
    Quickstart(cmd::quickstart::Args),
    /// Train a policy on a zarr replay buffer.
    Train(cmd::train::Args),
    /// Run a checkpoint's EMA policy on observations from a safetensors file.
    Predict(cmd::predict::Args),
    /// Dataset tools.
    #[command(subcommand)]
    Data(cmd::data::Command),
    /// Expert demonstrations from `sim:<task>` or `metaworld:<task>` as a zarr replay buffer.
    Demos(cmd::demos::Args),
    /// Closed-loop evaluation of a checkpoint in one or more environments (JSON report).
    Eval(cmd::eval::Args),
    /// Serve a checkpoint over the openpi WebSocket protocol.
    Serve(cmd::serve::Args),
    /// Build a checkpoint from the authors' PyTorch state_dict.
    ConvertReference(cmd::convert::Args),
    /// Time one training step and batch-1 inference, with memory and the bandwidth bound.
    Bench(cmd::bench::Args),
    /// Encode one text with a frozen text encoder (token and sentence embeddings).
    TextEncode(cmd::text::EncodeArgs),
    /// Text encoder tools.
    #[command(subcommand)]
    TextEncoder(cmd::text::Command),
    /// PNG charts: bar charts with intervals from JSON, the training plot from metrics.
    #[command(subcommand)]
    Plot(cmd::plot::Command),
}

/// Keeps glibc's allocator from returning the training step's large buffers to the system after
/// every step (and faulting them back in at the next): buffers up to 256 MiB come from the heap,
/// which grows in 256 MiB steps and is trimmed only past 1 GiB free. Measured on the `small`
/// training step: 15% faster, peak RSS +5% (docs/notes/speed.md); mimalloc, when built in,
/// does its own.
#[cfg(all(target_os = "linux", target_env = "gnu", not(feature = "mimalloc")))]
fn tune_allocator() {
    for (param, value) in [
        (libc::M_MMAP_THRESHOLD, 256 << 20),
        (libc::M_TOP_PAD, 256 << 20),
        (libc::M_TRIM_THRESHOLD, 1 << 30),
    ] {
        // SAFETY: mallopt only sets allocator parameters; it is called before any other thread
        // exists. A refused value leaves glibc's default in place, which is only slower.
        unsafe {
            libc::mallopt(param, value);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu", not(feature = "mimalloc"))))]
fn tune_allocator() {}

fn main() {
    tune_allocator();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Quickstart(a) => cmd::quickstart::run(a),
        Command::Train(a) => cmd::train::run(a),
        Command::Predict(a) => cmd::predict::run(a),
        Command::Data(c) => cmd::data::run(c),
        Command::Demos(a) => cmd::demos::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Serve(a) => cmd::serve::run(a),
        Command::ConvertReference(a) => cmd::convert::run(a),
        Command::TextEncode(a) => cmd::text::encode(a),
        Command::TextEncoder(c) => cmd::text::run(c),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Plot(c) => cmd::plot::run(c),
    };
    if let Err(err) = result {
        eprintln!("error: {err}");
        for cause in err.chain().skip(1) {
            eprintln!("  caused by: {cause}");
        }
        if let Some(hint) = cmd::hint(&err) {
            eprintln!("hint: {hint}");
        }
        std::process::exit(1);
    }
}
