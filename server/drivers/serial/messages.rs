//! The arm controller's and the range-sensor box's messages (`docs/protocols/arm.md`,
//! `docs/protocols/triad.md`): each a frame kind with its params, encoded and decoded here.
//! Numbers are little-endian; joints, times and ranges are IEEE-754 binary64 (the controller
//! follows exactly the trajectory the host checked for collision: no second quantisation);
//! strings are a length byte and UTF-8.
//!
//! Decoding checks every byte: a short or long params block, an unknown kind or code, a string
//! that is not UTF-8, a number that is not finite, all are a [`WireError`] naming what was
//! wrong; nothing here panics on what a device sends.

use super::frame::Frame;
use crate::engine::planning::trajectory::{TimedTrajectory, TrajectoryError};

/// Joint values of the six-axis arm.
pub type Joints = [f64; 6];

/// The kinds (a frame's `kind` byte). Commands are below 0x80; replies have the high bit set;
/// unsolicited messages are 0xA0 and up.
pub mod kind {
    pub const IDENTIFY: u8 = 0x01;
    pub const HEARTBEAT: u8 = 0x02;
    pub const READ_STATE: u8 = 0x03;
    pub const READ_LIMITS: u8 = 0x04;
    pub const MOVE_BEGIN: u8 = 0x10;
    pub const MOVE_SEGMENTS: u8 = 0x11;
    pub const MOVE_START: u8 = 0x12;
    pub const STOP: u8 = 0x13;
    pub const ESTOP: u8 = 0x14;
    pub const RESET_STOP: u8 = 0x15;
    pub const MEASURE: u8 = 0x20;

    pub const ACK: u8 = 0x80;
    pub const IDENTITY: u8 = 0x81;
    pub const STATE: u8 = 0x82;
    pub const LIMITS: u8 = 0x83;
    pub const RANGES: u8 = 0x84;
    pub const NAK: u8 = 0x8F;

    pub const STATUS: u8 = 0xA0;
    pub const MOTION_DONE: u8 = 0xA1;
    pub const FAULT: u8 = 0xA2;
    pub const LIMIT: u8 = 0xA3;
}

/// The most segments one `MOVE_SEGMENTS` frame carries (64 bytes each: with the worst case of
/// byte stuffing the frame stays inside [`super::frame::MAX_LEN`]).
pub const MAX_SEGMENTS_PER_FRAME: usize = 16;

/// Why a frame's params do not read as its kind.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("unknown message kind {kind:#04x} from {from}")]
    UnknownKind { kind: u8, from: &'static str },
    #[error("{what}: {got} bytes of params, expected {expected}")]
    Length {
        what: &'static str,
        got: usize,
        expected: String,
    },
    #[error("{what}: {field} is {value}, not a finite number")]
    NotFinite {
        what: &'static str,
        field: &'static str,
        value: String,
    },
    #[error("{what}: {field} is not UTF-8")]
    NotUtf8 {
        what: &'static str,
        field: &'static str,
    },
    #[error("{what}: {field} = {value} is not one of its codes")]
    UnknownCode {
        what: &'static str,
        field: &'static str,
        value: u8,
    },
    #[error("{what}: {got} segments do not fit one frame (at most {MAX_SEGMENTS_PER_FRAME})")]
    TooManySegments { what: &'static str, got: usize },
}

/// One segment of a trajectory as the controller follows it: arrive at `joints` at `arrival_s`
/// (from the motion's start), with a trapezoidal profile accelerating for `accel_s` at each
/// end (the host's `TimedTrajectory`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    pub arrival_s: f64,
    pub accel_s: f64,
    pub joints: Joints,
}

/// A trajectory as `MOVE_BEGIN`'s start joints and the segments `MOVE_SEGMENTS` carries.
pub fn segments_of(trajectory: &TimedTrajectory) -> (Joints, Vec<Segment>) {
    let segments = trajectory.waypoints[1..]
        .iter()
        .zip(&trajectory.times_s[1..])
        .zip(trajectory.accel_s())
        .map(|((joints, arrival_s), accel_s)| Segment {
            arrival_s: *arrival_s,
            accel_s: *accel_s,
            joints: *joints,
        })
        .collect();
    (trajectory.waypoints[0], segments)
}

/// The trajectory a controller rebuilds from a motion's start and segments: the sender's own,
/// sample for sample ([`TimedTrajectory::from_parts`] checks it).
pub fn trajectory_of(
    start: Joints,
    segments: &[Segment],
) -> Result<TimedTrajectory, TrajectoryError> {
    let mut waypoints = vec![start];
    let mut times_s = vec![0.0];
    let mut accel_s = Vec::with_capacity(segments.len());
    for s in segments {
        waypoints.push(s.joints);
        times_s.push(s.arrival_s);
        accel_s.push(s.accel_s);
    }
    TimedTrajectory::from_parts(waypoints, times_s, accel_s)
}

