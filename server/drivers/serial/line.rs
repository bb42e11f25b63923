//! One serial line to one device (`docs/protocols/framing.md`), shared by the arm's and the
//! triad's drivers: one task owns the port; every frame sent takes its `seq` from one counter
//! and is matched to its answer; a heartbeat goes out at the device's period; an urgent frame
//! (the arm's e-stop) goes out before anything queued.
//!
//! The line is **up** once the device has answered `IDENTIFY` on it. It goes **down**, failing
//! every command waiting with the reason, when the port closes or fails (a pulled cable), the
//! device sends nothing for [`LineConfig::silence`] (it stopped answering), sends bytes that
//! are not frames or frames that fail their CRC, answers a command late or out of order, or
//! sends a frame of another device. The device layer hears of it ([`LineEvent::Failed`]) and
//! fails its own waiters (a motion) with the same reason. A line opened from a path is then
//! reopened every [`LineConfig::reconnect_every`] until the device answers again
//! ([`LineEvent::Up`]); nothing is resent and nothing resumes by itself.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;

use super::frame::{Decoder, Frame, FrameError, encode};
use super::messages::{Identity, decode_identity, kind};
use crate::drivers::{DeviceStatus, DriverError, LinkState};

/// A byte stream to a device: a `tokio-serial` port, a pty's end, or any pipe in tests.
pub trait Port: AsyncRead + AsyncWrite + Send + Unpin {}
impl<T: AsyncRead + AsyncWrite + Send + Unpin> Port for T {}

/// Where the line's port comes from.
pub enum Opener {
    /// A port already open, used once: when it fails the line stays down.
    Once(Box<dyn Port>),
    /// A device path (`/dev/ttyUSB0`, a stable `/dev/serial/by-id/…` link, an emulator's
    /// `DIR/arm`), opened at `baud` 8N1 and reopened after every failure.
    Path { path: PathBuf, baud: u32 },
}

impl std::fmt::Display for Opener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Opener::Once(_) => write!(f, "a port given open"),
            Opener::Path { path, baud } => write!(f, "{} at {baud} baud", path.display()),
        }
    }
}

/// Opens a serial device by path (8 data bits, no parity, one stop bit, no flow control) and
/// drops what its buffers hold from before (a device's answers to a host that has gone).
pub fn open_path(path: &std::path::Path, baud: u32) -> std::io::Result<Box<dyn Port>> {
    use tokio_serial::{SerialPort, SerialPortBuilderExt};
    let port = tokio_serial::new(path.to_string_lossy(), baud)
        .data_bits(tokio_serial::DataBits::Eight)
        .parity(tokio_serial::Parity::None)
        .stop_bits(tokio_serial::StopBits::One)
        .flow_control(tokio_serial::FlowControl::None)
        .open_native_async()
        .map_err(std::io::Error::other)?;
    port.clear(tokio_serial::ClearBuffer::All)
        .map_err(std::io::Error::other)?;
    Ok(Box::new(port))
}

/// The runtime the lines opened by path run on: one thread, started on first use; `None`
/// (the caller's runtime is used) if it cannot be started.
fn serial_runtime() -> Option<tokio::runtime::Handle> {
    static RUNTIME: std::sync::OnceLock<Option<tokio::runtime::Handle>> =
        std::sync::OnceLock::new();
    RUNTIME
        .get_or_init(|| {
            let (tx, rx) = std::sync::mpsc::channel();
            let started = std::thread::Builder::new()
                .name("tubedock-serial".into())
                .spawn(move || {
                    let runtime = match tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                    {
                        Ok(r) => r,
                        Err(e) => {
                            tracing::error!(error = %e, "cannot start the serial lines' runtime");
                            let _ = tx.send(None);
                            return;
                        }
                    };
                    let _ = tx.send(Some(runtime.handle().clone()));
                    runtime.block_on(std::future::pending::<()>());
                });
            match started {
                Ok(_) => rx.recv().ok().flatten(),
                Err(e) => {
                    tracing::error!(error = %e, "cannot start the serial lines' thread");
                    None
                }
            }
        })
        .clone()
}

/// A device's line timing (its protocol document states them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineConfig {
    /// `arm` or `triad`: named in every reason.
    pub device: &'static str,
    /// The frame id the device answers with.
    pub id: u8,
    pub heartbeat: Duration,
    /// How long a command waits for its answer.
    pub reply_timeout: Duration,
    /// Nothing from the device for this long: it has stopped answering, the line is down.
    pub silence: Duration,
    pub reconnect_every: Duration,
    /// A frame kind sent, when the line fails, before the port closes, in case the device can
    /// still hear it: the arm's `ESTOP` (the watchdog is its second line).
    pub last_words: Option<u8>,
}

