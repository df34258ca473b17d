//! The browser pages: server-rendered HTML with a few lines of script for
//! live progress (server-sent events) and the control form. `/` lists jobs,
//! `/jobs/{id}` follows one and shows its certificate and figures,
//! `/controllers/{id}` shows deployments and queries `/control`.
//!
//! With a token configured the pages need it like the API does: the login
//! form checks it and keeps it in an HttpOnly, SameSite=Strict cookie that
//! [`auth`] reads exactly as a bearer token (never in a URL). The pages are
//! not part of the JSON API and so not in `openapi.yaml`.

use axum::Form;
use axum::extract::{Path, Request, State};
use axum::http::{StatusCode, header};
use axum::middleware::Next;
use axum::response::{Html, IntoResponse, Redirect, Response};
use serde::Deserialize;

use crate::engine::Certificate;
use crate::plot::FIGURE_FILES;
use crate::service::http::auth::{self, Access, TOKEN_COOKIE};
use crate::service::http::error::{ServiceError, not_found};
use crate::service::http::jobs::{JobView, job_view};
use crate::service::http::state::AppState;
use crate::service::store::ControllerDocument;

/// Jobs listed on `/` (newest first).
const LISTED_JOBS: u32 = 100;

/// Text for HTML, attributes included.
fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
        .replace('\'', "&#39;")
}

const STYLE: &str = "body{font-family:sans-serif;max-width:1700px;margin:1em auto;padding:0 1em}\
table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:.3em .6em;text-align:left}\
.certified{color:#070}.not_certified,.failed{color:#b00}.certified_under_assumptions{color:#a60}\
.figures figure{display:inline-block;width:800px;height:640px;margin:.3em;border:1px solid #ddd}\
.figures img{width:800px;height:640px}";

fn page(title: &str, body: &str) -> Html<String> {
    Html(format!(
        "<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{} · cbc-transfer</title>\
         <style>{STYLE}</style></head><body><nav><a href=\"/\">jobs</a> · \
         <form method=\"post\" action=\"/logout\" style=\"display:inline\"><button>log out</button></form></nav>\
         {body}</body></html>",
        escape(title)
    ))
}

/// Pages need read access; without it they answer with the login form.
pub async fn require_read(State(state): State<AppState>, request: Request, next: Next) -> Response {
    if state
        .auth
        .allows(Access::Read, auth::presented_token(&request))
    {
        next.run(request).await
    } else {
        login_page(
            StatusCode::UNAUTHORIZED,
            "This service needs its API or control token.",
        )
    }
}

fn login_page(status: StatusCode, message: &str) -> Response {
    let body = format!(
        "<h1>Log in</h1><p>{}</p><form method=\"post\" action=\"/login\">\
         <label>Token <input type=\"password\" name=\"token\" autocomplete=\"current-password\" required></label> \
         <button>Log in</button></form>",
        escape(message)
    );
    (status, page("Log in", &body)).into_response()
}

pub async fn get_login() -> Response {
    login_page(
        StatusCode::OK,
        "Enter the service's API token (or its control token to read only).",
    )
}

#[derive(Debug, Deserialize)]
pub struct Login {
    token: String,
}

/// Characters a cookie value may hold unquoted (RFC 6265 cookie-octet).
fn cookie_safe(token: &str) -> bool {
    !token.is_empty()
        && token
            .bytes()
            .all(|b| b.is_ascii_graphic() && !matches!(b, b'"' | b',' | b';' | b'\\'))
}

pub async fn post_login(State(state): State<AppState>, Form(login): Form<Login>) -> Response {
    if !state.auth.allows(Access::Read, Some(&login.token)) {
        return login_page(StatusCode::UNAUTHORIZED, "That token is not valid here.");
    }
    if !cookie_safe(&login.token) {
        return login_page(
            StatusCode::UNPROCESSABLE_ENTITY,
            "This token has characters a cookie cannot hold; use the API with it.",
        );
    }
    let cookie = format!(
        "{TOKEN_COOKIE}={}; Path=/; HttpOnly; SameSite=Strict",
        login.token
    );
    ([(header::SET_COOKIE, cookie)], Redirect::to("/")).into_response()
}

