//! The arm over a serial line (`docs/protocols/arm.md`), behind the [`Arm`] trait: one task
//! owns the port; commands are numbered and matched to their replies; a heartbeat goes out
//! every [`HEARTBEAT`]; the e-stop has a path of its own that the task serves before anything
//! queued, so it never waits behind a motion's segments.
//!
//! When the line fails (EOF, an I/O error) every command waiting and the motion running fail
//! with that reason, and the driver reports the link down ([`SerialArm::link`]). Reconnection
//! is not built yet (issue 17).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, AtomicU16, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot, watch};

use super::frame::{Decoder, Frame, encode};
use super::messages::{
    ArmCommand, ArmMessage, Ending, Identity, Joints, MAX_SEGMENTS_PER_FRAME, segments_of,
};
use crate::drivers::{Arm, BoxFuture, DriverError, JointState, MotionOutcome};
use crate::engine::planning::trajectory::TimedTrajectory;

/// How often the host tells the controller it is alive (its watchdog is 100 ms).
pub const HEARTBEAT: Duration = Duration::from_millis(25);

/// How long a command waits for its answer.
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(50);

/// How many times a command whose repeat is harmless (the queries, the heartbeat,
/// `MOVE_START`) is sent again, with a new sequence number, when its answer does not come.
pub const RETRIES: usize = 2;

/// The line's state, as `/health` will show it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Link {
    Up,
    /// Down, and why.
    Down(String),
}

type Waiters<K> = Mutex<HashMap<K, oneshot::Sender<Result<ArmMessage, DriverError>>>>;

struct Shared {
    /// Frames to send, in order.
    tx: mpsc::UnboundedSender<Frame>,
    /// E-stops, served before `tx`.
    urgent: mpsc::UnboundedSender<()>,
    states: watch::Sender<JointState>,
    replies: Waiters<u8>,
    motions: Waiters<u16>,
    seq: AtomicU8,
    motion: AtomicU16,
    link: watch::Sender<Link>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    /// Fails every waiter with `reason`: the line is gone.
    fn fail_all(&self, reason: &str) {
        let err = || DriverError::Io(reason.to_string());
        for (_, w) in lock(&self.replies).drain() {
            let _ = w.send(Err(err()));
        }
        for (_, w) in lock(&self.motions).drain() {
            let _ = w.send(Err(err()));
        }
        self.link.send_replace(Link::Down(reason.to_string()));
    }

    fn dispatch(&self, f: Frame) {
        let m = match ArmMessage::decode(f.kind, &f.params) {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(error = %e, "the arm sent a frame that does not read");
                return;
            }
        };
        match &m {
            ArmMessage::Status(s) | ArmMessage::State(s) => {
                self.states.send_replace(JointState {
                    t_s: s.t_s,
                    joints: s.joints,
                    moving: s.moving,
                });
            }
            _ => {}
        }
        match m {
            ArmMessage::Status(_) => {}
            ArmMessage::MotionDone { motion, .. } => {
                if let Some(w) = lock(&self.motions).remove(&motion) {
                    let _ = w.send(Ok(m));
                }
            }
            ArmMessage::Fault { .. } | ArmMessage::Limit { .. } => {
                tracing::error!(message = ?m, "the arm reports a fault");
            }
            reply => {
                if let Some(w) = lock(&self.replies).remove(&f.seq) {
                    let _ = w.send(Ok(reply));
                }
            }
        }
    }
}

