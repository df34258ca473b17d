//! Who may do what: bearer tokens for writes and reads, a control token
//! alone, tokens nobody can present, no token only on loopback, and the
//! browser pages' login cookie.

use crate::support::*;
use cbc_transfer::service::{Application, Secret};
use reqwest::{Method, RequestBuilder};
use serde_json::{Value, json};

/// `request` with `token` as its bearer token, if there is one.
fn bearer(request: RequestBuilder, token: Option<&str>) -> RequestBuilder {
    match token {
        Some(t) => request.bearer_auth(t),
        None => request,
    }
}

#[tokio::test]
async fn bearer_tokens_guard_writes_and_reads() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("api-secret"));
        s.control_token = Some(Secret::new("control-secret"));
    })
    .await;
    let doc = job_document("guarded", 5, 5);
    let response = app.post_json("/v1/jobs", &doc).await;
    assert_eq!(
        response.headers()["www-authenticate"],
        "Bearer realm=\"cbc-transfer\""
    );
    assert_problem(response, 401).await;
    let submit = |token: &str| {
        send(
            app.request(Method::POST, "/v1/jobs")
                .bearer_auth(token)
                .json(&doc),
        )
    };
    // A valid token without the right: forbidden, not unauthenticated.
    assert_problem(submit("control-secret").await, 403).await;
    assert_problem(submit("api-secret-but-longer").await, 401).await;
    let response = submit("api-secret").await;
    assert_eq!(response.status(), 202);
    let id = response.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    // Reads: either token; none is 401.
    assert_problem(app.get(&format!("/v1/jobs/{id}")).await, 401).await;
    assert_problem(app.get("/metrics").await, 401).await;
    for token in ["api-secret", "control-secret"] {
        let request = app.request(Method::GET, &format!("/v1/jobs/{id}"));
        assert_eq!(send(request.bearer_auth(token)).await.status(), 200);
    }
    // Public probes.
    assert_eq!(app.get("/healthz").await.status(), 200);
    assert_eq!(app.get("/readyz").await.status(), 200);
    app.stop().await;
}

/// A control token alone used to leave submissions, cancels and deployments
/// open to anyone while reads needed the token.
#[tokio::test]
async fn a_control_token_alone_leaves_no_route_open() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.control_token = Some(Secret::new("control-secret"));
    })
    .await;
    let doc = job_document("unguarded?", 5, 5);
    // No token or a wrong one: 401; the control token: 403.
    for (token, refused) in [
        (None, 401),
        (Some("control-secret"), 403),
        (Some("wrong"), 401),
    ] {
        for (method, path, body) in [
            (Method::POST, "/v1/jobs", doc.clone()),
            (Method::POST, "/v1/jobs/some-job/cancel", json!({})),
            (
                Method::PUT,
                "/v1/deployments/d",
                json!({"controller_id": "c"}),
            ),
        ] {
            let request = bearer(app.request(method, path).json(&body), token);
            assert_problem(send(request).await, refused).await;
        }
    }
    assert_problem(app.get("/v1/jobs").await, 401).await;
    let request = bearer(app.request(Method::GET, "/v1/jobs"), Some("control-secret"));
    assert_eq!(send(request).await.status(), 200);
    assert_eq!(app.get("/healthz").await.status(), 200);
    app.stop().await;
}

/// A blank token used to count as a token (and allow a public address), an
/// empty one as no token at all.
#[tokio::test]
async fn blank_tokens_are_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    for (blank, public) in [
        ("", false),
        (" ", true),
        ("\t\n", false),
        (" padded ", true),
    ] {
        for control in [false, true] {
            let mut settings = settings_in(dir.path());
            if public {
                settings.bind = "0.0.0.0:0".parse().unwrap();
            }
            if control {
                settings.control_token = Some(Secret::new(blank));
            } else {
                settings.api_token = Some(Secret::new(blank));
            }
            let error = Application::build(settings)
                .await
                .err()
                .unwrap_or_else(|| panic!("the token {blank:?} was accepted"));
            let name = if control { "CONTROL" } else { "API" };
            assert!(
                error
                    .to_string()
                    .contains(&format!("CBC_TRANSFER_{name}_TOKEN")),
                "{error}"
            );
        }
    }
}

#[tokio::test]
async fn no_token_means_loopback_only() {
    let dir = tempfile::tempdir().unwrap();
    let mut settings = settings_in(dir.path());
    settings.bind = "0.0.0.0:0".parse().unwrap();
    let refused = Application::build(settings.clone()).await;
    let error = refused.err().expect("refused without a token");
    assert!(error.to_string().contains("refusing to listen"), "{error}");

    let mut insecure = settings.clone();
    insecure.insecure_no_auth = true;
    let app = spawn_with(insecure).await;
    app.stop().await;

    let mut with_token = settings;
    with_token.api_token = Some(Secret::new("t"));
    let app = spawn_with(with_token).await;
    app.stop().await;
}

/// The pages' cookie grants exactly what its token grants as a bearer.
#[tokio::test]
async fn the_login_cookie_grants_what_its_token_grants() {
    let dir = tempfile::tempdir().unwrap();
    let app = spawn_app_in(dir.path(), |s| {
        s.api_token = Some(Secret::new("api-secret"));
        s.control_token = Some(Secret::new("control-secret"));
    })
    .await;
    let plain = reqwest::Client::builder()
        .redirect(reqwest::redirect::Policy::none())
        .build()
        .unwrap();
    let page = plain.get(app.url("/")).send().await.unwrap();
    assert_eq!(page.status(), 401);
    assert!(page.text().await.unwrap().contains("name=\"token\""));

    let login = |token: &'static str| {
        plain
            .post(app.url("/login"))
            .header("content-type", "application/x-www-form-urlencoded")
            .body(format!("token={token}"))
            .send()
    };
    assert_eq!(login("wrong").await.unwrap().status(), 401);
    let cookie_of = |response: &reqwest::Response| {
        let set = response.headers()["set-cookie"]
            .to_str()
            .unwrap()
            .to_string();
        assert!(
            set.contains("HttpOnly") && set.contains("SameSite=Strict"),
            "{set}"
        );
        assert!(
            !response.headers()["location"]
                .to_str()
                .unwrap()
                .contains("secret")
        );
        set.split(';').next().unwrap().to_string()
    };
    let control = login("control-secret").await.unwrap();
    assert_eq!(control.status(), 303);
    let control = cookie_of(&control);
    let api = cookie_of(&login("api-secret").await.unwrap());

    let with = |cookie: &str, request: reqwest::RequestBuilder| {
        request.header("cookie", cookie.to_string()).send()
    };
    for path in ["/", "/v1/jobs"] {
        let answer = with(&control, plain.get(app.url(path))).await.unwrap();
        assert_eq!(answer.status(), 200, "{path}");
    }
    // A control token reads but never writes, in a cookie as in a header.
    let job = job_document("cookie", 20, 10);
    let submit = |cookie: &str| with(cookie, plain.post(app.url("/v1/jobs")).json(&job));
    assert_eq!(submit(&control).await.unwrap().status(), 403);
    assert_eq!(submit(&api).await.unwrap().status(), 202);
    assert_eq!(submit("cbc_token=forged").await.unwrap().status(), 401);
    app.stop().await;
}