pub async fn post_logout() -> Response {
    let cookie = format!("{TOKEN_COOKIE}=; Path=/; HttpOnly; SameSite=Strict; Max-Age=0");
    ([(header::SET_COOKIE, cookie)], Redirect::to("/login")).into_response()
}

fn progress_cell(job: &JobView) -> String {
    let p = &job.progress;
    format!(
        "<progress max=\"{}\" value=\"{}\"></progress> {} / {}",
        p.max_iterations.max(1),
        p.iteration,
        p.iteration,
        p.max_iterations
    )
}

pub async fn index(State(state): State<AppState>) -> Result<Html<String>, ServiceError> {
    let rows = state.db.list_jobs(None, None, LISTED_JOBS).await?;
    let mut table = String::from(
        "<table id=\"jobs\"><tr><th>job</th><th>status</th><th>progress</th><th>created</th></tr>",
    );
    for row in rows {
        let job = job_view(&state, &row.id).await?;
        table += &format!(
            "<tr><td><a href=\"/jobs/{id}\">{name}</a></td><td class=\"{status}\">{status}</td><td>{progress}</td><td>{created}</td></tr>",
            id = escape(&job.id),
            name = escape(&job.name),
            status = job.status.as_str(),
            progress = progress_cell(&job),
            created = escape(&job.created_at),
        );
    }
    table += "</table>";
    Ok(page("Jobs", &format!("<h1>Jobs</h1>{table}")))
}

/// Follows the job's event stream and reloads when it ends.
const LIVE_SCRIPT: &str = "<script>const es=new EventSource(location.pathname.replace('/jobs/','/v1/jobs/')+'/events');\
es.addEventListener('progress',e=>{const j=JSON.parse(e.data),p=j.progress;\
document.getElementById('status').textContent=j.status;\
document.getElementById('bar').value=p.iteration;\
document.getElementById('live').textContent=`${p.phase||''} iteration ${p.iteration}/${p.max_iterations} loss ${p.loss??'-'} E ${p.E??'-'} bound ${p.bound??'-'} η ${p.eta}`;});\
es.addEventListener('end',()=>{es.close();location.reload();});</script>";

pub async fn job_page(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Html<String>, ServiceError> {
    let job = job_view(&state, &id).await?;
    let p = &job.progress;
    let mut body = format!(
        "<h1>{name}</h1><p>job <code>{id}</code> · status <b id=\"status\" class=\"{status}\">{status}</b></p>\
         <p><progress id=\"bar\" max=\"{max}\" value=\"{it}\"></progress> <span id=\"live\">iteration {it}/{max}</span></p>",
        name = escape(&job.name),
        id = escape(&job.id),
        status = job.status.as_str(),
        max = p.max_iterations.max(1),
        it = p.iteration,
    );
    if let Some(error) = &job.error {
        body += &format!("<p class=\"failed\">error: {}</p>", escape(error));
    }
    match &job.controller_id {
        Some(controller) => body += &certificate_section(&state, controller).await?,
        None => body += LIVE_SCRIPT,
    }
    Ok(page(&job.name, &body))
}

fn bound_row(name: &str, bound: Option<f64>, eta: f64) -> String {
    let (value, verdict) = match bound {
        Some(b) if b < eta => (format!("{b:.6e}"), "below η"),
        Some(b) => (format!("{b:.6e}"), "not below η"),
        None => ("—".into(), "not computed"),
    };
    format!("<tr><td>{name}</td><td>{value}</td><td>{eta:.6e}</td><td>{verdict}</td></tr>")
}

async fn certificate_section(state: &AppState, controller: &str) -> Result<String, ServiceError> {
    let text = state
        .db
        .controller_document(controller, ControllerDocument::Certificate)
        .await?
        .ok_or_else(|| not_found("controller", controller))?;
    let c: Certificate = serde_json::from_str(&text)
        .map_err(|e| ServiceError::Internal(format!("stored certificate: {e}")))?;
    let verdict = c.verdict.as_str();
    let mut out = format!(
        "<h2>Certificate</h2><p>verdict <b id=\"verdict\" class=\"{verdict}\">{verdict}</b> \
         (method {method}) · margin η − bound = {margin:+.3e} · controller \
         <a href=\"/controllers/{cid}\">{cid}</a></p>",
        method = escape(&c.method),
        margin = c.margin,
        cid = escape(controller),
    );
    if let Some(reason) = &c.reason {
        out += &format!("<p>reason: {}</p>", escape(reason));
    }
    out += "<div class=\"figures\">";
    for file in FIGURE_FILES {
        out += &format!(
            // A fixed box: a figure that fails to load leaves a hole, not a shifted page.
            "<figure><img src=\"/v1/controllers/{cid}/figures/{file}\" alt=\"{file}\"></figure>",
            cid = escape(controller),
        );
    }
    out += "</div>";
    out += "<h3>Bounds</h3><table id=\"bounds\"><tr><th>bound</th><th>value</th><th>η</th><th></th></tr>";
    out += &bound_row("paper", Some(c.bounds.paper), c.eta);
    out += &bound_row("mismatch", Some(c.bounds.mismatch), c.eta);
    out += &bound_row("local", c.bounds.local, c.eta);
    out += "</table><h3>Constants</h3><table id=\"constants\"><tr><th>constant</th><th>value</th><th>provenance</th></tr>";
    for (name, constant) in &c.lipschitz {
        out += &format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(name),
            escape(&constant["value"].to_string()),
            escape(constant["provenance"].as_str().unwrap_or("-")),
        );
    }
    Ok(out + "</table>")
}

