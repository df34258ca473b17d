//! Deployments on a running service: `deploy`, `undeploy`, `rollback`,
//! `history` and `control`. A change may name the revision it expects
//! (`--if-match`, the deployment's ETag), so that a change made meanwhile
//! by someone else is refused (412) instead of overwritten.

use std::process::ExitCode;

use reqwest::{Method, StatusCode};
use serde_json::{Value, json};

use super::{
    ClientArgs, ClientError, NOT_CERTIFIED, Request, UNDER_ASSUMPTIONS, execute, print, segment,
};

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
    /// Deploy a controller made for another target system than the one the
    /// name drives (recorded in the history); without this the service refuses it.
    #[arg(long)]
    pub rebind: bool,
    /// Change only if the deployment is at this revision (its ETag).
    #[arg(long, value_name = "REVISION")]
    pub if_match: Option<u64>,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct ChangeArgs {
    /// The deployment's name.
    pub name: String,
    /// Change only if the deployment is at this revision (its ETag).
    #[arg(long, value_name = "REVISION")]
    pub if_match: Option<u64>,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct HistoryArgs {
    /// The deployment's name.
    pub name: String,
    /// At most this many changes, newest first.
    #[arg(long)]
    pub limit: Option<u32>,
    /// The page after the one whose `next_cursor` this is.
    #[arg(long)]
    pub cursor: Option<String>,
    #[command(flatten)]
    pub client: ClientArgs,
}

#[derive(clap::Args)]
pub struct ControlArgs {
    /// The deployment's name.
    pub name: String,
    /// The state, comma-separated (`--x -0.1,0.2`; negative numbers are
    /// values, not flags).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        required = true
    )]
    pub x: Vec<f64>,
    #[command(flatten)]
    pub client: ClientArgs,
}

fn deployment_summary(deployment: &Value) -> String {
    format!(
        "{} -> {} (revision {})",
        deployment["name"].as_str().unwrap_or("?"),
        deployment["controller_id"].as_str().unwrap_or("?"),
        deployment["revision"]
    )
}

/// A 409 of a PUT says why the controller may not go there: assumptions not
/// accepted (5), a controller made for another plant (2, the request must
/// say `--rebind`), else its verdict (3).
fn refused_deployment(error: &ClientError) -> Option<u8> {
    let ClientError::Service { status, body, .. } = error else {
        return None;
    };
    if *status != StatusCode::CONFLICT {
        return None;
    }
    let kind = body["type"].as_str().unwrap_or("");
    Some(if kind.ends_with(":assumptions-not-accepted") {
        UNDER_ASSUMPTIONS
    } else if kind.ends_with(":other-plant") {
        super::INVALID
    } else {
        NOT_CERTIFIED
    })
}

pub fn deploy(args: DeployArgs) -> ExitCode {
    let json = args.client.json;
    let mut refused = None;
    let code = execute(json, async {
        let client = super::Client::new(&args.client);
        let mut body = json!({
            "controller_id": args.controller,
            "accept_assumptions": args.accept_assumptions,
        });
        if args.rebind {
            body["rebind"] = json!(true);
        }
        let path = format!("/v1/deployments/{}", segment(&args.name)?);
        let extra = Request {
            body: Some(&body),
            if_match: args.if_match,
            ..Request::default()
        };
        let deployment = client
            .call(Method::PUT, &path, extra)
            .await
            .inspect_err(|e| refused = refused_deployment(e))?;
        print(json, &deployment, deployment_summary);
        Ok(0)
    });
    refused.map_or(code, ExitCode::from)
}

/// `DELETE /v1/deployments/{name}`: the name answers no more control
/// queries; its history stays.
pub fn undeploy(args: ChangeArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let path = format!("/v1/deployments/{}", segment(&args.name)?);
        let extra = Request {
            if_match: args.if_match,
            ..Request::default()
        };
        let answer = client.call(Method::DELETE, &path, extra).await?;
        print(json, &answer, |_| format!("{} undeployed", args.name));
        Ok(0)
    })
}

pub fn rollback(args: ChangeArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let path = format!("/v1/deployments/{}/rollback", segment(&args.name)?);
        let extra = Request {
            if_match: args.if_match,
            ..Request::default()
        };
        let deployment = client.call(Method::POST, &path, extra).await?;
        print(json, &deployment, deployment_summary);
        Ok(0)
    })
}

fn history_summary(page: &Value) -> String {
    let mut lines: Vec<String> = page["items"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|change| {
            format!(
                "{:>4}  {:<8}  {} -> {}  by {}  {}",
                change["revision"],
                change["action"].as_str().unwrap_or("?"),
                change["from_controller_id"].as_str().unwrap_or("-"),
                change["to_controller_id"].as_str().unwrap_or("-"),
                change["changed_by"].as_str().unwrap_or("?"),
                change["changed_at"].as_str().unwrap_or("?")
            )
        })
        .collect();
    if let Some(cursor) = page["next_cursor"].as_str() {
        lines.push(format!("more: --cursor {cursor}"));
    }
    lines.join("\n")
}

pub fn history(args: HistoryArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let mut query = Vec::new();
        if let Some(limit) = args.limit {
            query.push(("limit", limit.to_string()));
        }
        if let Some(cursor) = args.cursor {
            query.push(("cursor", cursor));
        }
        let path = format!("/v1/deployments/{}/history", segment(&args.name)?);
        let extra = Request {
            query: &query,
            ..Request::default()
        };
        let page = client.call(Method::GET, &path, extra).await?;
        print(json, &page, history_summary);
        Ok(0)
    })
}

pub fn control(args: ControlArgs) -> ExitCode {
    let json = args.client.json;
    execute(json, async move {
        let client = super::Client::new(&args.client);
        let path = format!("/v1/deployments/{}/control", segment(&args.name)?);
        let body = json!({ "x": args.x });
        let extra = Request {
            body: Some(&body),
            ..Request::default()
        };
        let answer = client.call(Method::POST, &path, extra).await?;
        // Shortest round-trip text: the exact f64s the service computed.
        print(json, &answer, |a| {
            let u: Vec<String> = a["u"]
                .as_array()
                .into_iter()
                .flatten()
                .map(|v| v.to_string())
                .collect();
            u.join(",")
        });
        Ok(0)
    })
}