/// A device's identity.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub vendor: String,
    pub model: String,
    pub firmware: String,
    /// The protocol version it speaks ([`PROTOCOL_VERSION`]).
    pub protocol: u8,
}

/// The protocol version these messages are.
pub const PROTOCOL_VERSION: u8 = 1;

/// The arm's state as the controller reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// The controller's clock, s.
    pub t_s: f64,
    pub joints: Joints,
    pub moving: bool,
    /// A stop latched (e-stop or the watchdog): motions are refused until `RESET_STOP`.
    pub latched: bool,
}

/// How a motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    Completed = 0,
    /// `STOP`: the arm stopped where it was (nothing latched).
    Stopped = 1,
    /// `ESTOP` (latched).
    Estopped = 2,
    /// The host's heartbeat stopped for longer than the watchdog (latched).
    Watchdog = 3,
    /// A fault in the controller (latched; a `FAULT` message says which).
    Fault = 4,
}

/// Why a command was refused (`NAK`'s code).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The params do not read as the kind's.
    Malformed = 1,
    /// A stop is latched.
    Latched = 2,
    /// A joint past its limits, or faster than them.
    Limits = 3,
    /// A motion is running.
    Busy = 4,
    /// `MOVE_SEGMENTS` or `MOVE_START` for a motion not begun, or with segments missing.
    NoSuchMotion = 5,
    /// The kind is not one this device knows.
    UnknownCommand = 6,
    /// The range-sensor box could not fire its sensors.
    Sensor = 7,
}

/// A command from the host to the arm controller.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmCommand {
    Identify,
    /// The host is alive: without one for the watchdog time the controller stops the arm.
    Heartbeat,
    ReadState,
    ReadLimits,
    /// A new motion of `segments` segments, which must start at `start`.
    MoveBegin {
        motion: u16,
        segments: u16,
        start: Joints,
    },
    /// Segments `first..first + segments.len()` of a motion begun.
    MoveSegments {
        motion: u16,
        first: u16,
        segments: Vec<Segment>,
    },
    /// Runs a motion whose segments have all arrived; a repeat for the same motion is acked
    /// and changes nothing.
    MoveStart {
        motion: u16,
    },
    /// Ends the motion now (not latched).
    Stop,
    /// Stops now and latches; overtakes every command queued in the controller.
    Estop,
    ResetStop,
}

/// A message from the arm controller: a reply (its seq the command's) or unsolicited.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmMessage {
    Ack {
        of: u8,
    },
    Nak {
        of: u8,
        refusal: Refusal,
        message: String,
    },
    Identity(Identity),
    State(ArmState),
    Limits {
        speed: Joints,
        accel: Joints,
    },
    /// Unsolicited, at the controller's rate while moving (and once a second at rest).
    Status(ArmState),
    /// Unsolicited: a motion ended.
    MotionDone {
        motion: u16,
        ending: Ending,
        t_s: f64,
        joints: Joints,
    },
    /// Unsolicited: a fault (the arm is stopped and the stop latched).
    Fault {
        code: u8,
        message: String,
    },
    /// Unsolicited: a joint reached a limit switch (the arm is stopped and latched).
    Limit {
        joint: u8,
    },
}

/// A command to the range-sensor box.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TriadCommand {
    Identify,
    Heartbeat,
    /// Fire the three sensors once.
    Measure,
}

/// One sensor's reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Echo {
    Range(f64),
    NoEcho,
    /// The sensor reports a fault.
    SensorFault,
}

/// A message from the range-sensor box.
#[derive(Debug, Clone, PartialEq)]
pub enum TriadMessage {
    Ack {
        of: u8,
    },
    Nak {
        of: u8,
        refusal: Refusal,
        message: String,
    },
    Identity(Identity),
    Ranges {
        t_s: f64,
        echoes: [Echo; 3],
    },
    Fault {
        code: u8,
        message: String,
    },
}

/// The replies both devices send alike: `ACK`, `NAK`, `IDENTITY` and the unsolicited `FAULT`.
#[derive(Debug, Clone, PartialEq)]
enum Common {
    Ack {
        of: u8,
    },
    Nak {
        of: u8,
        refusal: Refusal,
        message: String,
    },
    Identity(Identity),
    Fault {
        code: u8,
        message: String,
    },
}

