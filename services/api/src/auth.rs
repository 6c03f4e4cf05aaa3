//! Who may call: the bearer token, same-site requests and loopback hosts.

use anyhow::Result;
use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::state::*;
use crate::*;

/// POST and DELETE need the bearer token when the server has one.
pub(crate) async fn authorise(State(api): State<Api>, request: Request, next: Next) -> Response {
    let mutating = matches!(
        *request.method(),
        Method::POST | Method::DELETE | Method::PUT | Method::PATCH
    );
    if let Err(e) = same_site(&api, request.headers(), mutating) {
        return e.into_response();
    }
    if let (true, Some(token)) = (mutating, api.token.as_deref()) {
        let given = request
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .unwrap_or("");
        if !same(given.as_bytes(), token.as_bytes()) {
            let mut r = ApiError::new(
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this server needs `Authorization: Bearer <token>` (the token of its --token-file) \
                 on POST and DELETE",
            )
            .into_response();
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
            return r;
        }
    }
    next.run(request).await
}

/// A web page the user visits is an untrusted peer of a loopback API: its
/// requests must not start or cancel tasks (an `Origin` other than this
/// server's), and a DNS-rebound name must not read it (a server without a
/// token answers only to a loopback `Host`).
pub(crate) fn same_site(api: &Api, headers: &HeaderMap, mutating: bool) -> Result<(), ApiError> {
    let host = headers.get(header::HOST).and_then(|h| h.to_str().ok());
    if let (None, Some(host)) = (&api.token, host)
        && !loopback_host(host)
    {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "forbidden_host",
            format!(
                "this server answers only to a loopback Host (localhost, 127.0.0.1, [::1]), \
                 not {host}; serve beyond loopback with --token-file"
            ),
        ));
    }
    if let Some(origin) = headers.get(header::ORIGIN).filter(|_| mutating) {
        let authority = origin
            .to_str()
            .ok()
            .and_then(|o| o.split_once("://"))
            .map(|(_, a)| a);
        if authority.is_none() || authority != host {
            return Err(ApiError::new(
                StatusCode::FORBIDDEN,
                "forbidden_origin",
                format!(
                    "a request from the page {} may not change this server's tasks; \
                     only its own pages (and clients that send no Origin) may",
                    origin.to_str().unwrap_or("(unreadable)")
                ),
            ));
        }
    }
    Ok(())
}

/// `localhost`, `127.x.x.x` or `[::1]`, with or without a port.
pub(crate) fn loopback_host(host: &str) -> bool {
    let name = match host.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or(""),
        None => host.rsplit_once(':').map_or(host, |(name, _)| name),
    };
    name.eq_ignore_ascii_case("localhost")
        || name
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// Compares in time independent of where the inputs differ.
pub(crate) fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}
