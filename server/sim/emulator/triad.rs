//! The emulated range-sensor box (`docs/protocols/triad.md`): [`TriadBox`] decides what each
//! command gets (sans-I/O), [`serve_triad`] is its I/O: the device end of a line and a triad
//! behind the driver trait (the simulator's, reading the true world) that `MEASURE` fires.

use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite};

use super::faults::{Injector, PlanSource};
use super::shell::send;
use crate::drivers::RangeTriad;
use crate::drivers::serial::frame::{Decoder, Frame, id};
use crate::drivers::serial::messages::{Echo, Identity, Refusal, TriadCommand, TriadMessage};

/// What a command needs.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    /// This frame, now.
    Send(Frame),
    /// A reading, answered as `RANGES` with this `seq`.
    Measure { seq: u8 },
}

/// The box's protocol: who it is, and what each frame from the host gets.
#[derive(Debug, Clone)]
pub struct TriadBox {
    pub identity: Identity,
    seq: u8,
}

impl TriadBox {
    pub fn new(identity: Identity) -> TriadBox {
        TriadBox { identity, seq: 0 }
    }

    /// The answer to one frame from the host (frames for another device get none).
    pub fn receive(&self, f: &Frame) -> Option<Answer> {
        if f.id != id::TRIAD {
            return None;
        }
        let reply = |m: TriadMessage| Some(Answer::Send(m.frame(f.seq)));
        match TriadCommand::decode(f.kind, &f.params) {
            Ok(TriadCommand::Identify) => reply(TriadMessage::Identity(self.identity.clone())),
            Ok(TriadCommand::Heartbeat) => reply(TriadMessage::Ack { of: f.kind }),
            Ok(TriadCommand::Measure) => Some(Answer::Measure { seq: f.seq }),
            Err(e) => {
                let refusal = match e {
                    crate::drivers::serial::messages::WireError::UnknownKind { .. } => {
                        Refusal::UnknownCommand
                    }
                    _ => Refusal::Malformed,
                };
                reply(TriadMessage::Nak {
                    of: f.kind,
                    refusal,
                    message: e.to_string(),
                })
            }
        }
    }

    /// A reading as the box sends it.
    pub fn ranges(&self, seq: u8, t_s: f64, ranges_m: [Option<f64>; 3]) -> Frame {
        TriadMessage::Ranges {
            t_s,
            echoes: ranges_m.map(|r| r.map_or(Echo::NoEcho, Echo::Range)),
        }
        .frame(seq)
    }

    /// An unsolicited `FAULT`.
    pub fn fault(&mut self, code: u8, message: &str) -> Frame {
        let f = TriadMessage::Fault {
            code,
            message: message.to_string(),
        }
        .frame(self.seq);
        self.seq = self.seq.wrapping_add(1);
        f
    }
}

/// How often the shell looks at its fault plan while nothing arrives.
const TICK: Duration = Duration::from_millis(5);

/// Serves the box on `port` until the line closes (EOF or an I/O error, or `faults` drops
/// it). A reading the sensors cannot make is answered `NAK` with why.
pub async fn serve_triad<P: AsyncRead + AsyncWrite + Unpin>(
    port: P,
    triad: Arc<dyn RangeTriad>,
    identity: Identity,
    faults: PlanSource,
) -> std::io::Result<()> {
    let start = tokio::time::Instant::now();
    let now_s = || start.elapsed().as_secs_f64();
    let mut port = Some(port);
    let mut faults = Injector::new(faults);
    let mut device = TriadBox::new(identity);
    let mut decoder = Decoder::new();
    let mut buf = vec![0u8; 4096];
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        faults.refresh(now_s());
        if faults.dropped(now_s()) {
            tracing::info!("the emulated triad drops its line (fault injected)");
            return Ok(());
        }
        let Some(p) = port.as_mut() else {
            return Ok(());
        };
        let stalled = faults.stalled(now_s());
        let mut out = Vec::new();
        tokio::select! {
            read = p.read(&mut buf), if !stalled => {
                let n = read.unwrap_or(0);
                if n == 0 {
                    port = None;
                    continue;
                }
                faults.heard(now_s());
                decoder.push(&buf[..n]);
                while let Some(r) = decoder.next_frame() {
                    let Ok(f) = r else { continue };
                    match device.receive(&f) {
                        Some(Answer::Send(frame)) => out.push(frame),
                        Some(Answer::Measure { seq }) => out.push(match triad.read().await {
                            Ok(raw) => device.ranges(seq, raw.t_s, raw.ranges_m),
                            Err(e) => TriadMessage::Nak {
                                of: f.kind,
                                refusal: Refusal::Sensor,
                                message: format!("the sensors did not fire: {e}"),
                            }
                            .frame(seq),
                        }),
                        None => {}
                    }
                }
            }
            _ = tick.tick() => {
                if faults.fault_due(now_s()) {
                    out.push(device.fault(1, "sensor 2: self-test failed (injected)"));
                }
            }
        }
        if let Some(p) = port.as_mut()
            && !faults.stalled(now_s())
            && let Err(e) = send(p, &out, &mut faults).await
        {
            tracing::info!(error = %e, "the emulated triad's line failed");
            port = None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity() -> Identity {
        Identity {
            vendor: "tubedock".into(),
            model: "emulated triad".into(),
            firmware: "1".into(),
            protocol: 1,
        }
    }

    #[test]
    fn each_command_gets_its_answer_with_its_seq() {
        let b = TriadBox::new(identity());
        let ask = |kind: u8, seq: u8| {
            b.receive(&Frame {
                id: id::TRIAD,
                kind,
                seq,
                params: vec![],
            })
        };
        let Some(Answer::Send(f)) = ask(0x01, 9) else {
            panic!()
        };
        assert_eq!(
            TriadMessage::decode(f.kind, &f.params).unwrap(),
            TriadMessage::Identity(identity())
        );
        assert_eq!(f.seq, 9);
        assert_eq!(ask(0x20, 4), Some(Answer::Measure { seq: 4 }));
        let Some(Answer::Send(f)) = ask(0x33, 5) else {
            panic!()
        };
        let TriadMessage::Nak { refusal, .. } = TriadMessage::decode(f.kind, &f.params).unwrap()
        else {
            panic!()
        };
        assert_eq!(refusal, Refusal::UnknownCommand);
        // Another device's frame is not the box's to answer.
        assert_eq!(
            b.receive(&Frame {
                id: id::ARM,
                kind: 0x01,
                seq: 1,
                params: vec![]
            }),
            None
        );
        let r = b.ranges(4, 1.5, [Some(0.1), None, Some(0.2)]);
        assert_eq!(
            TriadMessage::decode(r.kind, &r.params).unwrap(),
            TriadMessage::Ranges {
                t_s: 1.5,
                echoes: [Echo::Range(0.1), Echo::NoEcho, Echo::Range(0.2)]
            }
        );
    }
}