/// Reads a common reply; `None` when `kind` is none of them.
fn decode_common(kind: u8, params: &[u8]) -> Option<Result<Common, WireError>> {
    let read = |kind: u8| -> Result<Common, WireError> {
        Ok(match kind {
            kind::ACK => {
                let mut r = Reader::new("ACK", params, "1");
                let m = Common::Ack { of: r.u8()? };
                r.end(m)?
            }
            kind::NAK => {
                let mut r = Reader::new("NAK", params, "3 + message");
                let m = Common::Nak {
                    of: r.u8()?,
                    refusal: r.refusal()?,
                    message: r.str("message")?,
                };
                r.end(m)?
            }
            kind::IDENTITY => {
                let mut r = Reader::new("IDENTITY", params, "4 + strings");
                let m = Common::Identity(r.identity()?);
                r.end(m)?
            }
            _ => {
                let mut r = Reader::new("FAULT", params, "2 + message");
                let m = Common::Fault {
                    code: r.u8()?,
                    message: r.str("message")?,
                };
                r.end(m)?
            }
        })
    };
    matches!(kind, kind::ACK | kind::NAK | kind::IDENTITY | kind::FAULT).then(|| read(kind))
}

/// Reads an `IDENTITY` (either device's): what a line asks first.
pub fn decode_identity(kind: u8, params: &[u8]) -> Result<Identity, WireError> {
    match decode_common(kind, params) {
        Some(Ok(Common::Identity(i))) => Ok(i),
        Some(Err(e)) => Err(e),
        _ => Err(WireError::UnknownKind {
            kind,
            from: "a device asked IDENTIFY",
        }),
    }
}

// ---- Writing.

#[derive(Default)]
struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) -> &mut Self {
        self.0.push(v);
        self
    }
    fn u16(&mut self, v: u16) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn f64(&mut self, v: f64) -> &mut Self {
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn joints(&mut self, q: &Joints) -> &mut Self {
        for v in q {
            self.f64(*v);
        }
        self
    }
    /// At most 255 bytes: a longer string is cut at a character boundary.
    fn str(&mut self, s: &str) -> &mut Self {
        let mut end = s.len().min(255);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        self.u8(end as u8);
        self.0.extend_from_slice(&s.as_bytes()[..end]);
        self
    }
    fn common(&mut self, c: &Common) -> &mut Self {
        match c {
            Common::Ack { of } => self.u8(*of),
            Common::Nak {
                of,
                refusal,
                message,
            } => self.u8(*of).u8(*refusal as u8).str(message),
            Common::Identity(i) => self.identity(i),
            Common::Fault { code, message } => self.u8(*code).str(message),
        }
    }
    fn identity(&mut self, i: &Identity) -> &mut Self {
        self.str(&i.vendor)
            .str(&i.model)
            .str(&i.firmware)
            .u8(i.protocol)
    }
    fn arm_state(&mut self, s: &ArmState) -> &mut Self {
        self.f64(s.t_s)
            .joints(&s.joints)
            .u8(s.moving as u8)
            .u8(s.latched as u8)
    }
}

// ---- Reading.

struct Reader<'a> {
    what: &'static str,
    bytes: &'a [u8],
    at: usize,
    /// What the params should hold, for the error.
    expected: &'static str,
}

impl<'a> Reader<'a> {
    fn new(what: &'static str, bytes: &'a [u8], expected: &'static str) -> Reader<'a> {
        Reader {
            what,
            bytes,
            at: 0,
            expected,
        }
    }
    fn short(&self) -> WireError {
        WireError::Length {
            what: self.what,
            got: self.bytes.len(),
            expected: self.expected.to_string(),
        }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let end = self.at.checked_add(n).ok_or_else(|| self.short())?;
        let s = self.bytes.get(self.at..end).ok_or_else(|| self.short())?;
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, WireError> {
        Ok(self.take(1)?[0])
    }
    fn bool(&mut self, field: &'static str) -> Result<bool, WireError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(WireError::UnknownCode {
                what: self.what,
                field,
                value,
            }),
        }
    }
    fn u16(&mut self) -> Result<u16, WireError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn f64(&mut self, field: &'static str) -> Result<f64, WireError> {
        let b = self.take(8)?;
        let v = f64::from_le_bytes(b.try_into().map_err(|_| self.short())?);
        if !v.is_finite() {
            return Err(WireError::NotFinite {
                what: self.what,
                field,
                value: v.to_string(),
            });
        }
        Ok(v)
    }
    fn joints(&mut self, field: &'static str) -> Result<Joints, WireError> {
        let mut q = [0.0; 6];
        for v in &mut q {
            *v = self.f64(field)?;
        }
        Ok(q)
    }
    fn str(&mut self, field: &'static str) -> Result<String, WireError> {
        let n = self.u8()? as usize;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| WireError::NotUtf8 {
            what: self.what,
            field,
        })
    }
    fn identity(&mut self) -> Result<Identity, WireError> {
        Ok(Identity {
            vendor: self.str("vendor")?,
            model: self.str("model")?,
            firmware: self.str("firmware")?,
            protocol: self.u8()?,
        })
    }
    fn arm_state(&mut self) -> Result<ArmState, WireError> {
        Ok(ArmState {
            t_s: self.f64("t_s")?,
            joints: self.joints("joints")?,
            moving: self.bool("moving")?,
            latched: self.bool("latched")?,
        })
    }
    fn refusal(&mut self) -> Result<Refusal, WireError> {
        let value = self.u8()?;
        Ok(match value {
            1 => Refusal::Malformed,
            2 => Refusal::Latched,
            3 => Refusal::Limits,
            4 => Refusal::Busy,
            5 => Refusal::NoSuchMotion,
            6 => Refusal::UnknownCommand,
            7 => Refusal::Sensor,
            _ => {
                return Err(WireError::UnknownCode {
                    what: self.what,
                    field: "refusal",
                    value,
                });
            }
        })
    }
    /// The params must end here.
    fn end<T>(&self, value: T) -> Result<T, WireError> {
        if self.at == self.bytes.len() {
            Ok(value)
        } else {
            Err(self.short())
        }
    }
}

