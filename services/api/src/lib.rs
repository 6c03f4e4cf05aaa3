//! The HTTP API (contract, "HTTP API"): start, list, inspect and cancel servo
//! tasks, follow them live (Server-Sent Events), download their recordings,
//! and the dashboard at `/`. Every task runs on the services reachable over
//! Zenoh; this crate only launches it and keeps its live result.
//!
//! Errors are a 4xx with `{"error": {"code", "message"}}`; no bad request is
//! ever answered with a 500.

mod auth;
mod dashboard;
mod error;
mod openapi;
mod request;
mod routes;
mod state;
mod view;

pub use openapi::*;
pub use request::*;
pub use routes::*;
pub use state::*;

pub use error::{ApiError, ErrorBody};
