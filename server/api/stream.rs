//! `GET /api/v1/stream`: the WebSocket stream. The client's first message is
//! `{"type":"auth","token":"..."}` (browsers cannot set headers on a WebSocket); a client
//! without a valid token is told why and closed (code 4401). Then a `snapshot`; then every hub
//! message as a JSON text frame. A client that falls behind skips what it missed and is sent a
//! fresh snapshot to resynchronise; it never slows the server or other clients.
//!
//! Limits (finding 4 and 7 of issue 21; [`StreamConfig`], close codes in web/PROTOCOL.md):
//! - *Before authentication* at most [`StreamConfig::max_unauthenticated`] sockets (default 32)
//!   are open at once; over that the upgrade is refused 503 (`stream_busy`). The first message
//!   must come within [`StreamConfig::auth_timeout`] (default 2 s). Every client message, the
//!   first included, is at most [`MAX_CLIENT_MESSAGE_BYTES`] (4 KiB): the limit is on the
//!   WebSocket itself (tungstenite's frame and message sizes), so a larger frame is refused on
//!   its header, before anything is buffered. Clients send nothing else large: the viewer sends
//!   only `auth`, and pongs.
//! - *Liveness.* The server pings every [`StreamConfig::ping_interval`] (default 5 s); a client
//!   that sends nothing (no pong, no frame) for [`StreamConfig::pong_timeout`] (default 15 s)
//!   is closed with 4009, and a message that cannot be sent within
//!   [`StreamConfig::send_timeout`] (default 5 s: a client that stopped reading) drops the
//!   client. Either way its token's stream presence (the control lease's "connected") ends.
//! - *Slow consumers.* A client more than the hub's capacity ([`crate::hub::HUB_CAPACITY`],
//!   1024 messages) behind is resynchronised with a snapshot; one that lags again before it
//!   has received a message after that snapshot (its resync itself lags), or lags more than
//!   [`MAX_LAG_STRIKES`] times without keeping up for a hub's capacity of messages in
//!   between, is closed with 4008 ("too slow").

use axum::extract::State;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use tokio::sync::broadcast::error::RecvError;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::openapi::ErrorBody;
use super::{ApiError, AppState};
use crate::protocol::{ClientMessage, Event};

/// Largest message (and frame) a stream client may send, bytes.
pub const MAX_CLIENT_MESSAGE_BYTES: usize = 4096;
/// Lags (each over the hub's capacity) tolerated in a row before a client is closed (4008).
pub const MAX_LAG_STRIKES: u32 = 3;
/// Close code: the client did not keep up with the hub.
pub const CLOSE_TOO_SLOW: u16 = 4008;
/// Close code: the client sent nothing (no pong) within the pong timeout.
pub const CLOSE_UNRESPONSIVE: u16 = 4009;
/// Close code: no valid token in the first message.
pub const CLOSE_UNAUTHORIZED: u16 = 4401;

/// The stream's limits and liveness times.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamConfig {
    /// Time a new client has to send its `auth` message.
    pub auth_timeout: std::time::Duration,
    /// Sockets allowed at once before their `auth`.
    pub max_unauthenticated: usize,
    /// Time between pings.
    pub ping_interval: std::time::Duration,
    /// Time a client may send nothing before it is closed.
    pub pong_timeout: std::time::Duration,
    /// Time one message may take to send before the client is dropped.
    pub send_timeout: std::time::Duration,
}

impl Default for StreamConfig {
    fn default() -> Self {
        StreamConfig {
            auth_timeout: std::time::Duration::from_secs(2),
            max_unauthenticated: 32,
            ping_interval: std::time::Duration::from_secs(5),
            pong_timeout: std::time::Duration::from_secs(15),
            send_timeout: std::time::Duration::from_secs(5),
        }
    }
}

/// The stream's limits with the count of sockets not yet authenticated (one per server).
#[derive(Debug)]
pub struct StreamLimits {
    pub config: StreamConfig,
    unauthenticated: std::sync::atomic::AtomicUsize,
}

impl StreamLimits {
    pub fn new(config: StreamConfig) -> std::sync::Arc<StreamLimits> {
        std::sync::Arc::new(StreamLimits {
            config,
            unauthenticated: std::sync::atomic::AtomicUsize::new(0),
        })
    }

    /// A place among the unauthenticated sockets, or `None` when they are all taken.
    fn try_unauthenticated(self: &std::sync::Arc<Self>) -> Option<Unauthenticated> {
        use std::sync::atomic::Ordering;
        self.unauthenticated
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < self.config.max_unauthenticated).then_some(n + 1)
            })
            .ok()?;
        Some(Unauthenticated(self.clone()))
    }
}

