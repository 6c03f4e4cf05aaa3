//! The OpenAPI document of the routes.

use axum::Json;
use utoipa::OpenApi;
use vservo_schemas::messages::TaskResult;

use crate::view::Overlay;

use crate::*;
use crate::{request::*, routes::*};

#[derive(OpenApi)]
#[openapi(
    info(title = "vservo", description = "Hybrid position-based visual servoing: start, follow and cancel servo tasks."),
    paths(health, create, list, show, cancel, events, recording, overlay, image, openapi),
    components(schemas(TaskResult, TaskRequest, ErrorBody, Health, Overlay, Side, StreamEvent)),
    modifiers(&Bearer),
)]
pub(crate) struct Doc;

pub(crate) struct Bearer;

impl utoipa::Modify for Bearer {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        doc.components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                "bearer",
                SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
            );
    }
}

/// This API's OpenAPI 3 description, generated from the code.
#[utoipa::path(get, path = "/api/v1/openapi.json", responses((status = 200, content_type = "application/json", body = Object)))]
pub(crate) async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(Doc::openapi())
}

/// The OpenAPI description as JSON, for tools and tests.
pub fn openapi_json() -> String {
    Doc::openapi().to_pretty_json().unwrap_or_default()
}