fn empty<T>(what: &'static str, params: &[u8], value: T) -> Result<T, WireError> {
    Reader::new(what, params, "0").end(value)
}

impl ArmCommand {
    pub fn kind(&self) -> u8 {
        match self {
            ArmCommand::Identify => kind::IDENTIFY,
            ArmCommand::Heartbeat => kind::HEARTBEAT,
            ArmCommand::ReadState => kind::READ_STATE,
            ArmCommand::ReadLimits => kind::READ_LIMITS,
            ArmCommand::MoveBegin { .. } => kind::MOVE_BEGIN,
            ArmCommand::MoveSegments { .. } => kind::MOVE_SEGMENTS,
            ArmCommand::MoveStart { .. } => kind::MOVE_START,
            ArmCommand::Stop => kind::STOP,
            ArmCommand::Estop => kind::ESTOP,
            ArmCommand::ResetStop => kind::RESET_STOP,
        }
    }

    /// The frame of this command to the arm, with the host's sequence number.
    pub fn frame(&self, seq: u8) -> Result<Frame, WireError> {
        let mut w = Writer::default();
        match self {
            ArmCommand::MoveBegin {
                motion,
                segments,
                start,
            } => {
                w.u16(*motion).u16(*segments).joints(start);
            }
            ArmCommand::MoveSegments {
                motion,
                first,
                segments,
            } => {
                if segments.len() > MAX_SEGMENTS_PER_FRAME {
                    return Err(WireError::TooManySegments {
                        what: "MOVE_SEGMENTS",
                        got: segments.len(),
                    });
                }
                w.u16(*motion).u16(*first).u8(segments.len() as u8);
                for s in segments {
                    w.f64(s.arrival_s).f64(s.accel_s).joints(&s.joints);
                }
            }
            ArmCommand::MoveStart { motion } => {
                w.u16(*motion);
            }
            _ => {}
        }
        Ok(Frame {
            id: super::frame::id::ARM,
            kind: self.kind(),
            seq,
            params: w.0,
        })
    }

    /// Reads a command (the emulator's side).
    pub fn decode(kind: u8, params: &[u8]) -> Result<ArmCommand, WireError> {
        Ok(match kind {
            kind::IDENTIFY => empty("IDENTIFY", params, ArmCommand::Identify)?,
            kind::HEARTBEAT => empty("HEARTBEAT", params, ArmCommand::Heartbeat)?,
            kind::READ_STATE => empty("READ_STATE", params, ArmCommand::ReadState)?,
            kind::READ_LIMITS => empty("READ_LIMITS", params, ArmCommand::ReadLimits)?,
            kind::STOP => empty("STOP", params, ArmCommand::Stop)?,
            kind::ESTOP => empty("ESTOP", params, ArmCommand::Estop)?,
            kind::RESET_STOP => empty("RESET_STOP", params, ArmCommand::ResetStop)?,
            kind::MOVE_BEGIN => {
                let mut r = Reader::new("MOVE_BEGIN", params, "52");
                let c = ArmCommand::MoveBegin {
                    motion: r.u16()?,
                    segments: r.u16()?,
                    start: r.joints("start")?,
                };
                r.end(c)?
            }
            kind::MOVE_SEGMENTS => {
                let mut r = Reader::new("MOVE_SEGMENTS", params, "5 + 64 per segment");
                let motion = r.u16()?;
                let first = r.u16()?;
                let n = r.u8()? as usize;
                if n > MAX_SEGMENTS_PER_FRAME {
                    return Err(WireError::TooManySegments {
                        what: "MOVE_SEGMENTS",
                        got: n,
                    });
                }
                let mut segments = Vec::with_capacity(n);
                for _ in 0..n {
                    segments.push(Segment {
                        arrival_s: r.f64("arrival_s")?,
                        accel_s: r.f64("accel_s")?,
                        joints: r.joints("joints")?,
                    });
                }
                r.end(ArmCommand::MoveSegments {
                    motion,
                    first,
                    segments,
                })?
            }
            kind::MOVE_START => {
                let mut r = Reader::new("MOVE_START", params, "2");
                let c = ArmCommand::MoveStart { motion: r.u16()? };
                r.end(c)?
            }
            other => {
                return Err(WireError::UnknownKind {
                    kind: other,
                    from: "the host",
                });
            }
        })
    }
}