/// A socket counted among the unauthenticated until dropped (once its `auth` is checked).
pub struct Unauthenticated(std::sync::Arc<StreamLimits>);

impl Drop for Unauthenticated {
    fn drop(&mut self) {
        self.0
            .unauthenticated
            .fetch_sub(1, std::sync::atomic::Ordering::AcqRel);
    }
}

/// Checks a stream upgrade and applies the stream's limits to it: a place among the
/// unauthenticated sockets (503 `stream_busy` when none is free) and the 4 KiB client message
/// size. Every stream route (live and replay sessions) upgrades through this.
pub(super) fn limit_upgrade(
    state: &AppState,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<(WebSocketUpgrade, Unauthenticated), ApiError> {
    let ws = ws.map_err(|r| {
        ApiError::new(
            r.status(),
            "not_a_websocket",
            format!("{} (this route is a WebSocket)", r.body_text()),
        )
    })?;
    let slot = state.stream.try_unauthenticated().ok_or_else(|| {
        ApiError::new(
            axum::http::StatusCode::SERVICE_UNAVAILABLE,
            "stream_busy",
            format!(
                "{} stream sockets are waiting for their auth message already; try again shortly",
                state.stream.config.max_unauthenticated
            ),
        )
    })?;
    let ws = ws
        .max_message_size(MAX_CLIENT_MESSAGE_BYTES)
        .max_frame_size(MAX_CLIENT_MESSAGE_BYTES)
        .read_buffer_size(MAX_CLIENT_MESSAGE_BYTES);
    Ok((ws, slot))
}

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
        (status = 503, description = "Too many stream sockets are waiting for their auth message", body = ErrorBody),
    )
)]
async fn upgrade(
    State(state): State<AppState>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let (ws, slot) = limit_upgrade(&state, ws)?;
    Ok(ws.on_upgrade(move |socket| serve_client(socket, state, slot)))
}

/// Waits (at most the auth timeout) for `{"type":"auth","token":"..."}`; refuses (and audits)
/// anything else. `slot` is the socket's place among the unauthenticated; it is given back
/// here, whatever the outcome.
pub(super) async fn authenticate(
    socket: &mut WebSocket,
    state: &AppState,
    slot: Unauthenticated,
) -> Option<super::auth::Caller> {
    let _slot = slot;
    let first = match tokio::time::timeout(state.stream.config.auth_timeout, socket.recv()).await {
        Ok(Some(Ok(m))) => Some(m),
        // The client left, or broke the protocol (a frame over the size limit, say).
        Ok(None) | Ok(Some(Err(_))) => return None,
        // Too late: refused like a wrong token.
        Err(_) => None,
    };
    let token = match first {
        Some(Message::Text(t)) => match serde_json::from_str::<ClientMessage>(&t) {
            Ok(ClientMessage::Auth { token }) => Some(token),
            Err(_) => None,
        },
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
        let refusal = Event::error(
            "unauthorized",
            "send {\"type\":\"auth\",\"token\":\"...\"} first with a valid token",
        );
        let send_timeout = state.stream.config.send_timeout;
        let told = send_within(
            socket,
            Message::Text(refusal.to_json().into()),
            send_timeout,
        );
        if told.await.is_ok() {
            close_with(socket, CLOSE_UNAUTHORIZED, "unauthorized", send_timeout).await;
        }
    }
    caller
}

async fn serve_client(mut socket: WebSocket, state: AppState, slot: Unauthenticated) {
    let Some(caller) = authenticate(&mut socket, &state, slot).await else {
        return;
    };
    // While this stream is open it is its token's connection (it keeps a lease alive).
    let _presence = state.lease.presence(&caller.name);
    // A revoked token's stream closes at once (the token view announces it within 200 ms).
    let tokens = state.tokens.clone();
    let name = caller.name.clone();
    let revoked = async move { tokens.revoked(&name).await };
    stream_runtime(socket, state.runtime.clone(), state.stream.config, revoked).await;
}

/// Why a stream ended (logged at debug level).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ended {
    ClientLeft,
    SendFailed,
    SendTimedOut,
    Unresponsive,
    TooSlow,
    HubClosed,
    Stopped,
}

/// Sends one message, failing when it does not go within `timeout` (a client that stopped
/// reading).
async fn send_within(
    socket: &mut WebSocket,
    message: Message,
    timeout: std::time::Duration,
) -> Result<(), Ended> {
    match tokio::time::timeout(timeout, socket.send(message)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => Err(Ended::SendFailed),
        Err(_) => Err(Ended::SendTimedOut),
    }
}

/// Time the closing handshake may take after the server's close frame.
const CLOSE_HANDSHAKE: std::time::Duration = std::time::Duration::from_secs(1);