/// The arm controller on a serial line.
pub struct SerialArm {
    shared: Arc<Shared>,
    limits: (Joints, Joints),
    identity: Identity,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for SerialArm {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl SerialArm {
    /// Takes the line, asks the controller who it is, its limits and its state.
    pub async fn connect<P>(port: P) -> Result<SerialArm, DriverError>
    where
        P: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let (tx, rx) = mpsc::unbounded_channel();
        let (urgent, urgent_rx) = mpsc::unbounded_channel();
        let (states, _) = watch::channel(JointState {
            t_s: 0.0,
            joints: [0.0; 6],
            moving: false,
        });
        let shared = Arc::new(Shared {
            tx,
            urgent,
            states,
            replies: Mutex::new(HashMap::new()),
            motions: Mutex::new(HashMap::new()),
            seq: AtomicU8::new(0),
            motion: AtomicU16::new(1),
            link: watch::channel(Link::Up).0,
        });
        let task = tokio::spawn(run(port, shared.clone(), rx, urgent_rx));
        let mut arm = SerialArm {
            shared,
            limits: ([0.0; 6], [0.0; 6]),
            identity: Identity {
                vendor: String::new(),
                model: String::new(),
                firmware: String::new(),
                protocol: 0,
            },
            task,
        };
        match arm.ask(ArmCommand::Identify).await? {
            ArmMessage::Identity(i) => arm.identity = i,
            other => return Err(unexpected("IDENTIFY", &other)),
        }
        match arm.ask(ArmCommand::ReadLimits).await? {
            ArmMessage::Limits { speed, accel } => arm.limits = (speed, accel),
            other => return Err(unexpected("READ_LIMITS", &other)),
        }
        match arm.ask(ArmCommand::ReadState).await? {
            ArmMessage::State(_) => {}
            other => return Err(unexpected("READ_STATE", &other)),
        }
        Ok(arm)
    }

    /// Who the controller says it is.
    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// The line's state.
    pub fn link(&self) -> Link {
        self.shared.link.borrow().clone()
    }

    /// One `HEARTBEAT` and its `ACK`: the command round trip on this line.
    pub async fn round_trip(&self) -> Result<Duration, DriverError> {
        let sent = tokio::time::Instant::now();
        self.command(ArmCommand::Heartbeat, "HEARTBEAT").await?;
        Ok(sent.elapsed())
    }

    /// Sends a command and waits for its answer ([`REPLY_TIMEOUT`]); one whose repeat is
    /// harmless is sent again ([`RETRIES`]) when the answer does not come.
    async fn ask(&self, command: ArmCommand) -> Result<ArmMessage, DriverError> {
        let retries = match command {
            ArmCommand::Identify
            | ArmCommand::Heartbeat
            | ArmCommand::ReadState
            | ArmCommand::ReadLimits
            | ArmCommand::MoveStart { .. } => RETRIES,
            _ => 0,
        };
        let mut tries = 0;
        loop {
            match self.ask_once(&command).await {
                Err(DriverError::Timeout { .. }) if tries < retries => tries += 1,
                answer => return answer,
            }
        }
    }

    async fn ask_once(&self, command: &ArmCommand) -> Result<ArmMessage, DriverError> {
        let seq = self.shared.seq.fetch_add(1, Ordering::Relaxed);
        let frame = command
            .frame(seq)
            .map_err(|e| DriverError::Protocol(e.to_string()))?;
        let (w, answer) = oneshot::channel();
        lock(&self.shared.replies).insert(seq, w);
        if let Link::Down(why) = self.link() {
            lock(&self.shared.replies).remove(&seq);
            return Err(DriverError::Io(why));
        }
        let _ = self.shared.tx.send(frame);
        match tokio::time::timeout(REPLY_TIMEOUT, answer).await {
            Ok(Ok(r)) => r,
            Ok(Err(_)) => Err(DriverError::Io("the line's task ended".into())),
            Err(_) => {
                lock(&self.shared.replies).remove(&seq);
                Err(DriverError::Timeout {
                    seconds: REPLY_TIMEOUT.as_secs_f64(),
                })
            }
        }
    }

    /// Sends a command that answers `ACK`; a `NAK` is the controller's refusal.
    async fn command(&self, command: ArmCommand, what: &str) -> Result<(), DriverError> {
        match self.ask(command).await? {
            ArmMessage::Ack { .. } => Ok(()),
            ArmMessage::Nak {
                refusal, message, ..
            } => Err(DriverError::Refused(format!(
                "{what}: {refusal:?}: {message}"
            ))),
            other => Err(unexpected(what, &other)),
        }
    }

    async fn run_motion(&self, t: TimedTrajectory) -> Result<MotionOutcome, DriverError> {
        let motion = self.shared.motion.fetch_add(1, Ordering::Relaxed);
        let (start, segments) = segments_of(&t);
        let (w, done) = oneshot::channel();
        lock(&self.shared.motions).insert(motion, w);
        let sent = async {
            self.command(
                ArmCommand::MoveBegin {
                    motion,
                    segments: segments.len() as u16,
                    start,
                },
                "MOVE_BEGIN",
            )
            .await?;
            for (i, chunk) in segments.chunks(MAX_SEGMENTS_PER_FRAME).enumerate() {
                self.command(
                    ArmCommand::MoveSegments {
                        motion,
                        first: (i * MAX_SEGMENTS_PER_FRAME) as u16,
                        segments: chunk.to_vec(),
                    },
                    "MOVE_SEGMENTS",
                )
                .await?;
            }
            self.command(ArmCommand::MoveStart { motion }, "MOVE_START")
                .await
        };
        if let Err(e) = sent.await {
            lock(&self.shared.motions).remove(&motion);
            return Err(e);
        }
        // A controller that stays on the line but never ends the motion: twice its duration
        // and 5 s more (an emulator slower than real time would need more).
        let limit = Duration::from_secs_f64(2.0 * t.duration_s() + 5.0);
        let done = match tokio::time::timeout(limit, done).await {
            Ok(done) => done.map_err(|_| DriverError::Io("the line's task ended".into()))??,
            Err(_) => {
                lock(&self.shared.motions).remove(&motion);
                self.stop();
                return Err(DriverError::Timeout {
                    seconds: limit.as_secs_f64(),
                });
            }
        };
        match done {
            ArmMessage::MotionDone {
                ending: Ending::Completed,
                joints,
                ..
            } => Ok(MotionOutcome::Completed { joints }),
            ArmMessage::MotionDone {
                ending: Ending::Stopped | Ending::Estopped,
                joints,
                t_s,
                ..
            } => Ok(MotionOutcome::Stopped { joints, t_s }),
            ArmMessage::MotionDone { ending, .. } => Err(DriverError::Refused(format!(
                "the controller stopped the motion: {ending:?}"
            ))),
            other => Err(unexpected("MOTION_DONE", &other)),
        }
    }
}

fn unexpected(what: &str, got: &ArmMessage) -> DriverError {
    DriverError::Protocol(format!("{what} answered with {got:?}"))
}

/// The line's task: the e-stop first, then frames in order, the heartbeat, and what arrives.
async fn run<P: AsyncRead + AsyncWrite + Unpin>(
    mut port: P,
    shared: Arc<Shared>,
    mut rx: mpsc::UnboundedReceiver<Frame>,
    mut urgent: mpsc::UnboundedReceiver<()>,
) {
    let mut decoder = Decoder::new();
    let mut buf = vec![0u8; 4096];
    let mut heartbeat = tokio::time::interval(HEARTBEAT);
    heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let failed = loop {
        let out: Option<Frame> = tokio::select! {
            biased;
            Some(()) = urgent.recv() => {
                ArmCommand::Estop.frame(shared.seq.fetch_add(1, Ordering::Relaxed)).ok()
            }
            Some(f) = rx.recv() => Some(f),
            // Every frame takes its number from one counter, so that an answer to a heartbeat
            // is never taken for a command's.
            _ = heartbeat.tick() => {
                ArmCommand::Heartbeat.frame(shared.seq.fetch_add(1, Ordering::Relaxed)).ok()
            }
            read = port.read(&mut buf) => match read {
                Ok(0) => break "the arm's line closed (EOF)".to_string(),
                Ok(n) => {
                    decoder.push(&buf[..n]);
                    while let Some(r) = decoder.next_frame() {
                        if let Ok(f) = r {
                            shared.dispatch(f);
                        }
                    }
                    None
                }
                Err(e) => break format!("the arm's line failed: {e}"),
            },
        };
        if let Some(f) = out {
            let bytes = match encode(&f) {
                Ok(b) => b,
                Err(e) => {
                    tracing::error!(error = %e, "a frame for the arm does not encode");
                    continue;
                }
            };
            if let Err(e) = port.write_all(&bytes).await {
                break format!("the arm's line failed: {e}");
            }
        }
    };
    shared.fail_all(&failed);
}

impl Arm for SerialArm {
    fn state(&self) -> JointState {
        *self.shared.states.borrow()
    }

    fn subscribe(&self) -> watch::Receiver<JointState> {
        self.shared.states.subscribe()
    }

    fn follow(
        &self,
        trajectory: TimedTrajectory,
    ) -> BoxFuture<'_, Result<MotionOutcome, DriverError>> {
        Box::pin(self.run_motion(trajectory))
    }

    fn stop(&self) {
        let _ = self.shared.urgent.send(());
    }

    fn reset_stop(&self) {
        // The trait's reset does not wait: the command goes out in order, its answer unread.
        let seq = self.shared.seq.fetch_add(1, Ordering::Relaxed);
        if let Ok(f) = ArmCommand::ResetStop.frame(seq) {
            let _ = self.shared.tx.send(f);
        }
    }

    fn limits(&self) -> (Joints, Joints) {
        self.limits
    }

    fn status(&self) -> crate::drivers::DeviceStatus {
        let mut s = crate::drivers::DeviceStatus::up(None);
        if let Link::Down(why) = self.link() {
            s.link = crate::drivers::LinkState::Down;
            s.why = Some(why);
        }
        s
    }
}
