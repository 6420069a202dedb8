//! The `lastmeter` command line.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use lastmeter::infer::ModelKind;

#[derive(Parser)]
#[command(name = "lastmeter", version, about = "Last-meter navigation: DINOv2 + OWLv2 + SAM2.1 + score decoder on burn")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one model on raw tensors: IN.safetensors (forward-argument names) -> OUT.safetensors (output-field names).
    Infer {
        /// Which model.
        model: ModelKind,
        /// Checkpoint directory (config.json + model.safetensors).
        #[arg(long)]
        checkpoint: PathBuf,
        /// Input tensors.
        #[arg(long)]
        inputs: PathBuf,
        /// Where to write the outputs (written only on success).
        #[arg(long)]
        output: PathBuf,
        /// Compute device: cpu or wgpu (also flex, ndarray).
        #[arg(long, default_value = "cpu")]
        device: String,
    },
}

fn run(cli: Cli) -> lastmeter::Result<()> {
    match cli.command {
        Command::Infer { model, checkpoint, inputs, output, device } => {
            let device = lastmeter::device::parse(&device)?;
            let outputs = lastmeter::infer::run(model, &checkpoint, &inputs, &output, &device)?;
            // A short account of what was computed; the tensors themselves are in OUT.
            println!("wrote {}", output.display());
            for (name, t) in &outputs {
                println!("  {name} {:?}: {}", t.shape, lastmeter::infer::summary(t));
            }
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // A panic is a bug, but the user still gets one line and a non-zero exit, not a backtrace.
    std::panic::set_hook(Box::new(|info| {
        eprintln!("lastmeter: internal error: {info}");
    }));
    match std::panic::catch_unwind(|| run(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            eprintln!("lastmeter: error: {e}");
            ExitCode::from(1)
        }
        Err(_) => ExitCode::from(101),
    }
}
