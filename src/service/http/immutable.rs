//! Responses for documents that never change under their URL.

use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

/// A response for a document that never changes under its URL (a
/// controller's weights, certificate and exports are fixed when its job
/// ends): `ETag` is the sha256 of the body, so a client that has it gets
/// 304 without the body, and caches may keep it for good.
pub fn immutable(
    request: &HeaderMap,
    content_type: &'static str,
    body: Vec<u8>,
    file_name: Option<&str>,
) -> Response {
    let etag = format!("\"{}\"", hex::encode(Sha256::digest(&body)));
    let cache = "max-age=31536000, immutable";
    let known = request
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|tag| tag.trim().trim_start_matches("W/"))
        .any(|tag| tag == etag || tag == "*");
    if known {
        return (
            StatusCode::NOT_MODIFIED,
            [(header::ETAG, etag), (header::CACHE_CONTROL, cache.into())],
        )
            .into_response();
    }
    let mut response = (
        [
            (header::CONTENT_TYPE, content_type.to_string()),
            (header::ETAG, etag),
            (header::CACHE_CONTROL, cache.to_string()),
        ],
        body,
    )
        .into_response();
    if let Some(name) = file_name
        && let Ok(value) = format!("attachment; filename=\"{name}\"").parse()
    {
        response
            .headers_mut()
            .insert(header::CONTENT_DISPOSITION, value);
    }
    response
}
