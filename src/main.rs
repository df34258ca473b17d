//! The `cbc-transfer` command line: `check`, `run` and `verify` on job
//! documents; `serve` (the default) runs the HTTP service, `healthcheck`
//! probes it and `backup` copies its database.

use std::process::ExitCode;

use cbc_transfer::service::cli::{self as service, BackupArgs, HealthcheckArgs, ServeArgs};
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
    /// Run the HTTP service (the default).
    Serve(Box<ServeArgs>),
    /// GET /healthz; exit nonzero unless it answers 2xx.
    Healthcheck(HealthcheckArgs),
    /// Copy the live database with VACUUM INTO.
    Backup(BackupArgs),
}

/// `cbc-transfer` with no subcommand serves, configured by the environment.
#[derive(Parser)]
struct ServeDefaults {
    #[command(flatten)]
    args: ServeArgs,
}

fn exit(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("cbc-transfer: {error:#}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    match args.command {
        Some(Command::Check(a)) => cli::check(a),
        Some(Command::Run(a)) => cli::run(a),
        Some(Command::Verify(a)) => cli::verify(a),
        Some(Command::Serve(a)) => exit(service::serve(*a)),
        Some(Command::Healthcheck(a)) => exit(service::healthcheck(a)),
        Some(Command::Backup(a)) => exit(service::backup(a)),
        None => exit(service::serve(
            ServeDefaults::parse_from(["cbc-transfer"]).args,
        )),
    }
}
