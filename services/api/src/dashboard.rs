//! The dashboard at `/`: static files from `dashboards/web`, built in.

use axum::Router;
use axum::http::header;
use axum::routing::get;

const HTML: &str = "text/html; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";

/// Path, content type, body.
const FILES: [(&str, &str, &str); 5] = [
    (
        "/",
        HTML,
        include_str!("../../../dashboards/web/index.html"),
    ),
    (
        "/dashboard/app.js",
        JS,
        include_str!("../../../dashboards/web/app.js"),
    ),
    (
        "/dashboard/style.css",
        CSS,
        include_str!("../../../dashboards/web/style.css"),
    ),
    (
        "/dashboard/vendor/uPlot.iife.min.js",
        JS,
        include_str!("../../../dashboards/web/vendor/uPlot.iife.min.js"),
    ),
    (
        "/dashboard/vendor/uPlot.min.css",
        CSS,
        include_str!("../../../dashboards/web/vendor/uPlot.min.css"),
    ),
];

pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    FILES
        .into_iter()
        .fold(Router::new(), |router, (path, kind, body)| {
            router.route(
                path,
                get(move || async move { ([(header::CONTENT_TYPE, kind)], body) }),
            )
        })
}