/// Sends the form's state to `/control` and shows the answer.
const CONTROL_SCRIPT: &str = "<script>document.getElementById('control').addEventListener('submit',async e=>{e.preventDefault();\
const x=document.getElementById('x').value.split(',').map(Number);\
const r=await fetch(location.pathname.replace('/controllers/','/v1/controllers/')+'/control',\
{method:'POST',headers:{'content-type':'application/json'},body:JSON.stringify({x})});\
document.getElementById('answer').textContent=JSON.stringify(await r.json());});</script>";

pub async fn controller_page(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Html<String>, ServiceError> {
    let row = state
        .db
        .controller(&id)
        .await?
        .ok_or_else(|| not_found("controller", &id))?;
    let verdict = row.verdict.as_str();
    let deployments: Vec<String> = state
        .db
        .deployments()
        .await?
        .into_iter()
        .filter(|d| d.controller_id == row.id)
        .map(|d| {
            format!(
                "<li>{} (revision {})</li>",
                escape(d.name.as_str()),
                d.revision
            )
        })
        .collect();
    let deployed = if deployments.is_empty() {
        "<p>not deployed</p>".to_string()
    } else {
        format!("<ul id=\"deployments\">{}</ul>", deployments.concat())
    };
    let centre: Vec<String> = row
        .state_lower
        .iter()
        .zip(&row.state_upper)
        .map(|(a, b)| format!("{}", 0.5 * a + 0.5 * b))
        .collect();
    let body = format!(
        "<h1>Controller <code>{id}</code></h1><p>verdict <b class=\"{verdict}\">{verdict}</b> · job \
         <a href=\"/jobs/{job}\">{job}</a> · {n} states → {m} inputs</p><h2>Deployments</h2>{deployed}\
         <h2>Control</h2><form id=\"control\"><label>x = <input id=\"x\" value=\"{centre}\" size=\"40\"></label> \
         <button>query /control</button></form><pre id=\"answer\"></pre>{CONTROL_SCRIPT}",
        id = escape(&row.id),
        job = escape(&row.job_id),
        n = row.input_dim,
        m = row.output_dim,
        centre = escape(&centre.join(", ")),
    );
    Ok(page("Controller", &body))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_escaped_and_only_cookie_safe_tokens_are_kept() {
        assert_eq!(
            escape("<a href=\"x\">'&'</a>"),
            "&lt;a href=&quot;x&quot;&gt;&#39;&amp;&#39;&lt;/a&gt;"
        );
        assert!(cookie_safe("s3cret-Token_1.2"));
        for bad in ["", "a b", "a;b", "a,b", "a\"b", "a\\b", "é"] {
            assert!(!cookie_safe(bad), "{bad:?}");
        }
    }
}
