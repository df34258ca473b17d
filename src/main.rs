//! The `cbc-transfer` command line: `check`, `run`, `verify` and `export`
//! on job documents and controllers, `simulate` (a reference simulator); `serve` (the default) runs the HTTP
//! service, `healthcheck` probes it and `backup` copies its database;
//! `submit`, `status`, `deploy` and `control` are its client. Usage errors
//! exit 64, every other code is `run`'s (see `cli`).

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
    /// Serve a job's source or target dynamics over the simulator protocol.
    Simulate(cli::SimulateArgs),
    /// Write a certified controller as C99 source or an ONNX model.
    Export(cli::ExportArgs),
    /// Submit a job document to a running service (and with --wait, follow it to its end).
    Submit(cli::client::SubmitArgs),
    /// Show a job on a running service.
    Status(cli::client::StatusArgs),
    /// Deploy a certified controller under a name on a running service.
    Deploy(cli::client::DeployArgs),
    /// Ask a deployment of a running service for the control input at a state.
    Control(cli::client::ControlArgs),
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

/// A usage error: not 2, which means an invalid job (sysexits' EX_USAGE).
const USAGE: u8 = 64;

fn main() -> ExitCode {
    let args = match Args::try_parse() {
        Ok(args) => args,
        Err(error) => {
            // --help and --version "fail" too, on stdout and successfully.
            let _ = error.print();
            return if error.use_stderr() {
                ExitCode::from(USAGE)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    match args.command {
        Some(Command::Check(a)) => cli::check(a),
        Some(Command::Run(a)) => cli::run(a),
        Some(Command::Verify(a)) => cli::verify(a),
        Some(Command::Simulate(a)) => cli::simulate(a),
        Some(Command::Export(a)) => cli::export(a),
        Some(Command::Submit(a)) => cli::client::submit(a),
        Some(Command::Status(a)) => cli::client::status(a),
        Some(Command::Deploy(a)) => cli::client::deploy(a),
        Some(Command::Control(a)) => cli::client::control(a),
        Some(Command::Serve(a)) => exit(service::serve(*a)),
        Some(Command::Healthcheck(a)) => exit(service::healthcheck(a)),
        Some(Command::Backup(a)) => exit(service::backup(a)),
        None => exit(service::serve(
            ServeDefaults::parse_from(["cbc-transfer"]).args,
        )),
    }
}
