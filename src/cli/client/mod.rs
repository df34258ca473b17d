//! Subcommands that talk to a running service: jobs ([`jobs`]: `submit`,
//! `status`, `list`, `cancel`, remote `check`), deployments ([`deployments`]:
//! `deploy`, `undeploy`, `rollback`, `history`, `control`). They exit with `run`'s codes, so a script can treat
//! a remote job like a local one: 0 certified (or done), 1 internal error, an
//! unreachable server or a refused token, 2 an invalid job or request (or a
//! job that failed its source check), 3 not certified (or not deployable for
//! that reason), 5 certified only under assumptions. `--json` prints the
//! service's JSON answer (or its problem document) on stdout.

pub mod deployments;
pub mod jobs;

use std::process::ExitCode;

use reqwest::{Method, StatusCode};
use serde_json::Value;

const INTERNAL: u8 = 1;
const INVALID: u8 = 2;
const NOT_CERTIFIED: u8 = 3;
const UNDER_ASSUMPTIONS: u8 = 5;

#[derive(clap::Args)]
pub struct ClientArgs {
    /// The service's base URL (plain HTTP). The token, if the service needs
    /// one, is read from CBC_TRANSFER_API_TOKEN (never from the command line,
    /// where other users could see it).
    #[arg(
        long,
        env = "CBC_TRANSFER_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    pub server: String,
    /// Print the service's JSON answer on stdout instead of a summary.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, thiserror::Error)]
pub(super) enum ClientError {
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
    /// The request was at fault (4xx) but for the token: 2; a refused token,
    /// a server error or no answer: 1. A deployment refused because of its
    /// controller's verdict is mapped by `deploy` itself.
    fn exit_code(&self) -> u8 {
        match self {
            ClientError::Input(_) => INVALID,
            ClientError::Unreachable { .. } => INTERNAL,
            ClientError::Service { status, .. } => match *status {
                StatusCode::UNAUTHORIZED | StatusCode::FORBIDDEN => INTERNAL,
                s if s.is_client_error() => INVALID,
                _ => INTERNAL,
            },
        }
    }
}

/// What a request may carry besides its method and path.
#[derive(Default)]
pub(super) struct Request<'a> {
    pub(super) body: Option<&'a Value>,
    /// A deployment revision for `If-Match` (sent as the quoted ETag).
    pub(super) if_match: Option<u64>,
    pub(super) query: &'a [(&'a str, String)],
}

pub(super) struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
}

impl Client {
    pub(super) fn new(args: &ClientArgs) -> Client {
        Client {
            http: reqwest::Client::new(),
            base: args.server.trim_end_matches('/').to_string(),
            token: std::env::var("CBC_TRANSFER_API_TOKEN")
                .ok()
                .filter(|t| !t.is_empty()),
        }
    }

    pub(super) async fn send(
        &self,
        method: Method,
        path: &str,
        extra: Request<'_>,
    ) -> Result<reqwest::Response, ClientError> {
        let mut url = format!("{}{path}", self.base);
        for (i, (key, value)) in extra.query.iter().enumerate() {
            url.push(if i == 0 { '?' } else { '&' });
            url.push_str(&format!("{key}={}", encode(value)));
        }
        let mut request = self.http.request(method, &url);
        if let Some(token) = &self.token {
            request = request.bearer_auth(token);
        }
        if let Some(body) = extra.body {
            request = request.json(body);
        }
        if let Some(revision) = extra.if_match {
            request = request.header(reqwest::header::IF_MATCH, format!("\"{revision}\""));
        }
        let response = request
            .send()
            .await
            .map_err(|source| ClientError::Unreachable { url, source })?;
        if response.status().is_success() {
            return Ok(response);
        }
        let status = response.status();
        let text = response.text().await.unwrap_or_default();
        let body: Value = serde_json::from_str(&text).unwrap_or(Value::String(text));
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

    /// A JSON answer (`null` for an empty one, as a 204's).
    async fn call(
        &self,
        method: Method,
        path: &str,
        extra: Request<'_>,
    ) -> Result<Value, ClientError> {
        let url = format!("{}{path}", self.base);
        let response = self.send(method, path, extra).await?;
        let text = response
            .text()
            .await
            .map_err(|source| ClientError::Unreachable { url, source })?;
        if text.is_empty() {
            return Ok(Value::Null);
        }
        Ok(serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }

    pub(super) async fn get(&self, path: &str) -> Result<Value, ClientError> {
        self.call(Method::GET, path, Request::default()).await
    }
}

/// Run one client command on a small runtime and turn its outcome into an
/// exit code; errors go to stderr (with every located problem of a 422),
/// and with `--json` the problem document also to stdout.
pub(super) fn execute<F>(json: bool, command: F) -> ExitCode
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

/// `value` on stdout as the service sent it (`--json`), or `summary` of it.
fn print(json: bool, value: &Value, summary: impl FnOnce(&Value) -> String) {
    if json {
        println!("{value}");
    } else {
        let text = summary(value);
        if !text.is_empty() {
            println!("{text}");
        }
    }
}

/// `text` percent-encoded but for RFC 3986's unreserved characters.
fn encode(text: &str) -> String {
    let mut out = String::new();
    for byte in text.bytes() {
        if byte.is_ascii_alphanumeric() || b"-_.~".contains(&byte) {
            out.push(byte as char);
        } else {
            out.push_str(&format!("%{byte:02X}"));
        }
    }
    out
}

/// A path segment as given on the command line, encoded so that a URL
/// reads it as one segment; `.` and `..` (which a URL resolves away,
/// encoded or not) are refused.
pub(super) fn segment(text: &str) -> Result<String, ClientError> {
    if text.is_empty() || text == "." || text == ".." {
        return Err(ClientError::Input(format!(
            "{text:?} is not an id or a name"
        )));
    }
    Ok(encode(text))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_cannot_leave_their_place() {
        assert_eq!(segment("motor-1").unwrap(), "motor-1");
        assert_eq!(segment("../jobs").unwrap(), "..%2Fjobs");
        assert_eq!(segment("a b?c").unwrap(), "a%20b%3Fc");
        assert!(segment("..").is_err());
        assert!(segment("").is_err());
    }
}
