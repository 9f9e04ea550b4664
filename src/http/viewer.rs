//! The browser viewer: three pages and their script and style, embedded in
//! the binary (no build step, no CDN: it works offline). It is a
//! convenience on top of the API, not a second one: the script reads
//! everything it shows from the documented `/v1` routes, with the user's
//! API key from the tab's session storage.
//!
//! - `GET /`: recent jobs;
//! - `GET /jobs/{id}`: a job's progress, then its shape animated over time
//!   (play, a time slider), its RMS figures, pictures and downloads;
//! - `GET /upload`: a CSV track dropped in becomes a job.

use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};

/// A page: the shared header (the navigation and the key box), its own
/// part, the shared footer.
macro_rules! page {
    ($part:literal) => {
        concat!(
            include_str!("viewer/header.html"),
            include_str!($part),
            include_str!("viewer/footer.html")
        )
    };
}

const INDEX: &str = page!("viewer/index.html");
const JOB: &str = page!("viewer/job.html");
const UPLOAD: &str = page!("viewer/upload.html");
const SCRIPT: &str = include_str!("viewer/viewer.js");
const STYLE: &str = include_str!("viewer/viewer.css");

/// Everything a page loads comes from this server; pictures are shown from
/// `blob:` URLs the script makes of fetched SVGs.
const POLICY: &str = "default-src 'self'; img-src 'self' blob: data:; object-src 'none'; \
                      base-uri 'none'; frame-ancestors 'none'";

/// The routes the viewer serves (outside the API and its document).
pub const PAGES: &[&str] = &[
    "/",
    "/jobs/{id}",
    "/upload",
    "/viewer/viewer.js",
    "/viewer/viewer.css",
];

fn asset(content_type: &'static str, body: &'static str) -> Response {
    let mut response = ([(header::CONTENT_TYPE, content_type)], body).into_response();
    response.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(POLICY),
    );
    response
}

/// `GET /`.
pub async fn index() -> Response {
    asset("text/html; charset=utf-8", INDEX)
}

/// `GET /jobs/{id}` (the script reads the id from the address).
pub async fn job() -> Response {
    asset("text/html; charset=utf-8", JOB)
}

/// `GET /upload`.
pub async fn upload() -> Response {
    asset("text/html; charset=utf-8", UPLOAD)
}

/// `GET /viewer/viewer.js`.
pub async fn script() -> Response {
    asset("text/javascript; charset=utf-8", SCRIPT)
}

/// `GET /viewer/viewer.css`.
pub async fn style() -> Response {
    asset("text/css; charset=utf-8", STYLE)
}
