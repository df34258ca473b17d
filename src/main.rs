//! Provisional entry point of the service branch (the main branch's
//! `main.rs` replaces it): dispatches the service subcommands.

use cbc_transfer::service::cli::{self, BackupArgs, HealthcheckArgs, ServeArgs};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "cbc-transfer",
    version,
    about = "Transfer certified safety controllers"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service (the default).
    Serve(ServeArgs),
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

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Some(Command::Serve(args)) => cli::serve(args),
        Some(Command::Healthcheck(args)) => cli::healthcheck(args),
        Some(Command::Backup(args)) => cli::backup(args),
        None => cli::serve(ServeDefaults::parse_from(["cbc-transfer"]).args),
    }
}
