//! `GET /api/v1/stream`: the WebSocket stream. The client's first message is
//! `{"type":"auth","token":"..."}` (browsers cannot set headers on a WebSocket); a client
//! without a valid token is told why and closed (code 4401). Then a `snapshot`; then every hub
//! message as a JSON text frame. A client that falls behind skips what it missed and is sent a
//! fresh snapshot to resynchronise; it never slows the server or other clients.

use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use tokio::sync::broadcast::error::RecvError;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::openapi::ErrorBody;
use super::{ApiError, AppState};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new().routes(routes!(upgrade))
}

/// The live stream (WebSocket): send `{"type":"auth","token":"..."}` first; then a `snapshot`
/// and every message of web/PROTOCOL.md. A client without a valid token is closed with 4401.
/// An open stream is its token's connection for the control lease.
#[utoipa::path(
    get,
    path = "/stream",
    operation_id = "stream",
    tag = "viewer",
    security(()),
    responses(
        (status = 101, description = "Switching to the WebSocket protocol"),
        (status = 400, description = "Not a WebSocket upgrade request", body = ErrorBody),
        (status = 426, description = "The connection cannot be upgraded", body = ErrorBody),
    )
)]
async fn upgrade(
    State(state): State<AppState>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let ws = ws.map_err(|r| {
        ApiError::new(
            r.status(),
            "not_a_websocket",
            format!("{} (this route is a WebSocket)", r.body_text()),
        )
    })?;
    Ok(ws.on_upgrade(move |socket| serve_client(socket, state)))
}

/// How long a new stream client has to send its token.
const AUTH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

/// Waits for `{"type":"auth","token":"..."}`; refuses (and audits) anything else.
pub(super) async fn authenticate(
    socket: &mut WebSocket,
    state: &AppState,
) -> Option<super::auth::Caller> {
    let first = tokio::time::timeout(AUTH_TIMEOUT, socket.recv())
        .await
        .ok()??
        .ok()?;
    let token = match first {
        Message::Text(t) => serde_json::from_str::<serde_json::Value>(&t)
            .ok()
            .filter(|v| v["type"] == "auth")
            .and_then(|v| v["token"].as_str().map(str::to_string)),
        _ => None,
    };
    let caller = match token {
        Some(t) => super::auth::verify_token(state, &t).await,
        None => None,
    };
    if caller.is_none() {
        let anonymous = crate::store::audit::Actor {
            name: "anonymous".into(),
            role: None,
        };
        super::auth::audit_refusal(
            state,
            "stream",
            anonymous,
            "GET /api/v1/stream",
            "401 no valid token",
        )
        .await;
        let refusal = serde_json::json!({"type": "error", "error": {"code": "unauthorized",
            "message": "send {\"type\":\"auth\",\"token\":\"...\"} first with a valid token"}});
        let _ = socket.send(Message::Text(refusal.to_string().into())).await;
        let _ = socket
            .send(Message::Close(Some(axum::extract::ws::CloseFrame {
                code: 4401,
                reason: "unauthorized".into(),
            })))
            .await;
    }
    caller
}

async fn serve_client(mut socket: WebSocket, state: AppState) {
    let Some(caller) = authenticate(&mut socket, &state).await else {
        return;
    };
    // While this stream is open it is its token's connection (it keeps a lease alive).
    let _presence = state.lease.presence(&caller.name);
    // A revoked token's stream closes at once (the token view announces it within 200 ms).
    let tokens = state.tokens.clone();
    let name = caller.name.clone();
    let revoked = async move { tokens.revoked(&name).await };
    stream_runtime(socket, state.runtime.clone(), revoked).await;
}

/// The stream after authentication: `runtime`'s snapshot, then its hub's messages, until the
/// client leaves or `stop` resolves (then closed with 1001, going away: a replay session
/// ended, or the stream's token was revoked). A replay session
/// streams its own cell through this too.
pub(super) async fn stream_runtime(
    mut socket: WebSocket,
    runtime: std::sync::Arc<crate::docking::Runtime>,
    stop: impl std::future::Future<Output = ()>,
) {
    let mut rx = runtime.hub.subscribe();
    let mut stop = std::pin::pin!(stop);
    if socket
        .send(Message::Text(runtime.snapshot().to_string().into()))
        .await
        .is_err()
    {
        return;
    }
    loop {
        tokio::select! {
            message = rx.recv() => match message {
                Ok(m) => {
                    if socket.send(Message::Text(m.to_string().into())).await.is_err() {
                        return;
                    }
                }
                Err(RecvError::Lagged(skipped)) => {
                    tracing::debug!(skipped, "stream client fell behind; resynchronising");
                    if socket.send(Message::Text(runtime.snapshot().to_string().into())).await.is_err() {
                        return;
                    }
                }
                Err(RecvError::Closed) => return,
            },
            incoming = socket.recv() => match incoming {
                // Clients may send `auth` and pings; nothing else is a command on this socket.
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(_)) => {}
            },
            _ = &mut stop => {
                let _ = socket
                    .send(Message::Close(Some(axum::extract::ws::CloseFrame {
                        code: 1001,
                        reason: "ended".into(),
                    })))
                    .await;
                return;
            }
        }
    }
}