/// Sends a close frame (bounded by `timeout`; the client may not be reading), then reads and
/// drops what the client still sends until its own close frame (at most 1 s): a socket closed
/// with unread data is reset, and a reset can destroy the close frame before the client reads
/// it, code and all.
async fn close_with(
    socket: &mut WebSocket,
    code: u16,
    reason: &'static str,
    timeout: std::time::Duration,
) {
    let frame = axum::extract::ws::CloseFrame {
        code,
        reason: reason.into(),
    };
    if send_within(socket, Message::Close(Some(frame)), timeout)
        .await
        .is_err()
    {
        return;
    }
    let _ = tokio::time::timeout(CLOSE_HANDSHAKE, async {
        while let Some(Ok(m)) = socket.recv().await {
            if matches!(m, Message::Close(_)) {
                break;
            }
        }
    })
    .await;
}

/// The stream after authentication: `runtime`'s snapshot, then its hub's messages, until the
/// client leaves, stops answering, cannot keep up (see the module's rules), or `stop` resolves
/// (then closed with 1001, going away). A replay session streams its own cell through this too.
pub(super) async fn stream_runtime(
    mut socket: WebSocket,
    runtime: std::sync::Arc<crate::docking::Runtime>,
    config: StreamConfig,
    stop: impl std::future::Future<Output = ()>,
) {
    let ended = run_stream(&mut socket, &runtime, config, stop).await;
    tracing::debug!(?ended, "stream client ended");
    match ended {
        Ended::TooSlow => {
            close_with(&mut socket, CLOSE_TOO_SLOW, "too slow", config.send_timeout).await;
        }
        Ended::Unresponsive => {
            close_with(
                &mut socket,
                CLOSE_UNRESPONSIVE,
                "no pong",
                config.send_timeout,
            )
            .await;
        }
        Ended::Stopped => close_with(&mut socket, 1001, "ended", config.send_timeout).await,
        Ended::ClientLeft | Ended::SendFailed | Ended::SendTimedOut | Ended::HubClosed => {}
    }
}

async fn run_stream(
    socket: &mut WebSocket,
    runtime: &crate::docking::Runtime,
    config: StreamConfig,
    stop: impl std::future::Future<Output = ()>,
) -> Ended {
    use tokio::time::Instant;
    let mut rx = runtime.hub.subscribe();
    let mut stop = std::pin::pin!(stop);
    let snapshot = || Message::Text(runtime.snapshot().to_json().into());
    if let Err(e) = send_within(socket, snapshot(), config.send_timeout).await {
        return e;
    }
    let mut ping =
        tokio::time::interval_at(Instant::now() + config.ping_interval, config.ping_interval);
    ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_heard = Instant::now();
    // Lazily reset: when it fires, the deadline is recomputed from the last frame heard.
    let silence = tokio::time::sleep(config.pong_timeout);
    let mut silence = std::pin::pin!(silence);
    let mut strikes: u32 = 0;
    // Messages sent since the last resync (`None` before any lag).
    let mut since_resync: Option<usize> = None;
    loop {
        tokio::select! {
            message = rx.recv() => match message {
                Ok(m) => {
                    if let Err(e) = send_within(socket, Message::Text(m.json.as_str().into()), config.send_timeout).await {
                        return e;
                    }
                    if let Some(n) = since_resync.as_mut() {
                        *n += 1;
                        if *n >= crate::hub::HUB_CAPACITY {
                            strikes = 0;
                        }
                    }
                }
                Err(RecvError::Lagged(skipped)) => {
                    strikes += 1;
                    if since_resync == Some(0) || strikes > MAX_LAG_STRIKES {
                        tracing::info!(skipped, strikes, "stream client too slow; closing it (4008)");
                        return Ended::TooSlow;
                    }
                    tracing::debug!(skipped, strikes, "stream client fell behind; resynchronising");
                    if let Err(e) = send_within(socket, snapshot(), config.send_timeout).await {
                        return e;
                    }
                    since_resync = Some(0);
                }
                Err(RecvError::Closed) => return Ended::HubClosed,
            },
            incoming = socket.recv() => match incoming {
                // Clients may send `auth` and pongs; nothing else is a command on this socket.
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return Ended::ClientLeft,
                Some(Ok(_)) => last_heard = Instant::now(),
            },
            _ = ping.tick() => {
                if let Err(e) = send_within(socket, Message::Ping(axum::body::Bytes::new()), config.send_timeout).await {
                        return e;
                    }
            }
            _ = silence.as_mut() => {
                let deadline = last_heard + config.pong_timeout;
                if Instant::now() >= deadline {
                    return Ended::Unresponsive;
                }
                silence.as_mut().reset(deadline);
            }
            _ = &mut stop => return Ended::Stopped,
        }
    }
}
