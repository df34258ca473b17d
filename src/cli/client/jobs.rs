//! Jobs on a running service: `submit`, `status`, `list`, `cancel`, and
//! `check --remote` (`POST /v1/checks`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use reqwest::Method;
use serde_json::Value;

use super::{
    ClientArgs, ClientError, INTERNAL, INVALID, NOT_CERTIFIED, Request, UNDER_ASSUMPTIONS, execute,
    print, segment,
};

/// How often `submit --wait` asks for news.
const POLL: Duration = Duration::from_millis(500);

#[derive(clap::Args)]
pub struct SubmitArgs {
    /// The job document (JSON).
    pub job: PathBuf,
    /// Wait until the job ends; exit 0 certified, 2 failed, 3 not certified,
    /// 5 certified only under assumptions.
    #[arg(long)]
    pub wait: bool,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct StatusArgs {
    /// The job's id (from `submit`).
    pub id: String,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct ListArgs {
    /// What to list.
    #[arg(value_parser = ["jobs", "controllers", "deployments"], default_value = "jobs")]
    pub what: String,
    /// Only jobs in this status, or controllers with this verdict (as the API spells them).
    #[arg(long)]
    pub status: Option<String>,
    /// At most this many, newest first (the service's default page otherwise).
    #[arg(long)]
    pub limit: Option<u32>,
    /// The page after the one whose `next_cursor` this is.
    #[arg(long)]
    pub cursor: Option<String>,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct CancelArgs {
    /// The job's id.
    pub id: String,
    #[command(flatten)]
    pub client: ClientArgs,
}

/// `run`'s exit code for a job in this state; `None` while it has not ended.
pub(super) fn job_exit_code(job: &Value) -> Option<u8> {
    match job["status"].as_str()? {
        "queued" | "running" => None,
        "certified" => Some(0),
        "not_certified" => Some(NOT_CERTIFIED),
        "certified_under_assumptions" => Some(UNDER_ASSUMPTIONS),
        // What `run` reports as an invalid job: the job or its source
        // certificate is at fault, not the service.
        "failed" if is_invalid_job(job) => Some(INVALID),
        _ => Some(INTERNAL),
    }
}

fn is_invalid_job(job: &Value) -> bool {
    let error = job["error"].as_str().unwrap_or("");
    job["problems"].as_array().is_some_and(|p| !p.is_empty())
        || error.starts_with("source certificate does not hold")
        || error.starts_with("invalid job")
}

fn summary(job: &Value) -> String {
    let mut line = format!(
        "{}  {}",
        job["id"].as_str().unwrap_or("?"),
        job["status"].as_str().unwrap_or("?")
    );
    let progress = &job["progress"];
    if let Some(phase) = progress["phase"].as_str() {
        line += &format!(
            "  {phase} it {}/{}",
            progress["iteration"], progress["max_iterations"]
        );
    }
    if let Some(bound) = progress["bound"].as_f64() {
        line += &format!(
            "  bound {bound:.3e} eta {:.3e}",
            progress["eta"].as_f64().unwrap_or(0.0)
        );
    }
    let simulator = &progress["simulator"];
    if let Some(states) = simulator["states"].as_u64() {
        line += &format!(
            "  simulated {states} states ({} reused) in {} calls",
            simulator["reused"].as_u64().unwrap_or(0),
            simulator["calls"].as_u64().unwrap_or(0)
        );
    }
    if let Some(controller) = job["controller_id"].as_str() {
        line += &format!("  controller {controller}");
    }
    if let Some(error) = job["error"].as_str() {
        line += &format!("\n  error: {error}");
    }
    line
}

pub(super) fn read_document(path: &Path) -> Result<Value, ClientError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ClientError::Input(format!("{}: {e}", path.display())))?;
    serde_json::from_str(&text)
        .map_err(|e| ClientError::Input(format!("{}: not valid JSON: {e}", path.display())))
}

pub fn submit(args: SubmitArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let document = read_document(&args.job)?;
        let client = super::Client::new(&args.client);
        let body = Request {
            body: Some(&document),
            ..Request::default()
        };
        let accepted = client.call(Method::POST, "/v1/jobs", body).await?;
        let id = accepted["id"].as_str().unwrap_or_default().to_string();
        if !args.wait {
            print(json, &accepted, |_| id.clone());
            return Ok(0);
        }
        let mut last = String::new();
        loop {
            let job = client.get(&format!("/v1/jobs/{}", segment(&id)?)).await?;
            let line = summary(&job);
            if let Some(code) = job_exit_code(&job) {
                print(json, &job, |_| line);
                return Ok(code);
            }
            // Progress on stderr, so stdout holds only the outcome.
            if line != last {
                eprintln!("{line}");
                last = line;
            }
            tokio::time::sleep(POLL).await;
        }
    })
}

pub fn status(args: StatusArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let job = client
            .get(&format!("/v1/jobs/{}", segment(&args.id)?))
            .await?;
        print(json, &job, summary);
        Ok(job_exit_code(&job).unwrap_or(0))
    })
}