/// What the line tells its device layer.
#[derive(Debug, Clone, PartialEq)]
pub enum LineEvent {
    /// An unsolicited frame (kind 0xA0 and up).
    Frame(Frame),
    /// The device answered `IDENTIFY` on a (re)opened line.
    Up(Identity),
    /// The line was up and has failed: every command waiting failed with this reason.
    Failed(String),
}

/// Hears a line's events.
pub type Listener = Arc<dyn Fn(LineEvent) + Send + Sync>;
type Answer = oneshot::Sender<Result<Frame, DriverError>>;

/// A frame to send; `answer` hears its reply (or why there is none).
struct Outgoing {
    frame: Frame,
    answer: Option<Answer>,
    /// How long the answer may take (`MEASURE` waits longer than the rest).
    timeout: Duration,
}

/// Link state as the line holds it.
#[derive(Debug, Clone, PartialEq)]
enum State {
    /// Opened; waiting for the device to answer `IDENTIFY`.
    Connecting,
    Up,
    Down(String),
}

struct Counters {
    errors: BTreeMap<String, u64>,
    last_frame: Option<Instant>,
}

/// The line to one device. Its task holds it while serving: [`Line::close`] ends it (the
/// drivers do when they are dropped) and closes the port.
pub struct Line {
    config: LineConfig,
    tx: mpsc::UnboundedSender<Outgoing>,
    urgent: mpsc::UnboundedSender<Frame>,
    seq: AtomicU8,
    state: watch::Sender<State>,
    counters: Mutex<Counters>,
    task: Mutex<Option<tokio::task::JoinHandle<()>>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Line {
    /// Starts the line's task; `listener` hears unsolicited frames and the link's changes.
    pub fn start(opener: Opener, config: LineConfig, listener: Listener) -> Arc<Line> {
        let (line, run) = Line::prepare(config);
        run(opener, listener);
        line
    }

    /// The line, and what starts its task: for a device layer that must hold the line before
    /// the first event reaches its listener.
    pub fn prepare(config: LineConfig) -> (Arc<Line>, impl FnOnce(Opener, Listener)) {
        let (tx, rx) = mpsc::unbounded_channel();
        let (urgent, urgent_rx) = mpsc::unbounded_channel();
        let line = Arc::new(Line {
            config,
            tx,
            urgent,
            seq: AtomicU8::new(0),
            state: watch::channel(State::Down("not opened yet".into())).0,
            counters: Mutex::new(Counters {
                errors: BTreeMap::new(),
                last_frame: None,
            }),
            task: Mutex::new(None),
        });
        let held = line.clone();
        let run = move |opener: Opener, listener: Listener| {
            // A device's line (its heartbeat, its silence rule) must not wait behind the
            // server's other work: lines opened by path run on a thread of their own. A port
            // given open stays with the runtime it was made on.
            let on = match (&opener, serial_runtime()) {
                (Opener::Path { .. }, Some(handle)) => handle,
                _ => tokio::runtime::Handle::current(),
            };
            let task = on.spawn(supervise(
                Arc::downgrade(&held),
                opener,
                listener,
                rx,
                urgent_rx,
            ));
            *lock(&held.task) = Some(task);
        };
        (line, run)
    }

    /// Ends the line's task: the port closes, nothing more is sent (the arm's controller then
    /// stops the arm by its watchdog).
    pub fn close(&self) {
        if let Some(t) = lock(&self.task).take() {
            t.abort();
        }
        self.state
            .send_replace(State::Down("closed by the host".into()));
    }

    /// Waits until the line is up (`Ok`) or, having been opened, fails (`Err` with why); at
    /// most `limit`.
    pub async fn wait_up(&self, limit: Duration) -> Result<(), DriverError> {
        let mut state = self.state.subscribe();
        let waited = tokio::time::timeout(limit, async {
            loop {
                let now = state.borrow_and_update().clone();
                match now {
                    State::Up => return Ok(()),
                    State::Down(why) if why != "not opened yet" => {
                        return Err(DriverError::Io(why));
                    }
                    _ => {}
                }
                if state.changed().await.is_err() {
                    return Err(DriverError::Io("the line's task ended".into()));
                }
            }
        })
        .await;
        waited.unwrap_or(Err(DriverError::Timeout {
            seconds: limit.as_secs_f64(),
        }))
    }

    /// Sends `frame` (its `seq` is assigned here) and waits for its answer; a timed-out
    /// command is sent again, with a new `seq`, `retries` times.
    pub async fn ask(
        &self,
        frame: Frame,
        timeout: Duration,
        retries: usize,
    ) -> Result<Frame, DriverError> {
        let mut tries = 0;
        loop {
            match self.ask_once(frame.clone(), timeout).await {
                Err(DriverError::Timeout { .. }) if tries < retries => tries += 1,
                answer => return answer,
            }
        }
    }

    async fn ask_once(&self, frame: Frame, timeout: Duration) -> Result<Frame, DriverError> {
        if let State::Down(why) = &*self.state.borrow() {
            return Err(DriverError::Io(why.clone()));
        }
        if *self.state.borrow() == State::Connecting && frame.kind != kind::IDENTIFY {
            return Err(DriverError::Io(format!(
                "the {}'s line is connecting",
                self.config.device
            )));
        }
        let (w, answer) = oneshot::channel();
        let sent = self.tx.send(Outgoing {
            frame,
            answer: Some(w),
            timeout,
        });
        if sent.is_err() {
            return Err(DriverError::Io("the line's task ended".into()));
        }
        answer
            .await
            .unwrap_or_else(|_| Err(DriverError::Io("the line's task ended".into())))
    }

    /// Sends `frame` in order without waiting for its answer (which is still checked).
    pub fn send(&self, frame: Frame) {
        let _ = self.tx.send(Outgoing {
            frame,
            answer: None,
            timeout: self.config.reply_timeout,
        });
    }

    /// Sends `frame` before everything queued (the e-stop).
    pub fn send_urgent(&self, frame: Frame) {
        let _ = self.urgent.send(frame);
    }

    /// Whether the line is up.
    pub fn is_up(&self) -> bool {
        *self.state.borrow() == State::Up
    }

    /// Why the line is not up (`None` while it is).
    pub fn down_reason(&self) -> Option<String> {
        match &*self.state.borrow() {
            State::Up => None,
            State::Connecting => Some(format!("the {} is not answering yet", self.config.device)),
            State::Down(why) => Some(why.clone()),
        }
    }

    /// The link and its counters, as `/health` shows them.
    pub fn status(&self) -> DeviceStatus {
        let c = lock(&self.counters);
        DeviceStatus {
            link: if self.is_up() {
                LinkState::Up
            } else {
                LinkState::Down
            },
            why: self.down_reason(),
            last_frame_age_ms: c.last_frame.map(|t| t.elapsed().as_millis() as u64),
            errors: c.errors.clone(),
        }
    }

    fn count(&self, what: &str, n: u64) {
        if n > 0 {
            *lock(&self.counters).errors.entry(what.into()).or_default() += n;
        }
    }

    fn next_seq(&self) -> u8 {
        self.seq.fetch_add(1, Ordering::Relaxed)
    }
}

/// Opens the line, serves it until it fails, and opens it again (a path) or stays down.
async fn supervise(
    line: std::sync::Weak<Line>,
    opener: Opener,
    listener: Listener,
    mut rx: mpsc::UnboundedReceiver<Outgoing>,
    mut urgent: mpsc::UnboundedReceiver<Frame>,
) {
    let (mut once, path) = match opener {
        Opener::Once(port) => (Some(port), None),
        Opener::Path { path, baud } => (None, Some((path, baud))),
    };
    loop {
        let Some(l) = line.upgrade() else { return };
        let device = l.config.device;
        // Nothing asked while the line was down goes out on the new one.
        while let Ok(o) = rx.try_recv() {
            if let Some(a) = o.answer {
                let _ = a.send(Err(DriverError::Io(format!("the {device}'s line is down"))));
            }
        }
        while urgent.try_recv().is_ok() {}
        let port = match (once.take(), &path) {
            (Some(port), _) => Ok(port),
            (None, Some((path, baud))) => open_path(path, *baud)
                .map_err(|e| format!("cannot open the {device}'s line {}: {e}", path.display())),
            (None, None) => return,
        };
        let failed = match port {
            Ok(port) => {
                l.state.send_replace(State::Connecting);
                let (reason, waiting) = serve(&l, port, &listener, &mut rx, &mut urgent).await;
                let was_up = *l.state.borrow() == State::Up;
                l.state.send_replace(State::Down(reason.clone()));
                l.count("disconnects", 1);
                // The device layer hears of it (and tells the runtime, which reads the job
                // running) before any command waiting fails and lets that job end.
                if was_up {
                    tracing::error!(device, reason, "a device's line is down");
                    listener(LineEvent::Failed(reason.clone()));
                }
                for a in waiting {
                    let _ = a.send(Err(DriverError::Io(reason.clone())));
                }
                reason
            }
            Err(reason) => {
                l.state.send_replace(State::Down(reason.clone()));
                reason
            }
        };
        // While down every command is refused at once: what was queued fails now too.
        while let Ok(o) = rx.try_recv() {
            if let Some(a) = o.answer {
                let _ = a.send(Err(DriverError::Io(failed.clone())));
            }
        }
        let every = l.config.reconnect_every;
        drop(l);
        if path.is_none() {
            return;
        }
        tokio::time::sleep(every).await;
    }
}

/// A frame sent and not yet answered.
struct Pending {
    seq: u8,
    kind: u8,
    /// Order of sending on this line.
    order: u64,
    deadline: Instant,
    answer: Option<Answer>,
}

/// How often the task looks for answers past their time and for a silent device.
const CHECK: Duration = Duration::from_millis(5);

/// Serves one open port until it fails; returns why, and the commands still waiting for an
/// answer (the caller fails them).
async fn serve(
    line: &Line,
    mut port: Box<dyn Port>,
    listener: &Listener,
    rx: &mut mpsc::UnboundedReceiver<Outgoing>,
    urgent: &mut mpsc::UnboundedReceiver<Frame>,
) -> (String, Vec<Answer>) {
    let config = line.config;
    let device = config.device;
    let mut decoder = Decoder::new();
    let mut buf = vec![0u8; 4096];
    let mut pending: VecDeque<Pending> = VecDeque::new();
    // Sequence numbers of commands whose answer did not come in time: one arriving later is
    // an answer out of its order.
    let mut expired: VecDeque<u8> = VecDeque::new();
    let mut sent_count: u64 = 0;
    let mut answered_up_to: u64 = 0;
    let mut heartbeat = tokio::time::interval(config.heartbeat);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut check = tokio::time::interval(CHECK);
    check.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_heard = Instant::now();
    let mut good_frames = 0u64;
    let mut garbage_seen = 0u64;
    // The first thing on a new line: who is there.
    let (hello_tx, mut hello) = oneshot::channel();
    let mut queue: VecDeque<Outgoing> = VecDeque::from([Outgoing {
        frame: Frame {
            id: config.id,
            kind: kind::IDENTIFY,
            seq: 0,
            params: Vec::new(),
        },
        answer: Some(hello_tx),
        timeout: config.reply_timeout,
    }]);
    let mut hello_tries = 0;
    let reason = 'line: loop {
        if let Some(mut o) = queue.pop_front() {
            o.frame.seq = line.next_seq();
            let bytes = match encode(&o.frame) {
                Ok(b) => b,
                Err(e) => {
                    if let Some(a) = o.answer {
                        let _ = a.send(Err(DriverError::Protocol(e.to_string())));
                    }
                    continue;
                }
            };
            sent_count += 1;
            pending.push_back(Pending {
                seq: o.frame.seq,
                kind: o.frame.kind,
                order: sent_count,
                deadline: Instant::now() + o.timeout,
                answer: o.answer,
            });
            if let Err(e) = port.write_all(&bytes).await {
                break format!("the {device}'s line failed: {e}");
            }
            continue;
        }
        // In this order: the e-stop first; what arrived before the silence check, so that a task
        // that was not scheduled for a while reads what waits for it before it judges the
        // device silent.
        tokio::select! {
            biased;
            Some(f) = urgent.recv() => queue.push_front(Outgoing {
                frame: f,
                answer: None,
                timeout: config.reply_timeout,
            }),
            Some(o) = rx.recv() => queue.push_back(o),
            _ = heartbeat.tick(), if *line.state.borrow() == State::Up => {
                queue.push_back(Outgoing {
                    frame: Frame { id: config.id, kind: kind::HEARTBEAT, seq: 0, params: Vec::new() },
                    answer: None,
                    timeout: config.reply_timeout,
                });
            }
            hello_answer = &mut hello, if *line.state.borrow() == State::Connecting => {
                match hello_answer {
                    Ok(Ok(f)) => match decode_identity(f.kind, &f.params) {
                        Ok(identity) => {
                            line.state.send_replace(State::Up);
                            tracing::info!(device, ?identity, "a device's line is up");
                            listener(LineEvent::Up(identity));
                        }
                        Err(e) => break format!("the {device} answered IDENTIFY with something else: {e}"),
                    },
                    Ok(Err(DriverError::Timeout { .. })) if hello_tries < 2 => {
                        hello_tries += 1;
                        let (tx, rx) = oneshot::channel();
                        hello = rx;
                        queue.push_back(Outgoing {
                            frame: Frame { id: config.id, kind: kind::IDENTIFY, seq: 0, params: Vec::new() },
                            answer: Some(tx),
                            timeout: config.reply_timeout,
                        });
                    }
                    Ok(Err(e)) => break format!("the {device} does not answer IDENTIFY: {e}"),
                    Err(_) => break format!("the {device}'s IDENTIFY was dropped"),
                }
            }
            read = port.read(&mut buf) => {
                let n = match read {
                    Ok(0) => break format!("the {device}'s line closed (EOF: the cable or the device is gone)"),
                    Ok(n) => n,
                    Err(e) => break format!("the {device}'s line failed: {e}"),
                };
                decoder.push(&buf[..n]);
                loop {
                    let r = decoder.next_frame();
                    // Bytes dropped on the way to this frame (or to the end of what arrived).
                    let garbage = decoder.stats().garbage_bytes - garbage_seen;
                    garbage_seen += garbage;
                    line.count("garbage", garbage);
                    // Bytes left over from before the line was opened are tolerated; after
                    // the device's first frame, bytes outside frames mean a corrupt line.
                    if garbage > 0 && good_frames > 0 {
                        break 'line format!("the {device} sent {garbage} bytes that are not frames");
                    }
                    let Some(r) = r else { break };
                    let f = match r {
                        Ok(f) => f,
                        Err(e) => {
                            let what = match e { FrameError::BadCrc { .. } => "crc", FrameError::BadLength { .. } => "bad_length" };
                            line.count(what, 1);
                            break 'line format!("the {device} sent a bad frame: {e}");
                        }
                    };
                    last_heard = Instant::now();
                    lock(&line.counters).last_frame = Some(last_heard);
                    good_frames += 1;
                    if f.id != config.id {
                        line.count("foreign", 1);
                        break 'line format!("a frame from device {:#04x} arrived on the {device}'s line", f.id);
                    }
                    if f.kind >= 0xA0 {
                        listener(LineEvent::Frame(f));
                        continue;
                    }
                    match pending.iter().position(|p| p.seq == f.seq) {
                        Some(i) => {
                            let Some(p) = pending.remove(i) else { continue };
                            if p.order < answered_up_to {
                                line.count("out_of_order", 1);
                                break 'line format!("the {device} answered seq {} after a command sent later", f.seq);
                            }
                            // The e-stop is answered ahead of what was queued before it (it
                            // overtakes them by design): its answer says nothing of order.
                            if p.kind != kind::ESTOP {
                                answered_up_to = p.order;
                            }
                            if let Some(a) = p.answer {
                                let _ = a.send(Ok(f));
                            }
                        }
                        // Before the device has said who it is, an answer to no command is
                        // one to a host that was here before: counted, not a fault.
                        None if *line.state.borrow() == State::Connecting => {
                            line.count("unmatched", 1);
                        }
                        None => {
                            line.count("unmatched", 1);
                            if expired.contains(&f.seq) {
                                break 'line format!("the {device} answered seq {} after its {} ms", f.seq, config.reply_timeout.as_millis());
                            }
                            break 'line format!("the {device} answered seq {}, which no command waits for", f.seq);
                        }
                    }
                }
            }
            _ = check.tick() => {
                let now = Instant::now();
                while let Some(i) = pending.iter().position(|p| p.deadline <= now) {
                    let Some(p) = pending.remove(i) else { break };
                    line.count("timeouts", 1);
                    expired.push_back(p.seq);
                    if expired.len() > 32 {
                        expired.pop_front();
                    }
                    if let Some(a) = p.answer {
                        let _ = a.send(Err(DriverError::Timeout { seconds: config.reply_timeout.as_secs_f64() }));
                    }
                }
                if now.duration_since(last_heard) > config.silence {
                    break format!(
                        "the {device} has sent nothing for {} ms",
                        config.silence.as_millis()
                    );
                }
            }
        }
    };
    if let Some(kind) = config.last_words {
        let frame = Frame {
            id: config.id,
            kind,
            seq: line.next_seq(),
            params: Vec::new(),
        };
        if let Ok(bytes) = encode(&frame) {
            let _ = tokio::time::timeout(config.reply_timeout, port.write_all(&bytes)).await;
        }
    }
    let waiting = pending
        .into_iter()
        .filter_map(|p| p.answer)
        .chain(queue.into_iter().filter_map(|o| o.answer))
        .collect();
    (reason, waiting)
}
