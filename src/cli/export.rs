//! `export`: a controller as C (a source and its header) or ONNX, from the
//! files `run` wrote (with the job, whose state set `X` goes into the
//! export) or from a running service (by controller id, or whatever a
//! deployment points at now).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use cbc_transfer::engine::MlpWeights;
use cbc_transfer::engine::model::spec::BoxSpec;
use cbc_transfer::export::{self, ExportError, Format, Options, Subject};
use reqwest::Method;
use serde_json::{Value, json};

use super::client::{self, ClientArgs};
use super::{INTERNAL, INVALID, MISMATCH, NOT_CERTIFIED, UNDER_ASSUMPTIONS};

#[derive(clap::Args)]
#[group(id = "from", required = true, multiple = false)]
pub struct ExportFrom {
    /// The controller's weights document (controller.json from `run`); needs
    /// --job and --certificate.
    #[arg(long, requires_all = ["job", "certificate"])]
    pub controller: Option<PathBuf>,
    /// Export from a running service: the controller with this id.
    #[arg(long)]
    pub controller_id: Option<String>,
    /// Export from a running service: the controller this deployment points at now.
    #[arg(long)]
    pub deployment: Option<String>,
}

#[derive(clap::Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub from: ExportFrom,
    /// The job document the certificate is about: its state set X goes into the export.
    #[arg(long)]
    pub job: Option<PathBuf>,
    /// The certificate (certificate.json from `run`); it must pin these weights and this job.
    #[arg(long)]
    pub certificate: Option<PathBuf>,
    /// `c`: a C99 source, bit-exact with /control, and its header; `onnx`: a
    /// double-precision ONNX model.
    #[arg(long, value_parser = ["c", "onnx"])]
    pub format: String,
    /// The entry point's name (and the prefix of its constants); the same
    /// at every redeploy unless you change it.
    #[arg(long, default_value = export::DEFAULT_SYMBOL, value_parser = symbol)]
    pub symbol: String,
    /// Where to write the file [default: <symbol>.c or <symbol>.onnx here].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Where to write the C header [default: beside --out, ending in .h].
    #[arg(long)]
    pub header: Option<PathBuf>,
    /// Export a controller that is not `certified` (the file says so in its first line).
    #[arg(long)]
    pub allow_uncertified: bool,
    #[command(flatten)]
    pub client: ClientArgs,
}

fn symbol(text: &str) -> Result<String, String> {
    if export::is_c_identifier(text) {
        Ok(text.to_string())
    } else {
        Err(ExportError::Symbol(text.to_string()).to_string())
    }
}

/// The files to write: (path, format).
fn targets(args: &ExportArgs) -> Vec<(PathBuf, Format)> {
    let format = Format::parse(&args.format).expect("clap admits only known formats");
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{}.{}", args.symbol, format.extension())));
    let mut targets = vec![(out.clone(), format)];
    if format == Format::C {
        let header = args
            .header
            .clone()
            .unwrap_or_else(|| out.with_extension("h"));
        targets.push((header, Format::Header));
    }
    targets
}

fn write(files: &[(PathBuf, Vec<u8>)], json: bool, extra: Value) -> ExitCode {
    for (path, bytes) in files {
        if let Err(e) = std::fs::write(path, bytes) {
            eprintln!("error: {}: {e}", path.display());
            return ExitCode::from(INTERNAL);
        }
    }
    if json {
        let written: Vec<Value> = files
            .iter()
            .map(|(p, b)| json!({ "path": p, "bytes": b.len() }))
            .collect();
        let mut summary = json!({ "written": written });
        if let (Some(summary), Value::Object(extra)) = (summary.as_object_mut(), extra) {
            summary.extend(extra);
        }
        println!("{summary}");
    } else {
        for (path, bytes) in files {
            println!("wrote {} ({} bytes)", path.display(), bytes.len());
        }
    }
    ExitCode::SUCCESS
}

pub fn export(args: ExportArgs) -> ExitCode {
    match &args.from.controller {
        Some(controller) => local(&args, controller),
        None => remote(&args),
    }
}

