//! Subcommands that talk to a running service: `submit`, `status`, `deploy`,
//! `control`. They exit with `run`'s codes, so a script can treat a remote
//! job like a local one: 0 certified (or done), 1 internal error or an
//! unreachable server, 2 an invalid job or request (or a job that failed
//! its source check), 3 not certified (or not deployable for that reason),
//! 5 certified only under assumptions.

use std::process::ExitCode;
use std::time::Duration;

use reqwest::{Method, StatusCode};
use serde_json::{Value, json};

const INTERNAL: u8 = 1;
const INVALID: u8 = 2;
const NOT_CERTIFIED: u8 = 3;
const UNDER_ASSUMPTIONS: u8 = 5;

/// How often `submit --wait` asks for news.
const POLL: Duration = Duration::from_millis(500);

#[derive(clap::Args)]
pub struct ClientArgs {
    /// The service's base URL (plain HTTP). The token, if the service needs
    /// one, is read from CBC_TRANSFER_API_TOKEN (never from the command line,
    /// where other users could see it).
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// Print the service's JSON answer on stdout instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args)]
pub struct SubmitArgs {
    /// The job document (JSON).
    pub job: std::path::PathBuf,
    /// Wait until the job ends; exit 0 certified, 2 failed, 3 not certified.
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
pub struct DeployArgs {
    /// The deployment's name (1–64 characters of A–Z a–z 0–9 - _ .).
    pub name: String,
    /// The id of a certified controller.
    pub controller: String,
    /// Deploy a controller that is certified only under assumptions
    /// (declared constants); without this the service refuses it.
    #[arg(long)]
    pub accept_assumptions: bool,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct ControlArgs {
    /// The deployment's name.
    pub name: String,
    /// The state, comma-separated (`--x 0.1,-0.2`).
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        required = true
    )]
    pub x: Vec<f64>,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(Debug, thiserror::Error)]
enum ClientError {
    #[error("{0}")]
    Input(String),
    #[error("cannot reach {url}: {source}")]
    Unreachable {
        url: String,
        #[source]
        source: reqwest::Error,
    },
    /// The service answered with an error (a problem+json body, printed whole).
    #[error("{status}: {detail}")]
    Service {
        status: StatusCode,
        detail: String,
        body: Value,
    },
}

impl ClientError {
    fn exit_code(&self) -> u8 {
        match self {
            ClientError::Input(_) => INVALID,
            ClientError::Unreachable { .. } => INTERNAL,
            ClientError::Service { status, .. } => match *status {
                StatusCode::BAD_REQUEST | StatusCode::UNPROCESSABLE_ENTITY => INVALID,
                // Not certified, or certified only under assumptions that
                // were not accepted.
                StatusCode::CONFLICT => NOT_CERTIFIED,
                _ => INTERNAL,
            },
        }
    }
}

struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
}

impl Client {
    fn new(args: &ClientArgs) -> Client {
        Client {
            http: reqwest::Client::new(),
            base: args.server.trim_end_matches('/').to_string(),
            token: std::env::var("CBC_TRANSFER_API_TOKEN")
                .ok()
                .filter(|t| !t.is_empty()),
        }
    }

    async fn call(
        &self,
        method: Method,
        path: &str,
        body: Option<&Value>,
    ) -> Result<Value, ClientError> {
        let url = format!("{}{path}", self.base);
        let mut request = self.http.request(method, &url);
        if let Some(token) = &self.token {
            request = request.bearer_auth(token);
        }
        if let Some(body) = body {
            request = request.json(body);
        }
        let unreachable = |source| ClientError::Unreachable {
            url: url.clone(),
            source,
        };
        let response = request.send().await.map_err(unreachable)?;
        let status = response.status();
        let text = response.text().await.map_err(unreachable)?;
        let body: Value = serde_json::from_str(&text).unwrap_or(Value::String(text));
        if status.is_success() {
            Ok(body)
        } else {
            let detail = body["detail"]
                .as_str()
                .map(str::to_owned)
                .unwrap_or_else(|| body.to_string());
            Err(ClientError::Service {
                status,
                detail,
                body,
            })
        }
    }
}

