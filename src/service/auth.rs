//! Bearer-token authorisation. With no token configured every route is open
//! (allowed on loopback only, see [`crate::service::Settings::check_exposure`]).
//! With any token configured every route but the health probes needs one:
//! the API token grants everything, the control token reads and `/control`
//! only. Tokens are compared as SHA-256 digests in constant time, so neither
//! their content nor their length leaks through timing.

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::Response;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use crate::service::config::Secret;
use crate::service::error::ServiceError;
use crate::service::state::AppState;

/// What a route needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Health, readiness.
    Public,
    /// Reads and control queries: the control token or the API token.
    Read,
    /// Anything that changes state: the API token.
    Write,
}

pub struct Auth {
    api: Option<[u8; 32]>,
    control: Option<[u8; 32]>,
}

fn digest(secret: &Secret) -> [u8; 32] {
    Sha256::digest(secret.expose().as_bytes()).into()
}

fn matches(expected: &Option<[u8; 32]>, presented: &[u8; 32]) -> bool {
    expected.is_some_and(|e| bool::from(e.ct_eq(presented)))
}

impl Auth {
    pub fn new(api: Option<&Secret>, control: Option<&Secret>) -> Auth {
        Auth {
            api: api.map(digest),
            control: control.map(digest),
        }
    }

    pub fn allows(&self, access: Access, token: Option<&str>) -> bool {
        let presented: Option<[u8; 32]> = token.map(|t| Sha256::digest(t.as_bytes()).into());
        let api_ok = presented.as_ref().is_some_and(|p| matches(&self.api, p));
        let control_ok = presented
            .as_ref()
            .is_some_and(|p| matches(&self.control, p));
        // A control token alone must not leave writes open: that would give
        // strangers more than the holders of the token.
        let secured = self.api.is_some() || self.control.is_some();
        match access {
            Access::Public => true,
            _ if !secured => true,
            Access::Write => api_ok,
            Access::Read => api_ok || control_ok,
        }
    }
}

fn bearer(request: &Request) -> Option<&str> {
    let value = request
        .headers()
        .get(header::AUTHORIZATION)?
        .to_str()
        .ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

pub async fn require(
    State((state, access)): State<(AppState, Access)>,
    request: Request,
    next: Next,
) -> Result<Response, ServiceError> {
    if state.auth.allows(access, bearer(&request)) {
        Ok(next.run(request).await)
    } else {
        Err(ServiceError::Unauthorized)
    }
}
