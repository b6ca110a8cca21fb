//! The embedded web map: the files of `static/`, compiled into the binary with `include_str!` so
//! that a single executable serves the page with no internet and no files beside it.
//!
//! `GET /` is the page; `GET /static/{file}` its ES modules and style sheet. The page reads the
//! API documented in `docs/API.md` (it has no server-side state of its own).

use axum::Router;
use axum::extract::Path;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

/// One embedded file: its name under `static/`, media type and content.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    pub name: &'static str,
    pub media_type: &'static str,
    pub body: &'static str,
}

const JS: &str = "text/javascript; charset=utf-8";

/// Every file of `static/` (the page and what it imports).
pub const ASSETS: &[Asset] = &[
    Asset { name: "index.html", media_type: "text/html; charset=utf-8", body: include_str!("../../static/index.html") },
    Asset { name: "style.css", media_type: "text/css; charset=utf-8", body: include_str!("../../static/style.css") },
    Asset { name: "app.js", media_type: JS, body: include_str!("../../static/app.js") },
    Asset { name: "api.js", media_type: JS, body: include_str!("../../static/api.js") },
    Asset { name: "map.js", media_type: JS, body: include_str!("../../static/map.js") },
    Asset { name: "geo.js", media_type: JS, body: include_str!("../../static/geo.js") },
    Asset { name: "plot.js", media_type: JS, body: include_str!("../../static/plot.js") },
];

/// The embedded file called `name`, if any.
pub fn asset(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

fn respond(a: &Asset) -> Response {
    (
        [
            (header::CONTENT_TYPE, a.media_type),
            // The files change with the binary: let browsers revalidate rather than keep stale code.
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        a.body,
    )
        .into_response()
}

#[utoipa::path(get, path = "/", operation_id = "webMap", tag = "server",
    summary = "The live web map",
    responses((status = 200, description = "HTML page of the map; its assets are served beside it (/static/).", content_type = "text/html", body = String)))]
pub(crate) async fn index() -> Response {
    match asset("index.html") {
        Some(a) => respond(a),
        None => StatusCode::NOT_FOUND.into_response(),
    }
}

async fn static_file(Path(name): Path<String>) -> Response {
    match asset(&name) {
        Some(a) => respond(a),
        None => (StatusCode::NOT_FOUND, format!("no file static/{name} in this build")).into_response(),
    }
}

/// `GET /` and the page's assets under `/static/`.
pub fn router() -> Router {
    Router::new().route("/", get(index)).route("/index.html", get(index)).route("/static/{name}", get(static_file))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `./x.js` a module imports, and every `static/...` the page links, is embedded.
    #[test]
    fn every_referenced_file_is_embedded() {
        for a in ASSETS {
            let mut rest = a.body;
            while let Some(i) = rest.find("from './") {
                rest = &rest[i + 8..];
                let end = rest.find('\'').expect("an import ends with a quote");
                assert!(asset(&rest[..end]).is_some(), "{} imports {} which is not embedded", a.name, &rest[..end]);
            }
        }
        let html = asset("index.html").unwrap().body;
        let mut rest = html;
        let mut links = 0;
        while let Some(i) = rest.find("\"static/") {
            rest = &rest[i + 8..];
            let end = rest.find('"').unwrap();
            assert!(asset(&rest[..end]).is_some(), "index.html links {} which is not embedded", &rest[..end]);
            links += 1;
        }
        assert_eq!(links, 2, "index.html links its style sheet and app.js");
    }
}