impl ArmMessage {
    pub fn kind(&self) -> u8 {
        match self {
            ArmMessage::Ack { .. } => kind::ACK,
            ArmMessage::Nak { .. } => kind::NAK,
            ArmMessage::Identity(_) => kind::IDENTITY,
            ArmMessage::State(_) => kind::STATE,
            ArmMessage::Limits { .. } => kind::LIMITS,
            ArmMessage::Status(_) => kind::STATUS,
            ArmMessage::MotionDone { .. } => kind::MOTION_DONE,
            ArmMessage::Fault { .. } => kind::FAULT,
            ArmMessage::Limit { .. } => kind::LIMIT,
        }
    }

    fn common(&self) -> Option<Common> {
        Some(match self.clone() {
            ArmMessage::Ack { of } => Common::Ack { of },
            ArmMessage::Nak {
                of,
                refusal,
                message,
            } => Common::Nak {
                of,
                refusal,
                message,
            },
            ArmMessage::Identity(i) => Common::Identity(i),
            ArmMessage::Fault { code, message } => Common::Fault { code, message },
            _ => return None,
        })
    }

    /// The frame of this message from the arm (the emulator's side).
    pub fn frame(&self, seq: u8) -> Frame {
        let mut w = Writer::default();
        if let Some(c) = self.common() {
            w.common(&c);
        }
        match self {
            ArmMessage::Ack { .. }
            | ArmMessage::Nak { .. }
            | ArmMessage::Identity(_)
            | ArmMessage::Fault { .. } => {}
            ArmMessage::State(s) | ArmMessage::Status(s) => {
                w.arm_state(s);
            }
            ArmMessage::Limits { speed, accel } => {
                w.joints(speed).joints(accel);
            }
            ArmMessage::MotionDone {
                motion,
                ending,
                t_s,
                joints,
            } => {
                w.u16(*motion).u8(*ending as u8).f64(*t_s).joints(joints);
            }
            ArmMessage::Limit { joint } => {
                w.u8(*joint);
            }
        }
        Frame {
            id: super::frame::id::ARM,
            kind: self.kind(),
            seq,
            params: w.0,
        }
    }

    /// Reads a message from the arm (the driver's side).
    pub fn decode(kind: u8, params: &[u8]) -> Result<ArmMessage, WireError> {
        if let Some(c) = decode_common(kind, params) {
            return Ok(match c? {
                Common::Ack { of } => ArmMessage::Ack { of },
                Common::Nak {
                    of,
                    refusal,
                    message,
                } => ArmMessage::Nak {
                    of,
                    refusal,
                    message,
                },
                Common::Identity(i) => ArmMessage::Identity(i),
                Common::Fault { code, message } => ArmMessage::Fault { code, message },
            });
        }
        Ok(match kind {
            kind::STATE | kind::STATUS => {
                let what = if kind == kind::STATE {
                    "STATE"
                } else {
                    "STATUS"
                };
                let mut r = Reader::new(what, params, "58");
                let s = r.arm_state()?;
                r.end(if kind == kind::STATE {
                    ArmMessage::State(s)
                } else {
                    ArmMessage::Status(s)
                })?
            }
            kind::LIMITS => {
                let mut r = Reader::new("LIMITS", params, "96");
                let m = ArmMessage::Limits {
                    speed: r.joints("speed")?,
                    accel: r.joints("accel")?,
                };
                r.end(m)?
            }
            kind::MOTION_DONE => {
                let mut r = Reader::new("MOTION_DONE", params, "59");
                let motion = r.u16()?;
                let value = r.u8()?;
                let ending = match value {
                    0 => Ending::Completed,
                    1 => Ending::Stopped,
                    2 => Ending::Estopped,
                    3 => Ending::Watchdog,
                    4 => Ending::Fault,
                    _ => {
                        return Err(WireError::UnknownCode {
                            what: "MOTION_DONE",
                            field: "ending",
                            value,
                        });
                    }
                };
                let m = ArmMessage::MotionDone {
                    motion,
                    ending,
                    t_s: r.f64("t_s")?,
                    joints: r.joints("joints")?,
                };
                r.end(m)?
            }
            kind::LIMIT => {
                let mut r = Reader::new("LIMIT", params, "1");
                let m = ArmMessage::Limit { joint: r.u8()? };
                r.end(m)?
            }
            other => {
                return Err(WireError::UnknownKind {
                    kind: other,
                    from: "the arm",
                });
            }
        })
    }
}