/// One line per item, and the cursor of the next page if there is one.
fn list_summary(what: &str, page: &Value) -> String {
    let mut lines: Vec<String> = page["items"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|item| match what {
            "jobs" => format!(
                "{}  {}  {}  {}",
                item["id"].as_str().unwrap_or("?"),
                item["status"].as_str().unwrap_or("?"),
                item["created_at"].as_str().unwrap_or("?"),
                item["name"].as_str().unwrap_or("")
            ),
            "controllers" => format!(
                "{}  {}  job {}  {}",
                item["id"].as_str().unwrap_or("?"),
                item["verdict"].as_str().unwrap_or("?"),
                item["job_id"].as_str().unwrap_or("?"),
                item["created_at"].as_str().unwrap_or("?")
            ),
            _ => format!(
                "{}  {}  revision {}",
                item["name"].as_str().unwrap_or("?"),
                item["controller_id"].as_str().unwrap_or("?"),
                item["revision"]
            ),
        })
        .collect();
    if let Some(cursor) = page["next_cursor"].as_str() {
        lines.push(format!("more: --cursor {cursor}"));
    }
    lines.join("\n")
}

pub fn list(args: ListArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let mut query = Vec::new();
        if let Some(status) = args.status {
            let key = if args.what == "controllers" {
                "verdict"
            } else {
                "status"
            };
            query.push((key, status));
        }
        if let Some(limit) = args.limit {
            query.push(("limit", limit.to_string()));
        }
        if let Some(cursor) = args.cursor {
            query.push(("cursor", cursor));
        }
        let path = format!("/v1/{}", args.what);
        let extra = Request {
            query: &query,
            ..Request::default()
        };
        let page = client.call(Method::GET, &path, extra).await?;
        print(json, &page, |p| list_summary(&args.what, p));
        Ok(0)
    })
}

pub fn cancel(args: CancelArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let path = format!("/v1/jobs/{}/cancel", segment(&args.id)?);
        let job = client.call(Method::POST, &path, Request::default()).await?;
        print(json, &job, summary);
        Ok(0)
    })
}

/// What `check` prints locally, from the service's report (a 200 means
/// the source certificate holds; anything else is a 422).
fn check_summary(report: &Value) -> String {
    let d = &report["dimensions"];
    let c = &report["cells"];
    let mut lines = vec![
        format!("job          {}", report["name"].as_str().unwrap_or("?")),
        format!(
            "sha256       {}",
            report["job_sha256"].as_str().unwrap_or("?")
        ),
        format!(
            "dimensions   state {}, source input {}, target input {}",
            d["state"], d["source_input"], d["target_input"]
        ),
        format!(
            "cells        {} at eps {}, {} relevant; source check {} at eps {}",
            c["total"], c["eps"], c["relevant"], c["source_check_cells"], c["source_check_eps"]
        ),
        "constants (inf-norm):".to_string(),
    ];
    for (name, constant) in report["constants"].as_object().into_iter().flatten() {
        lines.push(format!(
            "  {name:<14} {}  ({})",
            constant["value"],
            constant["provenance"].as_str().unwrap_or("?")
        ));
    }
    for assumption in report["assumptions"].as_array().into_iter().flatten() {
        lines.push(format!(
            "ASSUMPTION   {} = {} (declared at {})",
            assumption["constant"].as_str().unwrap_or("?"),
            assumption["value"],
            assumption["path"].as_str().unwrap_or("?")
        ));
    }
    for warning in report["warnings"].as_array().into_iter().flatten() {
        lines.push(format!("warning      {}", warning.as_str().unwrap_or("?")));
    }
    lines.push(format!(
        "the source certificate holds (checked in {:.2} s by the service)",
        report["elapsed_s"].as_f64().unwrap_or(f64::NAN)
    ));
    lines.join("\n")
}

/// `check --remote`: the service's `POST /v1/checks`; 0 when the source
/// certificate holds, 2 with every located problem otherwise.
pub fn check(job: &Path, client: &ClientArgs) -> ExitCode {
    let json = client.json;
    execute(json, async move {
        let document = read_document(job)?;
        let client = super::Client::new(client);
        let body = Request {
            body: Some(&document),
            ..Request::default()
        };
        let report = client.call(Method::POST, "/v1/checks", body).await?;
        print(json, &report, check_summary);
        Ok(0)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn jobs_end_with_runs_exit_codes() {
        let code = |job: Value| job_exit_code(&job);
        assert_eq!(code(json!({"status": "queued"})), None);
        assert_eq!(code(json!({"status": "running"})), None);
        assert_eq!(code(json!({"status": "certified"})), Some(0));
        assert_eq!(code(json!({"status": "not_certified"})), Some(3));
        assert_eq!(
            code(json!({"status": "certified_under_assumptions"})),
            Some(5)
        );
        assert_eq!(
            code(json!({"status": "failed", "error": "source certificate does not hold: (1)"})),
            Some(2)
        );
        assert_eq!(
            code(json!({"status": "failed", "problems": [{"path": "/eps", "message": "x"}]})),
            Some(2)
        );
        assert_eq!(
            code(json!({"status": "failed", "error": "giving up after 3 attempts"})),
            Some(1)
        );
        assert_eq!(code(json!({"status": "cancelled"})), Some(1));
    }
}
