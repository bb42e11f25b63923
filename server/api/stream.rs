//! `GET /api/v1/stream`: the WebSocket stream. On connect a `snapshot`; then every hub
//! message as a JSON text frame. A client that falls behind skips what it missed and is sent a
//! fresh snapshot to resynchronise; it never slows the server or other clients.

use axum::Router;
use axum::extract::State;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use axum::routing::get;
use tokio::sync::broadcast::error::RecvError;

use super::AppState;

pub fn router() -> Router<AppState> {
    Router::new().route("/stream", get(upgrade))
}

async fn upgrade(State(state): State<AppState>, ws: WebSocketUpgrade) -> Response {
    ws.on_upgrade(move |socket| serve_client(socket, state))
}

async fn serve_client(mut socket: WebSocket, state: AppState) {
    let runtime = state.runtime.clone();
    let mut rx = runtime.hub.subscribe();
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
        }
    }
}