impl TriadCommand {
    pub fn kind(&self) -> u8 {
        match self {
            TriadCommand::Identify => kind::IDENTIFY,
            TriadCommand::Heartbeat => kind::HEARTBEAT,
            TriadCommand::Measure => kind::MEASURE,
        }
    }

    pub fn frame(&self, seq: u8) -> Frame {
        Frame {
            id: super::frame::id::TRIAD,
            kind: self.kind(),
            seq,
            params: Vec::new(),
        }
    }

    pub fn decode(kind: u8, params: &[u8]) -> Result<TriadCommand, WireError> {
        match kind {
            kind::IDENTIFY => empty("IDENTIFY", params, TriadCommand::Identify),
            kind::HEARTBEAT => empty("HEARTBEAT", params, TriadCommand::Heartbeat),
            kind::MEASURE => empty("MEASURE", params, TriadCommand::Measure),
            other => Err(WireError::UnknownKind {
                kind: other,
                from: "the host",
            }),
        }
    }
}

impl TriadMessage {
    fn common(&self) -> Option<Common> {
        Some(match self.clone() {
            TriadMessage::Ack { of } => Common::Ack { of },
            TriadMessage::Nak {
                of,
                refusal,
                message,
            } => Common::Nak {
                of,
                refusal,
                message,
            },
            TriadMessage::Identity(i) => Common::Identity(i),
            TriadMessage::Fault { code, message } => Common::Fault { code, message },
            _ => return None,
        })
    }

    pub fn kind(&self) -> u8 {
        match self {
            TriadMessage::Ack { .. } => kind::ACK,
            TriadMessage::Nak { .. } => kind::NAK,
            TriadMessage::Identity(_) => kind::IDENTITY,
            TriadMessage::Ranges { .. } => kind::RANGES,
            TriadMessage::Fault { .. } => kind::FAULT,
        }
    }

    pub fn frame(&self, seq: u8) -> Frame {
        let mut w = Writer::default();
        if let Some(c) = self.common() {
            w.common(&c);
        }
        match self {
            TriadMessage::Ack { .. }
            | TriadMessage::Nak { .. }
            | TriadMessage::Identity(_)
            | TriadMessage::Fault { .. } => {}
            TriadMessage::Ranges { t_s, echoes } => {
                w.f64(*t_s);
                for e in echoes {
                    match e {
                        Echo::Range(m) => w.u8(0).f64(*m),
                        Echo::NoEcho => w.u8(1).f64(0.0),
                        Echo::SensorFault => w.u8(2).f64(0.0),
                    };
                }
            }
        }
        Frame {
            id: super::frame::id::TRIAD,
            kind: self.kind(),
            seq,
            params: w.0,
        }
    }