/// Run one client command on a small runtime and turn its outcome into an
/// exit code; errors go to stderr (with every located problem of a 422).
fn execute<F>(json: bool, command: F) -> ExitCode
where
    F: std::future::Future<Output = Result<u8, ClientError>>,
{
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: starting the async runtime: {e}");
            return ExitCode::from(INTERNAL);
        }
    };
    match runtime.block_on(command) {
        Ok(code) => ExitCode::from(code),
        Err(error) => {
            if let ClientError::Service { body, .. } = &error
                && json
            {
                println!("{body}");
            }
            eprintln!("error: {error}");
            if let ClientError::Service { body, .. } = &error {
                for p in body["problems"].as_array().into_iter().flatten() {
                    eprintln!(
                        "  {}: {}",
                        p["path"].as_str().unwrap_or(""),
                        p["message"].as_str().unwrap_or("")
                    );
                }
            }
            ExitCode::from(error.exit_code())
        }
    }
}

/// `run`'s exit code for a job in this state; `None` while it has not ended.
fn job_exit_code(job: &Value) -> Option<u8> {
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
    if let Some(controller) = job["controller_id"].as_str() {
        line += &format!("  controller {controller}");
    }
    if let Some(error) = job["error"].as_str() {
        line += &format!("\n  error: {error}");
    }
    line
}

pub fn submit(args: SubmitArgs) -> ExitCode {
    let json_out = args.client.json;
    execute(json_out, async move {
        let text = std::fs::read_to_string(&args.job)
            .map_err(|e| ClientError::Input(format!("{}: {e}", args.job.display())))?;
        let document: Value = serde_json::from_str(&text).map_err(|e| {
            ClientError::Input(format!("{}: not valid JSON: {e}", args.job.display()))
        })?;
        let client = Client::new(&args.client);
        let accepted = client
            .call(Method::POST, "/v1/jobs", Some(&document))
            .await?;
        let id = accepted["id"].as_str().unwrap_or_default().to_string();
        if !args.wait {
            if json_out {
                println!("{accepted}");
            } else {
                println!("{id}");
            }
            return Ok(0);
        }
        let mut last = String::new();
        loop {
            let job = client
                .call(Method::GET, &format!("/v1/jobs/{id}"), None)
                .await?;
            let line = summary(&job);
            if let Some(code) = job_exit_code(&job) {
                if json_out {
                    println!("{job}");
                } else {
                    println!("{line}");
                }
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
    let json_out = args.client.json;
    execute(json_out, async move {
        let client = Client::new(&args.client);
        let job = client
            .call(Method::GET, &format!("/v1/jobs/{}", args.id), None)
            .await?;
        if json_out {
            println!("{job}");
        } else {
            println!("{}", summary(&job));
        }
        Ok(job_exit_code(&job).unwrap_or(0))
    })
}

pub fn deploy(args: DeployArgs) -> ExitCode {
    let json_out = args.client.json;
    execute(json_out, async move {
        let client = Client::new(&args.client);
        let body = json!({
            "controller_id": args.controller,
            "accept_assumptions": args.accept_assumptions,
        });
        let deployment = client
            .call(
                Method::PUT,
                &format!("/v1/deployments/{}", args.name),
                Some(&body),
            )
            .await
            .map_err(|e| match e {
                // The named controller does not exist: the request is at fault.
                ClientError::Service { status, detail, .. } if status == StatusCode::NOT_FOUND => {
                    ClientError::Input(detail)
                }
                other => other,
            })?;
        if json_out {
            println!("{deployment}");
        } else {
            println!(
                "{} -> {} (revision {})",
                deployment["name"].as_str().unwrap_or("?"),
                deployment["controller_id"].as_str().unwrap_or("?"),
                deployment["revision"]
            );
        }
        Ok(0)
    })
}

pub fn control(args: ControlArgs) -> ExitCode {
    let json_out = args.client.json;
    execute(json_out, async move {
        let client = Client::new(&args.client);
        let answer = client
            .call(
                Method::POST,
                &format!("/v1/deployments/{}/control", args.name),
                Some(&json!({ "x": args.x })),
            )
            .await?;
        if json_out {
            println!("{answer}");
        } else {
            // Shortest round-trip text: the exact f64s the service computed.
            let u: Vec<String> = answer["u"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|v| v.to_string())
                .collect();
            println!("{}", u.join(","));
        }
        Ok(0)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
