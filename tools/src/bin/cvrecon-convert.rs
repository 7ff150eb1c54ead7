//! `cvrecon-convert`: checkpoint → engine model file, and inspection of either.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use cvrecon_model::model::StorageDtype;
use cvrecon_tools::{convert_file, inspect, ConvertError, Disposition};

#[derive(Parser)]
#[command(name = "cvrecon-convert", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert a Lightning checkpoint, torch state dict or safetensors state dict.
    Convert {
        /// The checkpoint to read.
        input: PathBuf,
        /// The model file to write (conventionally `.cvrm`).
        #[arg(short, long)]
        output: PathBuf,
        /// Storage type of the float tensors.
        #[arg(long, default_value = "f16", value_parser = parse_dtype)]
        dtype: StorageDtype,
    },
    /// Summarise a checkpoint or a converted model file.
    Inspect {
        /// The file to inspect.
        file: PathBuf,
        /// Print the full report as JSON.
        #[arg(long)]
        json: bool,
        /// List every folded / derived / ignored entry and every stored tensor.
        #[arg(short, long)]
        verbose: bool,
    },
}

fn parse_dtype(s: &str) -> Result<StorageDtype, String> {
    s.parse()
}

fn run(cli: Cli) -> Result<(), ConvertError> {
    match cli.command {
        Command::Convert {
            input,
            output,
            dtype,
        } => {
            let conversion = convert_file(&input, &output, dtype)?;
            let config = conversion.model.config();
            let counts = conversion.by_disposition();
            let count = |d| counts.get(&d).map_or(0, Vec::len);
            emit(&format!(
                "wrote {} (D={} C={} K={}, {} tensors, {}): {} entries used, {} folded, {} derived, {} ignored\n",
                output.display(),
                config.depth_planes,
                config.cv_channels,
                config.source_views,
                conversion.model.tensors().len(),
                config.dtype,
                count(Disposition::Used),
                count(Disposition::Folded),
                count(Disposition::Derived),
                count(Disposition::Ignored),
            ))?;
        }
        Command::Inspect {
            file,
            json,
            verbose,
        } => {
            let report = inspect(&file)?;
            let text = if json {
                let mut text = serde_json::to_string_pretty(&report)
                    .map_err(|e| stdout_error(std::io::Error::other(e)))?;
                text.push('\n');
                text
            } else {
                report.to_text(verbose)
            };
            emit(&text)?;
        }
    }
    Ok(())
}

fn stdout_error(source: std::io::Error) -> ConvertError {
    ConvertError::Io {
        path: Path::new("<stdout>").to_path_buf(),
        source,
    }
}

/// Writes to stdout; a closed pipe (`| head`) is not an error.
fn emit(text: &str) -> Result<(), ConvertError> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(stdout_error(e)),
        _ => Ok(()),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cvrecon-convert: error: {e}");
            ExitCode::FAILURE
        }
    }
}
