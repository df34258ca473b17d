//! The `cbc-transfer` command line: `check`, `run` and `verify` on job
//! documents; `serve` (the default) runs the HTTP service.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(
    name = "cbc-transfer",
    version,
    about = "Transfer certified safety controllers to changed systems"
)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Validate a job document, derive its constants and check the source certificate.
    Check(cli::CheckArgs),
    /// Check, train and certify a job; write the controller and its certificate.
    Run(cli::RunArgs),
    /// Recompute a certificate from scratch and compare it with a stored one.
    Verify(cli::VerifyArgs),
}

fn main() -> ExitCode {
    let args = Args::parse();
    match args.command {
        Some(Command::Check(a)) => cli::check(a),
        Some(Command::Run(a)) => cli::run(a),
        Some(Command::Verify(a)) => cli::verify(a),
        None => {
            eprintln!("cbc-transfer: give a subcommand (see --help)");
            ExitCode::from(2)
        }
    }
}
