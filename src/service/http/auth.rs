//! Bearer-token authorisation. With no token configured every route is open
//! (allowed on loopback only, see `Settings::check_exposure`).
//! With any token configured every route but the health probes needs one:
//! the API token grants everything, the control token reads and `/control`
//! only. Tokens are compared as SHA-256 digests in constant time, so neither
//! their content nor their length leaks through timing. The browser pages
//! present the same token in a cookie (see [`TOKEN_COOKIE`]).

use axum::extract::Request;
use axum::http::header;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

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

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

fn matches(expected: &Option<[u8; 32]>, presented: &[u8; 32]) -> bool {
    expected.is_some_and(|e| bool::from(e.ct_eq(presented)))
}

impl Auth {
    pub fn new(api: Option<&str>, control: Option<&str>) -> Auth {
        Auth {
            api: api.map(digest),
            control: control.map(digest),
        }
    }

    /// Whether any token is set (then only the API token grants writes).
    pub fn is_secured(&self) -> bool {
        self.api.is_some() || self.control.is_some()
    }

    pub fn allows(&self, access: Access, token: Option<&str>) -> bool {
        self.decide(access, token) == Decision::Allowed
    }

    /// Allowed, or why not: no valid token (401), or a valid one that does
    /// not grant this access (403: the control token asking to write).
    pub fn decide(&self, access: Access, token: Option<&str>) -> Decision {
        let presented: Option<[u8; 32]> = token.map(|t| Sha256::digest(t.as_bytes()).into());
        let api_ok = presented.as_ref().is_some_and(|p| matches(&self.api, p));
        let control_ok = presented
            .as_ref()
            .is_some_and(|p| matches(&self.control, p));
        // A control token alone must not leave writes open: that would give
        // strangers more than the holders of the token.
        let secured = self.is_secured();
        let granted = match access {
            Access::Public => true,
            _ if !secured => true,
            Access::Write => api_ok,
            Access::Read => api_ok || control_ok,
        };
        if granted {
            Decision::Allowed
        } else if control_ok {
            Decision::Forbidden
        } else {
            Decision::Unauthenticated
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    Allowed,
    Unauthenticated,
    Forbidden,
}

/// The cookie the browser pages' login form sets: it holds the token
/// itself and is checked exactly as a bearer token is, so it grants what
/// the token grants and no more (HttpOnly, SameSite=Strict).
pub const TOKEN_COOKIE: &str = "cbc_token";

fn bearer(request: &Request) -> Option<&str> {
    let value = request
        .headers()
        .get(header::AUTHORIZATION)?
        .to_str()
        .ok()?;
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// The token of the [`TOKEN_COOKIE`] cookie, if the request carries one.
pub fn cookie_token(headers: &axum::http::HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|pair| pair.trim().split_once('='))
        .find_map(|(name, value)| (name == TOKEN_COOKIE).then_some(value))
}

/// A bearer token first; a browser's cookie otherwise.
pub fn presented_token(request: &Request) -> Option<&str> {
    bearer(request).or_else(|| cookie_token(request.headers()))
}
