//! The API's description: an OpenAPI 3.1 document generated from the code (utoipa) — every
//! route is registered through `utoipa_axum::routes!`, so a handler is served only if its
//! `#[utoipa::path]` (method, path, parameters, body, every status it answers) is in the
//! document — served at `GET /api/v1/openapi.json`, and a page that renders it for people at
//! `GET /api/v1/docs` (plain HTML and script embedded in the binary, nothing loaded from
//! elsewhere). Both are public: they describe the program, not the plant.

use std::sync::OnceLock;

use axum::http::header;
use axum::response::IntoResponse;
use serde::Serialize;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityRequirement, SecurityScheme};
use utoipa::{Modify, OpenApi, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;

/// The error shape of every refusal (DESIGN.md): `{"error":{"code":"...","message":"..."}}`.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// A stable machine-readable code: `unauthorized`, `forbidden`, `not_found`,
    /// `invalid_field`, `malformed_json`, `lease_held`, ...
    pub code: String,
    /// What was wrong, naming the field or the reason, for a person to act on.
    pub message: String,
}

/// A JSON object whose fields the route's description gives in prose (documents assembled
/// from stored JSON: recordings, calibrations).
#[derive(Debug, Serialize, ToSchema)]
#[serde(transparent)]
#[schema(value_type = Object)]
pub struct JsonObject(pub serde_json::Value);

/// The document's fixed parts; the paths and schemas come from the routers.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "tubedock API",
        description = "Plant scheduling systems and operator consoles: jobs, the tubesheet model, \
the audit log, e-stop and the control lease. Every route but `/health`, `/openapi.json` and \
`/docs` needs `Authorization: Bearer <token>` (`tubedock token create`). Roles, each including \
the ones before it: viewer (read everything), scheduler (submit and cancel jobs; its jobs wait \
for an operator to accept them), operator (motion under the control lease, e-stop, accept), \
admin. Errors are `{\"error\":{\"code\",\"message\"}}`."
    ),
    modifiers(&BearerAuth),
    // A job's params and results are described by kind (`protocol::job::params_schema`,
    // `result_schema`), which refer to these by name.
    components(schemas(
        ErrorBody,
        ErrorDetail,
        crate::protocol::job::MoveParams,
        crate::protocol::job::SiteParams,
        crate::protocol::job::CalibrateParams,
        crate::protocol::job::NoParams,
        crate::protocol::job::DockReport,
        crate::protocol::job::Stats,
        crate::protocol::job::JointsResult,
        crate::protocol::job::CalibrationResult,
    )),
    tags(
        (name = "system", description = "Health and this description"),
        (name = "jobs", description = "Submitting and following jobs; e-stop"),
        (name = "lease", description = "The control lease: one operator commands motion at a time"),
        (name = "model", description = "The tubesheet model, read-only"),
        (name = "audit", description = "Who did what, and what was refused"),
        (name = "calibrations", description = "Camera calibrations: stored, listed, activated"),
        (name = "recordings", description = "The MCAP recordings of every run"),
        (name = "events", description = "The stream's messages as Server-Sent Events, for plant systems"),
        (name = "viewer", description = "What the browser viewer reads")
    )
)]
pub struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "An API token from `tubedock token create --role ROLE --name NAME`",
                    ))
                    .build(),
            ),
        );
        openapi.security = Some(vec![SecurityRequirement::new(
            "bearer",
            Vec::<String>::new(),
        )]);
    }
}

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(openapi_json))
        .routes(routes!(docs_page))
}

/// The document, built once from the routers.
pub fn document() -> &'static utoipa::openapi::OpenApi {
    static DOC: OnceLock<utoipa::openapi::OpenApi> = OnceLock::new();
    DOC.get_or_init(|| super::api_router().into_openapi())
}

fn document_json() -> &'static str {
    static JSON: OnceLock<String> = OnceLock::new();
    JSON.get_or_init(|| {
        document()
            .to_json()
            .unwrap_or_else(|e| format!("{{\"error\":\"cannot serialise the document: {e}\"}}"))
    })
}

/// The OpenAPI 3.1 document of this API.
#[utoipa::path(
    get,
    path = "/openapi.json",
    tag = "system",
    security(()),
    responses((status = 200, description = "The OpenAPI 3.1 document", body = serde_json::Value))
)]
async fn openapi_json() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        document_json(),
    )
}

/// The API's documentation for people: a page rendering the OpenAPI document.
#[utoipa::path(
    get,
    path = "/docs",
    tag = "system",
    security(()),
    responses((status = 200, description = "An HTML page", body = String, content_type = "text/html"))
)]
async fn docs_page() -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; connect-src 'self'",
            ),
        ],
        include_str!("docs.html"),
    )
}