fn exit_code(error: &ExportError) -> u8 {
    match error {
        ExportError::Mismatch { .. } => MISMATCH,
        ExportError::Uncertified { verdict } if verdict == "certified_under_assumptions" => {
            UNDER_ASSUMPTIONS
        }
        ExportError::Uncertified { .. } => NOT_CERTIFIED,
        _ => INVALID,
    }
}

fn local(args: &ExportArgs, controller: &Path) -> ExitCode {
    let (job, certificate) = (
        args.job.as_deref().expect("clap requires --job"),
        args.certificate
            .as_deref()
            .expect("clap requires --certificate"),
    );
    let job = match super::load_job(job) {
        Ok(j) => j,
        Err(code) => return code,
    };
    let (weights, certificate): (MlpWeights, Value) =
        match super::load_controller(controller, certificate) {
            Ok(loaded) => loaded,
            Err(code) => return code,
        };
    if certificate["job_sha256"].as_str() != Some(job.sha256()) {
        eprintln!(
            "mismatch: the certificate is about job sha256 {}, not this job ({})",
            certificate["job_sha256"].as_str().unwrap_or("?"),
            job.sha256()
        );
        return ExitCode::from(MISMATCH);
    }
    let options = Options {
        symbol: args.symbol.clone(),
        allow_uncertified: args.allow_uncertified,
    };
    let state_set: &BoxSpec = &job.spec().state_set;
    let subject = match Subject::new(&weights, &certificate, state_set, &options) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(exit_code(&e));
        }
    };
    let files: Vec<(PathBuf, Vec<u8>)> = targets(args)
        .into_iter()
        .map(|(path, format)| (path, subject.export(format).bytes))
        .collect();
    write(
        &files,
        args.client.json,
        json!({ "controller_sha256": weights.sha256() }),
    )
}

fn remote(args: &ExportArgs) -> ExitCode {
    let client_args = ClientArgs {
        server: args.client.server.clone(),
        json: args.client.json,
    };
    let mut files = Vec::new();
    let mut controller_id = String::new();
    let code = client::execute(args.client.json, async {
        let client = client::Client::new(&client_args);
        controller_id = match (&args.from.controller_id, &args.from.deployment) {
            (Some(id), _) => id.clone(),
            (None, Some(name)) => {
                let path = format!("/v1/deployments/{}", client::segment(name)?);
                let deployment = client.get(&path).await?;
                deployment["controller_id"]
                    .as_str()
                    .unwrap_or_default()
                    .to_string()
            }
            (None, None) => unreachable!("clap requires one of the sources"),
        };
        let path = format!(
            "/v1/controllers/{}/export",
            client::segment(&controller_id)?
        );
        for (target, format) in targets(args) {
            let mut query = vec![
                ("format", format.extension().to_string()),
                ("symbol", args.symbol.clone()),
            ];
            if args.allow_uncertified {
                query.push(("allow_uncertified", "true".into()));
            }
            let extra = client::Request {
                query: &query,
                ..client::Request::default()
            };
            let response = match client.send(Method::GET, &path, extra).await {
                Ok(response) => response,
                // Not certified, and not allowed: the verdict's exit code.
                Err(client::ClientError::Service { status, detail, .. })
                    if status == reqwest::StatusCode::CONFLICT =>
                {
                    eprintln!("error: {detail}");
                    let code = if detail.contains("certified_under_assumptions") {
                        UNDER_ASSUMPTIONS
                    } else {
                        NOT_CERTIFIED
                    };
                    return Ok(code);
                }
                Err(e) => return Err(e),
            };
            let url = response.url().to_string();
            let bytes = response
                .bytes()
                .await
                .map_err(|source| client::ClientError::Unreachable { url, source })?;
            files.push((target, bytes.to_vec()));
        }
        Ok(0)
    });
    if files.is_empty() {
        return code;
    }
    write(
        &files,
        args.client.json,
        json!({ "controller_id": controller_id }),
    )
}
