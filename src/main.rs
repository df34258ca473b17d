//! The `cbc-transfer` command line: `check`, `run`, `verify`, `plot` and `export`
//! on job documents and controllers, `simulate` (a reference simulator); `serve` (the default) runs the HTTP
//! service, `healthcheck` probes it and `backup` copies its database;
//! `submit`, `status`, `list`, `cancel`, `check --remote`, `deploy`,
//! `undeploy`, `rollback`, `history` and `control` are its client. Usage errors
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
    /// Write the SVG figures (state set and map, trajectories, training) of a controller.
    Plot(cli::PlotArgs),
    /// Serve a job's source or target dynamics over the simulator protocol.
    Simulate(cli::SimulateArgs),
    /// Write a certified controller as C99 source and header, or an ONNX model
    /// (from files, or from a running service).
    Export(cli::export::ExportArgs),
    /// Submit a job document to a running service (and with --wait, follow it to its end).
    Submit(cli::client::jobs::SubmitArgs),
    /// Show a job on a running service.
    Status(cli::client::jobs::StatusArgs),
    /// List the jobs, controllers or deployments of a running service, newest first.
    List(cli::client::jobs::ListArgs),
    /// Cancel a queued or running job on a running service.
    Cancel(cli::client::jobs::CancelArgs),
    /// Deploy a certified controller under a name on a running service.
    Deploy(cli::client::deployments::DeployArgs),
    /// Undeploy a name on a running service (its history stays).
    Undeploy(cli::client::deployments::ChangeArgs),
    /// Point a deployment back at what its current revision replaced.
    Rollback(cli::client::deployments::ChangeArgs),
    /// A deployment's changes, newest first.
    History(cli::client::deployments::HistoryArgs),
    /// Ask a deployment of a running service for the control input at a state.
    Control(cli::client::deployments::ControlArgs),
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
        Some(Command::Plot(a)) => cli::plot(a),
        Some(Command::Simulate(a)) => cli::simulate(a),
        Some(Command::Export(a)) => cli::export::export(a),
        Some(Command::Submit(a)) => cli::client::jobs::submit(a),
        Some(Command::Status(a)) => cli::client::jobs::status(a),
        Some(Command::List(a)) => cli::client::jobs::list(a),
        Some(Command::Cancel(a)) => cli::client::jobs::cancel(a),
        Some(Command::Deploy(a)) => cli::client::deployments::deploy(a),
        Some(Command::Undeploy(a)) => cli::client::deployments::undeploy(a),
        Some(Command::Rollback(a)) => cli::client::deployments::rollback(a),
        Some(Command::History(a)) => cli::client::deployments::history(a),
        Some(Command::Control(a)) => cli::client::deployments::control(a),
        Some(Command::Serve(a)) => exit(service::serve(*a)),
        Some(Command::Healthcheck(a)) => exit(service::healthcheck(a)),
        Some(Command::Backup(a)) => exit(service::backup(a)),
        None => exit(service::serve(
            ServeDefaults::parse_from(["cbc-transfer"]).args,
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(words: &[&str]) -> Result<Args, clap::Error> {
        Args::try_parse_from(std::iter::once("cbc-transfer").chain(words.iter().copied()))
    }

    #[test]
    fn a_state_may_start_with_a_negative_coordinate() {
        for words in [
            &["control", "motor-1", "--x", "-0.01,0.02"][..],
            &["control", "motor-1", "--x=-0.01,0.02"],
            &["control", "--x", "-0.01,0.02", "motor-1"],
        ] {
            let Ok(Args {
                command: Some(Command::Control(args)),
            }) = parse(words)
            else {
                panic!("{words:?} does not parse");
            };
            assert_eq!((args.name.as_str(), args.x), ("motor-1", vec![-0.01, 0.02]));
        }
        assert!(parse(&["control", "motor-1", "--x", "-0.01,oops"]).is_err());
    }

    #[test]
    fn local_check_refuses_client_flags_without_remote() {
        assert!(parse(&["check", "job.json", "--json"]).is_err());
        assert!(parse(&["check", "job.json", "--remote", "--json"]).is_ok());
    }
}
