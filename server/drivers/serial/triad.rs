//! The range-sensor box over a serial line (`docs/protocols/triad.md`), behind the
//! [`RangeTriad`] trait, on a [`Line`]. A reading is one `MEASURE` and its `RANGES`; a sensor
//! the box reports faulty is read as no echo (the host's filter handles a missing beam), and a
//! `FAULT` from the box fails the reading in progress and goes to the hardware's fault channel.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::broadcast;

use super::frame::id;
use super::line::{Line, LineConfig, LineEvent, Opener, Port};
use super::messages::{Echo, Identity, TriadCommand, TriadMessage};
use crate::drivers::{BoxFuture, DeviceFault, DeviceStatus, DriverError, RangeTriad, TriadRaw};

/// The box has no watchdog; the heartbeat finds a pulled cable between readings.
pub const HEARTBEAT: Duration = Duration::from_millis(250);

/// How long `MEASURE` waits for `RANGES` (the sensors fire within 30 ms).
pub const MEASURE_TIMEOUT: Duration = Duration::from_millis(80);

/// How many times `MEASURE` is sent again when its answer does not come (a reading is
/// idempotent).
pub const RETRIES: usize = 2;

/// The triad's line.
pub fn line_config() -> LineConfig {
    LineConfig {
        device: "triad",
        id: id::TRIAD,
        heartbeat: HEARTBEAT,
        reply_timeout: Duration::from_millis(50),
        // Four heartbeats unanswered.
        silence: Duration::from_millis(1000),
        reconnect_every: Duration::from_millis(500),
        last_words: None,
    }
}

/// The range-sensor box on a serial line.
pub struct SerialTriad {
    line: Arc<Line>,
    identity: Arc<Mutex<Option<Identity>>>,
    /// The last `FAULT` the box sent, until the next reading takes it (or the box is found
    /// again after a reconnection).
    fault: Arc<Mutex<Option<String>>>,
}

impl Drop for SerialTriad {
    fn drop(&mut self) {
        self.line.close();
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl SerialTriad {
    /// Starts the driver on a line and returns at once; the link comes up when the box
    /// answers.
    pub fn open(opener: Opener, faults: broadcast::Sender<DeviceFault>) -> SerialTriad {
        let identity = Arc::new(Mutex::new(None));
        let fault = Arc::new(Mutex::new(None));
        let (who, last_fault) = (identity.clone(), fault.clone());
        let listener = move |event: LineEvent| {
            let reason = match event {
                LineEvent::Up(i) => {
                    // A box found again has not reported anything yet.
                    *lock(&who) = Some(i);
                    *lock(&last_fault) = None;
                    return;
                }
                // The reading waiting (if any) has failed with the reason already.
                LineEvent::Failed(reason) => reason,
                LineEvent::Frame(f) => {
                    let reason = match TriadMessage::decode(f.kind, &f.params) {
                        Ok(TriadMessage::Fault { code, message }) => {
                            format!("the range-sensor box reports fault {code}: {message}")
                        }
                        Ok(other) => format!("the triad sent {other:?} as an unsolicited message"),
                        Err(e) => format!("the triad sent a message that does not read: {e}"),
                    };
                    *lock(&last_fault) = Some(reason.clone());
                    reason
                }
            };
            let _ = faults.send(DeviceFault {
                device: "triad",
                reason,
                at: std::time::Instant::now(),
            });
        };
        let line = Line::start(opener, line_config(), Arc::new(listener));
        SerialTriad {
            line,
            identity,
            fault,
        }
    }

    /// Takes an open line and waits until the box has said who it is.
    pub async fn connect<P: Port + 'static>(port: P) -> Result<SerialTriad, DriverError> {
        let triad = SerialTriad::open(Opener::Once(Box::new(port)), broadcast::channel(16).0);
        triad.line.wait_up(Duration::from_secs(2)).await?;
        Ok(triad)
    }

    /// Waits until the link is up.
    pub async fn wait_ready(&self, limit: Duration) -> Result<(), DriverError> {
        self.line.wait_up(limit).await
    }

    /// Who the box said it is when the link last came up.
    pub fn identity(&self) -> Option<Identity> {
        lock(&self.identity).clone()
    }

    async fn measure(&self) -> Result<TriadRaw, DriverError> {
        // A fault the box reported since the last reading fails this one: its sensors are
        // not to be trusted until an operator has looked.
        if let Some(reason) = lock(&self.fault).take() {
            return Err(DriverError::Refused(reason));
        }
        let answer = self
            .line
            .ask(TriadCommand::Measure.frame(0), MEASURE_TIMEOUT, RETRIES)
            .await?;
        match TriadMessage::decode(answer.kind, &answer.params) {
            Ok(TriadMessage::Ranges { t_s, echoes }) => {
                if let Some(reason) = lock(&self.fault).take() {
                    return Err(DriverError::Refused(reason));
                }
                Ok(TriadRaw {
                    t_s,
                    ranges_m: echoes.map(|e| match e {
                        Echo::Range(m) => Some(m),
                        Echo::NoEcho | Echo::SensorFault => None,
                    }),
                })
            }
            Ok(TriadMessage::Nak {
                refusal, message, ..
            }) => Err(DriverError::Refused(format!(
                "MEASURE: {refusal:?}: {message}"
            ))),
            Ok(other) => Err(DriverError::Protocol(format!(
                "MEASURE answered with {other:?}"
            ))),
            Err(e) => Err(DriverError::Protocol(format!(
                "the triad's answer does not read: {e}"
            ))),
        }
    }
}

impl RangeTriad for SerialTriad {
    fn read(&self) -> BoxFuture<'_, Result<TriadRaw, DriverError>> {
        Box::pin(self.measure())
    }

    fn status(&self) -> DeviceStatus {
        self.line.status()
    }
}
