//! The dashboard at `/`: static files from `dashboards/web`, built in.

use axum::Router;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;

const INDEX: &str = include_str!("../../../dashboards/web/index.html");
const APP: &str = include_str!("../../../dashboards/web/app.js");
const STYLE: &str = include_str!("../../../dashboards/web/style.css");
const UPLOT: &str = include_str!("../../../dashboards/web/vendor/uPlot.iife.min.js");
const UPLOT_CSS: &str = include_str!("../../../dashboards/web/vendor/uPlot.min.css");

fn file(kind: &'static str, body: &'static str) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, kind)], body)
}

pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route(
            "/",
            get(|| async { file("text/html; charset=utf-8", INDEX) }),
        )
        .route(
            "/dashboard/app.js",
            get(|| async { file("text/javascript; charset=utf-8", APP) }),
        )
        .route(
            "/dashboard/style.css",
            get(|| async { file("text/css; charset=utf-8", STYLE) }),
        )
        .route(
            "/dashboard/vendor/uPlot.iife.min.js",
            get(|| async { file("text/javascript; charset=utf-8", UPLOT) }),
        )
        .route(
            "/dashboard/vendor/uPlot.min.css",
            get(|| async { file("text/css; charset=utf-8", UPLOT_CSS) }),
        )
}
