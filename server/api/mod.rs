//! HTTP: the `/api/v1` JSON routes and the embedded viewer. Handlers only translate HTTP to
//! calls on the store and the docking runtime and back; the one piece of state this layer owns
//! is the control lease ([`lease`]). Each resource module exposes its own `router()`, an
//! `OpenApiRouter`: a route is served only together with its entry in the OpenAPI document
//! ([`openapi`]).

pub mod audit;
pub mod auth;
pub mod calibrations;
pub mod error;
pub mod events;
pub mod headers;
pub mod health;
pub mod jobs;
pub mod lease;
pub mod limits;
pub mod model;
pub mod openapi;
pub mod recordings;
pub mod replay;
pub mod scene;
pub mod static_files;
pub mod stream;
pub mod tokens;

use std::time::Instant;

use axum::Router;
use axum::http::Uri;
use tower_http::trace::{DefaultMakeSpan, DefaultOnResponse, TraceLayer};
use tracing::Level;

pub use error::{ApiError, ApiJson};

use crate::store::Store;

/// Largest request body accepted, bytes.
pub const MAX_BODY_BYTES: usize = 1 << 20;

/// What every handler can reach.
#[derive(Clone, Debug)]
pub struct AppState {
    pub store: Store,
    pub started: Instant,
    /// `"sim"` or `"serial"`.
    pub hardware: &'static str,
    pub runtime: std::sync::Arc<crate::docking::Runtime>,
    /// The control lease (who may command motion).
    pub lease: crate::docking::lease::LeaseControl,
    /// Whether a scheduler's jobs wait for the lease holder to accept them.
    pub scheduler_needs_acceptance: bool,
    /// Recordings opened for replay (see `record::sessions`; `tubedock replay`'s is pinned).
    pub replays: std::sync::Arc<crate::record::sessions::ReplaySessions>,
    /// The tokens the server honours, in memory (authentication never waits on the database).
    pub tokens: std::sync::Arc<tokens::TokenCache>,
    /// The audit writer: entries queued in memory, written in order, never lost.
    pub audit: crate::store::audit_queue::AuditQueue,
    /// Rate limits per source (without a valid token) and per token.
    pub limits: std::sync::Arc<Limits>,
    /// How long an idempotency key is remembered, ms.
    pub idempotency_ttl_ms: i64,
    /// The WebSocket stream's limits and its count of unauthenticated sockets.
    pub stream: std::sync::Arc<stream::StreamLimits>,
}

/// The server's rate limits.
#[derive(Debug)]
pub struct Limits {
    /// Per source address, for calls without a valid token.
    pub anonymous: limits::RateLimiter,
    /// Per token name, every call but the e-stop.
    pub per_token: limits::RateLimiter,
}

impl Limits {
    pub fn new(anonymous_per_s: f64, per_token_per_s: f64) -> Limits {
        Limits {
            anonymous: limits::RateLimiter::new(anonymous_per_s),
            per_token: limits::RateLimiter::new(per_token_per_s),
        }
    }
}

/// Longest request path (with its query) accepted, bytes; longer is answered 414.
pub const MAX_URI_BYTES: usize = 8192;

/// Every `/api/v1` route, each with its OpenAPI description (see [`openapi`]).
pub fn api_router() -> utoipa_axum::router::OpenApiRouter<AppState> {
    use utoipa::OpenApi;
    let v1 = utoipa_axum::router::OpenApiRouter::new()
        .merge(audit::router())
        .merge(calibrations::router())
        .merge(events::router())
        .merge(health::router())
        .merge(jobs::router())
        .merge(lease::router())
        .merge(model::router())
        .merge(openapi::router())
        .merge(recordings::router())
        .merge(replay::router())
        .merge(scene::router())
        .merge(stream::router());
    utoipa_axum::router::OpenApiRouter::with_openapi(openapi::ApiDoc::openapi()).nest("/api/v1", v1)
}

/// The whole HTTP application.
pub fn app(state: AppState) -> Router {
    let (api, _document) = api_router().split_for_parts();
    api.fallback(fallback)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY_BYTES))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            refuse_long_uris,
        ))
        .layer(axum::middleware::from_fn(headers::security_headers))
        .layer(
            TraceLayer::new_for_http()
                .make_span_with(DefaultMakeSpan::new().level(Level::INFO))
                .on_response(DefaultOnResponse::new().level(Level::INFO)),
        )
        .with_state(state)
}

/// Answers 414 to a request whose path and query exceed [`MAX_URI_BYTES`] (audited, bounded
/// like every refusal), before any route sees it.
async fn refuse_long_uris(
    axum::extract::State(state): axum::extract::State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    use axum::response::IntoResponse;
    let len = request
        .uri()
        .path_and_query()
        .map(|p| p.as_str().len())
        .unwrap_or(0);
    if len <= MAX_URI_BYTES {
        return next.run(request).await;
    }
    let source = request
        .extensions()
        .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
        .map(|c| c.0.ip().to_string())
        .unwrap_or_else(|| "unknown".into());
    let action = format!("{} {}", request.method(), request.uri().path());
    let anonymous = crate::store::audit::Actor {
        name: "anonymous".into(),
        role: None,
    };
    auth::audit_refusal(&state, &source, anonymous, &action, "414 uri_too_long").await;
    ApiError::new(
        axum::http::StatusCode::URI_TOO_LONG,
        "uri_too_long",
        format!(
            "the request's path and query are {len} bytes; at most {MAX_URI_BYTES} are accepted"
        ),
    )
    .into_response()
}

async fn method_not_allowed(
    method: axum::http::Method,
    axum::extract::OriginalUri(uri): axum::extract::OriginalUri,
) -> ApiError {
    ApiError::new(
        axum::http::StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!(
            "{method} is not served on {} (see /api/v1/openapi.json)",
            uri.path()
        ),
    )
}

/// Outside `/api/v1`: API-looking paths get the JSON 404, everything else is the viewer.
async fn fallback(uri: Uri) -> axum::response::Response {
    use axum::response::IntoResponse;
    if uri.path() == "/api" || uri.path().starts_with("/api/") {
        api_not_found(axum::extract::OriginalUri(uri))
            .await
            .into_response()
    } else {
        static_files::serve_static(uri).await
    }
}

async fn api_not_found(axum::extract::OriginalUri(uri): axum::extract::OriginalUri) -> ApiError {
    ApiError::not_found(format!("no API route {}", uri.path()))
}