    pub fn decode(kind: u8, params: &[u8]) -> Result<TriadMessage, WireError> {
        if let Some(c) = decode_common(kind, params) {
            return Ok(match c? {
                Common::Ack { of } => TriadMessage::Ack { of },
                Common::Nak {
                    of,
                    refusal,
                    message,
                } => TriadMessage::Nak {
                    of,
                    refusal,
                    message,
                },
                Common::Identity(i) => TriadMessage::Identity(i),
                Common::Fault { code, message } => TriadMessage::Fault { code, message },
            });
        }
        Ok(match kind {
            kind::RANGES => {
                let mut r = Reader::new("RANGES", params, "35");
                let t_s = r.f64("t_s")?;
                let mut echoes = [Echo::NoEcho; 3];
                for e in &mut echoes {
                    let status = r.u8()?;
                    let m = r.f64("range_m")?;
                    *e = match status {
                        0 => Echo::Range(m),
                        1 => Echo::NoEcho,
                        2 => Echo::SensorFault,
                        value => {
                            return Err(WireError::UnknownCode {
                                what: "RANGES",
                                field: "status",
                                value,
                            });
                        }
                    };
                }
                r.end(TriadMessage::Ranges { t_s, echoes })?
            }
            other => {
                return Err(WireError::UnknownKind {
                    kind: other,
                    from: "the range-sensor box",
                });
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::frame::{Decoder, encode};
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn identity() -> Identity {
        Identity {
            vendor: "tubedock".into(),
            model: "emulated arm".into(),
            firmware: "1.0.0".into(),
            protocol: PROTOCOL_VERSION,
        }
    }

    fn state(t: f64) -> ArmState {
        ArmState {
            t_s: t,
            joints: [0.1, -0.5, 1.0, 0.0, 1.0, -3.1],
            moving: true,
            latched: false,
        }
    }

    /// Through the frame and the decoder, as on the wire.
    fn wire(f: Frame) -> Frame {
        let mut d = Decoder::new();
        d.push(&encode(&f).unwrap());
        d.next_frame().unwrap().unwrap()
    }

    #[test]
    fn every_arm_command_round_trips() {
        let segment = Segment {
            arrival_s: 1.25,
            accel_s: 0.2,
            joints: [0.5, -0.25, 1.0, 1e-9, -1e-300, 3.0],
        };
        let commands = [
            ArmCommand::Identify,
            ArmCommand::Heartbeat,
            ArmCommand::ReadState,
            ArmCommand::ReadLimits,
            ArmCommand::MoveBegin {
                motion: 7,
                segments: 40,
                start: [0.0; 6],
            },
            ArmCommand::MoveSegments {
                motion: 7,
                first: 16,
                segments: vec![segment; MAX_SEGMENTS_PER_FRAME],
            },
            ArmCommand::MoveStart { motion: 7 },
            ArmCommand::Stop,
            ArmCommand::Estop,
            ArmCommand::ResetStop,
        ];
        for (seq, c) in commands.iter().enumerate() {
            let f = wire(c.frame(seq as u8).unwrap());
            assert_eq!(f.seq, seq as u8);
            assert_eq!(&ArmCommand::decode(f.kind, &f.params).unwrap(), c);
        }
        let too_many = ArmCommand::MoveSegments {
            motion: 1,
            first: 0,
            segments: vec![segment; MAX_SEGMENTS_PER_FRAME + 1],
        };
        assert!(matches!(
            too_many.frame(0),
            Err(WireError::TooManySegments { .. })
        ));
    }

    #[test]
    fn every_arm_and_triad_message_round_trips() {
        let arm = [
            ArmMessage::Ack {
                of: kind::MOVE_START,
            },
            ArmMessage::Nak {
                of: kind::MOVE_BEGIN,
                refusal: Refusal::Latched,
                message: "e-stop latched".into(),
            },
            ArmMessage::Identity(identity()),
            ArmMessage::State(state(1.0)),
            ArmMessage::Limits {
                speed: [1.0; 6],
                accel: [2.0; 6],
            },
            ArmMessage::Status(state(2.0)),
            ArmMessage::MotionDone {
                motion: 7,
                ending: Ending::Watchdog,
                t_s: 3.5,
                joints: [0.25; 6],
            },
            ArmMessage::Fault {
                code: 9,
                message: "joint 3 encoder".into(),
            },
            ArmMessage::Limit { joint: 2 },
        ];
        for m in &arm {
            let f = wire(m.frame(200));
            assert_eq!(&ArmMessage::decode(f.kind, &f.params).unwrap(), m);
        }
        let triad = [
            TriadMessage::Ack {
                of: kind::HEARTBEAT,
            },
            TriadMessage::Nak {
                of: kind::MEASURE,
                refusal: Refusal::UnknownCommand,
                message: String::new(),
            },
            TriadMessage::Identity(identity()),
            TriadMessage::Ranges {
                t_s: 4.0,
                echoes: [Echo::Range(0.0523), Echo::NoEcho, Echo::SensorFault],
            },
            TriadMessage::Fault {
                code: 1,
                message: "sensor 2".into(),
            },
        ];
        for m in &triad {
            let f = wire(m.frame(1));
            assert_eq!(&TriadMessage::decode(f.kind, &f.params).unwrap(), m);
        }
        for c in [
            TriadCommand::Identify,
            TriadCommand::Heartbeat,
            TriadCommand::Measure,
        ] {
            let f = wire(c.frame(3));
            assert_eq!(TriadCommand::decode(f.kind, &f.params).unwrap(), c);
        }
    }

    #[test]
    fn a_trajectory_crosses_as_segments_and_comes_back_the_same() {
        let path = [
            [0.0; 6],
            [0.3, -0.2, 0.1, 0.0, 0.4, -1.0],
            [0.3, 0.1, 0.1, 0.2, 0.4, -1.0],
        ];
        let t = TimedTrajectory::new(&path, &[1.0; 6], &[2.0; 6]).unwrap();
        let (start, segments) = segments_of(&t);
        let frame = ArmCommand::MoveSegments {
            motion: 1,
            first: 0,
            segments,
        }
        .frame(0)
        .unwrap();
        let f = wire(frame);
        let ArmCommand::MoveSegments { segments, .. } =
            ArmCommand::decode(f.kind, &f.params).unwrap()
        else {
            panic!("not MOVE_SEGMENTS");
        };
        assert_eq!(trajectory_of(start, &segments).unwrap(), t);
    }

    #[test]
    fn the_documents_example_is_what_is_sent() {
        // docs/protocols/arm.md: READ_STATE with seq 5.
        let bytes = encode(&ArmCommand::ReadState.frame(5).unwrap()).unwrap();
        assert_eq!(
            bytes[..9],
            [0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x04, 0x00, 0x03, 0x05]
        );
        assert_eq!(bytes.len(), 11);
        let state = ArmMessage::State(state(0.0)).frame(5);
        assert_eq!(state.params.len(), 58);
    }

    #[test]
    fn bad_params_are_named_errors() {
        let e = ArmMessage::decode(kind::STATE, &[0; 10]).unwrap_err();
        assert_eq!(e.to_string(), "STATE: 10 bytes of params, expected 58");
        let mut long = ArmMessage::Ack { of: 1 }.frame(0).params;
        long.push(0);
        assert!(matches!(
            ArmMessage::decode(kind::ACK, &long),
            Err(WireError::Length { .. })
        ));
        let mut nan = Vec::new();
        nan.extend_from_slice(&f64::NAN.to_le_bytes());
        nan.extend_from_slice(&[0; 50]);
        let e = ArmMessage::decode(kind::STATUS, &nan).unwrap_err();
        assert!(
            matches!(e, WireError::NotFinite { field: "t_s", .. }),
            "{e}"
        );
        let e = ArmMessage::decode(0x7E, &[]).unwrap_err();
        assert_eq!(e.to_string(), "unknown message kind 0x7e from the arm");
        let e = TriadMessage::decode(kind::FAULT, &[1, 2, 0xC3, 0x28]).unwrap_err();
        assert!(matches!(e, WireError::NotUtf8 { .. }), "{e}");
        let e = ArmMessage::decode(kind::NAK, &[1, 99, 0]).unwrap_err();
        assert!(matches!(e, WireError::UnknownCode { value: 99, .. }), "{e}");
        let e = ArmCommand::decode(kind::MOVE_SEGMENTS, &[0, 0, 0, 0, 200]).unwrap_err();
        assert!(
            matches!(e, WireError::TooManySegments { got: 200, .. }),
            "{e}"
        );
    }

    #[test]
    fn random_params_never_panic() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..200_000 {
            let kind: u8 = rng.random();
            let n = rng.random_range(0..80);
            let params: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            let _ = ArmCommand::decode(kind, &params);
            let _ = ArmMessage::decode(kind, &params);
            let _ = TriadCommand::decode(kind, &params);
            let _ = TriadMessage::decode(kind, &params);
        }
    }

    #[test]
    fn random_bytes_on_the_wire_never_read_as_a_motion() {
        // Noise with headers and plausible lengths in it, through the decoder as a driver
        // reads it: the CRC keeps every message out, motions above all.
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut d = Decoder::new();
        let (mut frames, mut messages) = (0, 0);
        for _ in 0..50_000 {
            let n = rng.random_range(0..64);
            let mut bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            if rng.random_bool(0.3) {
                bytes.extend_from_slice(&super::super::frame::HEADER);
                bytes.push(super::super::frame::id::ARM);
                bytes.extend_from_slice(&61u16.to_le_bytes());
                bytes.push(kind::MOTION_DONE);
            }
            d.push(&bytes);
            while let Some(r) = d.next_frame() {
                if let Ok(f) = r {
                    frames += 1;
                    if let Ok(m) = ArmMessage::decode(f.kind, &f.params) {
                        messages += 1;
                        assert!(
                            !matches!(m, ArmMessage::MotionDone { .. }),
                            "noise read as {m:?}"
                        );
                    }
                }
            }
        }
        assert!(d.stats().bad_crc > 1000, "{:?}", d.stats());
        assert!(
            frames <= 2 && messages <= 2,
            "{frames} frames, {messages} messages"
        );
    }

    #[test]
    fn a_long_string_is_cut_at_a_character_boundary() {
        let m = ArmMessage::Fault {
            code: 1,
            message: "é".repeat(200),
        };
        let f = m.frame(0);
        match ArmMessage::decode(f.kind, &f.params).unwrap() {
            ArmMessage::Fault { message, .. } => {
                assert_eq!(message.len(), 254);
                assert!(message.chars().all(|c| c == 'é'));
            }
            other => panic!("{other:?}"),
        }
    }
}
