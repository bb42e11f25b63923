//! The arm controller of `docs/protocols/arm.md` as a sans-I/O state machine: frames from the
//! host and the clock in, reply frames and actions on the simulated arm out. The emulator's I/O
//! shell (a pseudo-terminal, the simulator's arm) is built on it; every rule of the protocol is
//! here, testable with plain values and an explicit clock.
//!
//! The rules it keeps:
//! - every command is answered (`ACK`, `NAK` with a refusal, or its reply), with the command's
//!   sequence number;
//! - `ESTOP` overtakes every frame that arrived with it or before it and is still queued;
//! - the watchdog: no frame from the host for [`ControllerConfig::watchdog_s`] stops the arm
//!   and latches (armed by the host's first frame);
//! - a latched stop refuses motion until `RESET_STOP`;
//! - a motion is assembled from `MOVE_BEGIN` and `MOVE_SEGMENTS`, checked (its start is where
//!   the arm is, its speeds and accelerations within the limits, its timing one a planner could
//!   make) and run by `MOVE_START`, once: a repeated `MOVE_START` is acknowledged and starts
//!   nothing.

use crate::drivers::serial::frame::{Frame, id};
use crate::drivers::serial::messages::{
    ArmCommand, ArmMessage, ArmState, Ending, Identity, Joints, Refusal, Segment, kind,
    trajectory_of,
};
use crate::engine::planning::trajectory::TimedTrajectory;

/// How far a motion's start may be from the arm's joints, rad.
pub const START_TOLERANCE_RAD: f64 = 1e-3;

/// The controller's fixed settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    pub identity: Identity,
    /// Speed and acceleration limits per joint (rad/s, rad/s²).
    pub limits: (Joints, Joints),
    /// Silence from the host after which the arm is stopped and the stop latched, s.
    pub watchdog_s: f64,
}

/// What the shell must do to the arm.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Follow `trajectory` as motion `motion`; report its end with
    /// [`ArmController::motion_ended`].
    Follow {
        motion: u16,
        trajectory: TimedTrajectory,
    },
    /// End the motion now, where the arm is (`STOP`).
    Stop,
    /// Stop now (`ESTOP`, the watchdog); the controller holds the latch.
    Estop,
    /// The latch is cleared: the arm may move again.
    ResetStop,
}

/// What one step of the controller produced.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Output {
    pub frames: Vec<Frame>,
    pub actions: Vec<Action>,
}

/// A motion being assembled.
#[derive(Debug, Clone, PartialEq)]
struct Building {
    motion: u16,
    start: Joints,
    segments: Vec<Option<Segment>>,
}

/// The controller's state.
#[derive(Debug, Clone)]
pub struct ArmController {
    config: ControllerConfig,
    /// When the host was last heard, s; `None` before its first frame and after the watchdog
    /// fired (until it is heard again).
    last_heard_s: Option<f64>,
    /// Why a stop is latched.
    latched: Option<Ending>,
    building: Option<Building>,
    running: Option<u16>,
    /// A `STOP` asked of the running motion.
    stop_asked: bool,
    /// The last motion started (a repeated `MOVE_START` of it starts nothing).
    started: Option<u16>,
    /// The sequence number of the controller's own messages.
    seq: u8,
}

impl ArmController {
    pub fn new(config: ControllerConfig) -> ArmController {
        ArmController {
            config,
            last_heard_s: None,
            latched: None,
            building: None,
            running: None,
            stop_asked: false,
            started: None,
            seq: 0,
        }
    }

    /// Why a stop is latched, if one is.
    pub fn latched(&self) -> Option<Ending> {
        self.latched
    }

    /// The motion running, if one is.
    pub fn running(&self) -> Option<u16> {
        self.running
    }

    /// Frames that arrived from the host, in order: the `ESTOP`s among them are handled
    /// first, then the rest in order. `arm` is the arm's state now (its `latched` is the
    /// controller's).
    pub fn receive(&mut self, now_s: f64, frames: &[Frame], arm: &ArmState) -> Output {
        let mut out = Output::default();
        let ours: Vec<&Frame> = frames.iter().filter(|f| f.id == id::ARM).collect();
        if !ours.is_empty() {
            self.last_heard_s = Some(now_s);
        }
        let (estops, rest): (Vec<&Frame>, Vec<&Frame>) =
            ours.into_iter().partition(|f| f.kind == kind::ESTOP);
        for f in estops.into_iter().chain(rest) {
            self.handle(f, arm, &mut out);
        }
        out
    }

    /// The clock moved on: fires the watchdog when the host has been silent too long.
    pub fn tick(&mut self, now_s: f64) -> Output {
        let mut out = Output::default();
        if let Some(heard) = self.last_heard_s
            && now_s - heard > self.config.watchdog_s
        {
            self.last_heard_s = None;
            if self.latched.is_none() {
                self.latched = Some(Ending::Watchdog);
            }
            self.building = None;
            out.actions.push(Action::Estop);
        }
        out
    }

    /// A fault in the controller (a drive, an encoder): the arm is stopped, the stop latched,
    /// and `FAULT` sent; the motion running ends with `MOTION_DONE` ending `fault`.
    pub fn fault(&mut self, code: u8, message: &str) -> Output {
        self.latched = Some(Ending::Fault);
        self.building = None;
        let frame = self.unsolicited(ArmMessage::Fault {
            code,
            message: message.to_string(),
        });
        Output {
            frames: vec![frame],
            actions: vec![Action::Estop],
        }
    }

    /// The shell's motion ended (`completed`: it reached its end), at `t_s` and `joints`: the
    /// `MOTION_DONE` to send, its ending worded from why it stopped.
    pub fn motion_ended(
        &mut self,
        motion: u16,
        completed: bool,
        t_s: f64,
        joints: Joints,
    ) -> Option<Frame> {
        if self.running != Some(motion) {
            return None;
        }
        self.running = None;
        let ending = match (completed, self.latched) {
            (true, _) => Ending::Completed,
            (false, Some(latched)) => latched,
            (false, None) if self.stop_asked => Ending::Stopped,
            // The arm stopped by itself: a fault.
            (false, None) => {
                self.latched = Some(Ending::Fault);
                Ending::Fault
            }
        };
        self.stop_asked = false;
        Some(self.unsolicited(ArmMessage::MotionDone {
            motion,
            ending,
            t_s,
            joints,
        }))
    }

    /// The periodic `STATUS` frame for the arm's state now.
    pub fn status(&mut self, arm: &ArmState) -> Frame {
        let state = self.state(arm);
        self.unsolicited(ArmMessage::Status(state))
    }

    fn state(&self, arm: &ArmState) -> ArmState {
        ArmState {
            latched: self.latched.is_some(),
            ..*arm
        }
    }

    fn unsolicited(&mut self, m: ArmMessage) -> Frame {
        let f = m.frame(self.seq);
        self.seq = self.seq.wrapping_add(1);
        f
    }

    fn handle(&mut self, f: &Frame, arm: &ArmState, out: &mut Output) {
        let reply = |m: ArmMessage| m.frame(f.seq);
        let nak = |refusal: Refusal, message: String| {
            ArmMessage::Nak {
                of: f.kind,
                refusal,
                message,
            }
            .frame(f.seq)
        };
        let command = match ArmCommand::decode(f.kind, &f.params) {
            Ok(c) => c,
            Err(e) => {
                let refusal = if matches!(
                    e,
                    crate::drivers::serial::messages::WireError::UnknownKind { .. }
                ) {
                    Refusal::UnknownCommand
                } else {
                    Refusal::Malformed
                };
                out.frames.push(nak(refusal, e.to_string()));
                return;
            }
        };
        let ack = ArmMessage::Ack { of: f.kind };
        let answer = match command {
            ArmCommand::Identify => reply(ArmMessage::Identity(self.config.identity.clone())),
            ArmCommand::Heartbeat => reply(ack),
            ArmCommand::ReadState => reply(ArmMessage::State(self.state(arm))),
            ArmCommand::ReadLimits => reply(ArmMessage::Limits {
                speed: self.config.limits.0,
                accel: self.config.limits.1,
            }),
            ArmCommand::Estop => {
                if self.latched.is_none() {
                    self.latched = Some(Ending::Estopped);
                }
                self.building = None;
                out.actions.push(Action::Estop);
                reply(ack)
            }
            ArmCommand::ResetStop => {
                self.latched = None;
                out.actions.push(Action::ResetStop);
                reply(ack)
            }
            ArmCommand::Stop => {
                if self.running.is_some() {
                    self.stop_asked = true;
                    out.actions.push(Action::Stop);
                }
                self.building = None;
                reply(ack)
            }
            ArmCommand::MoveBegin {
                motion,
                segments,
                start,
            } => match self.begin(motion, segments, start, arm) {
                Ok(()) => reply(ack),
                Err((refusal, message)) => nak(refusal, message),
            },
            ArmCommand::MoveSegments {
                motion,
                first,
                segments,
            } => match self.segments(motion, first, segments) {
                Ok(()) => reply(ack),
                Err((refusal, message)) => nak(refusal, message),
            },
            ArmCommand::MoveStart { motion } => match self.start(motion, arm, out) {
                Ok(()) => reply(ack),
                Err((refusal, message)) => nak(refusal, message),
            },
        };
        out.frames.push(answer);
    }

    fn refuse_motion(&self) -> Result<(), (Refusal, String)> {
        if let Some(why) = self.latched {
            return Err((
                Refusal::Latched,
                format!("a stop is latched ({why:?}): send RESET_STOP first"),
            ));
        }
        if let Some(m) = self.running {
            return Err((Refusal::Busy, format!("motion {m} is running")));
        }
        Ok(())
    }

    fn begin(
        &mut self,
        motion: u16,
        segments: u16,
        start: Joints,
        arm: &ArmState,
    ) -> Result<(), (Refusal, String)> {
        self.refuse_motion()?;
        if segments == 0 {
            return Err((Refusal::Malformed, "a motion needs a segment".into()));
        }
        let off = (0..6)
            .map(|j| (start[j] - arm.joints[j]).abs())
            .fold(0.0, f64::max);
        if off > START_TOLERANCE_RAD {
            return Err((
                Refusal::Limits,
                format!("the motion starts {off:.4} rad from where the arm is"),
            ));
        }
        self.building = Some(Building {
            motion,
            start,
            segments: vec![None; segments as usize],
        });
        Ok(())
    }

    fn segments(
        &mut self,
        motion: u16,
        first: u16,
        segments: Vec<Segment>,
    ) -> Result<(), (Refusal, String)> {
        let Some(b) = self.building.as_mut().filter(|b| b.motion == motion) else {
            return Err((
                Refusal::NoSuchMotion,
                format!("motion {motion} was not begun"),
            ));
        };
        let first = first as usize;
        if first + segments.len() > b.segments.len() {
            return Err((
                Refusal::Malformed,
                format!(
                    "segments {first}..{} of a motion of {}",
                    first + segments.len(),
                    b.segments.len()
                ),
            ));
        }
        for (i, s) in segments.into_iter().enumerate() {
            b.segments[first + i] = Some(s);
        }
        Ok(())
    }

    fn start(
        &mut self,
        motion: u16,
        arm: &ArmState,
        out: &mut Output,
    ) -> Result<(), (Refusal, String)> {
        let building = self.building.as_ref().filter(|b| b.motion == motion);
        if building.is_none() && self.started == Some(motion) {
            // A repeat (the host did not hear the first ACK): acknowledged, nothing starts.
            return Ok(());
        }
        self.refuse_motion()?;
        let Some(b) = building else {
            return Err((
                Refusal::NoSuchMotion,
                format!("motion {motion} was not begun"),
            ));
        };
        let missing = b.segments.iter().filter(|s| s.is_none()).count();
        if missing > 0 {
            return Err((
                Refusal::NoSuchMotion,
                format!("motion {motion} lacks {missing} segments"),
            ));
        }
        let segments: Vec<Segment> = b.segments.iter().flatten().copied().collect();
        let trajectory = trajectory_of(b.start, &segments)
            .map_err(|e| (Refusal::Malformed, format!("motion {motion}: {e}")))?;
        self.within_limits(&trajectory)
            .map_err(|m| (Refusal::Limits, format!("motion {motion}: {m}")))?;
        let off = (0..6)
            .map(|j| (trajectory.waypoints[0][j] - arm.joints[j]).abs())
            .fold(0.0, f64::max);
        if off > START_TOLERANCE_RAD {
            return Err((
                Refusal::Limits,
                format!("the motion starts {off:.4} rad from where the arm is"),
            ));
        }
        self.building = None;
        self.running = Some(motion);
        self.started = Some(motion);
        self.stop_asked = false;
        out.actions.push(Action::Follow { motion, trajectory });
        Ok(())
    }

    /// Each segment's peak speed and acceleration per joint, against the limits (a relative
    /// slack of 1e-9 for the host's rounding).
    fn within_limits(&self, t: &TimedTrajectory) -> Result<(), String> {
        let (speed, accel) = &self.config.limits;
        for (i, ta) in t.accel_s().iter().enumerate() {
            let total = t.times_s[i + 1] - t.times_s[i];
            if total <= 0.0 {
                continue;
            }
            // The trapezoid's peak normalised speed and acceleration.
            let v = 1.0 / (total - ta);
            let a = v / ta;
            for j in 0..6 {
                let d = (t.waypoints[i + 1][j] - t.waypoints[i][j]).abs();
                if d * v > speed[j] * (1.0 + 1e-9) {
                    return Err(format!(
                        "segment {i}: joint {j} at {:.4} rad/s, over its {:.4}",
                        d * v,
                        speed[j]
                    ));
                }
                if d * a > accel[j] * (1.0 + 1e-9) {
                    return Err(format!(
                        "segment {i}: joint {j} at {:.4} rad/s², over its {:.4}",
                        d * a,
                        accel[j]
                    ));
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drivers::serial::messages::{MAX_SEGMENTS_PER_FRAME, PROTOCOL_VERSION, segments_of};

    const SPEED: Joints = [1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
    const ACCEL: Joints = [2.0, 2.0, 2.0, 4.0, 4.0, 4.0];

    fn controller() -> ArmController {
        ArmController::new(ControllerConfig {
            identity: Identity {
                vendor: "tubedock".into(),
                model: "emulated arm".into(),
                firmware: "test".into(),
                protocol: PROTOCOL_VERSION,
            },
            limits: (SPEED, ACCEL),
            watchdog_s: 0.1,
        })
    }

    fn at(joints: Joints) -> ArmState {
        ArmState {
            t_s: 0.0,
            joints,
            moving: false,
            latched: false,
        }
    }

    fn frame(c: ArmCommand, seq: u8) -> Frame {
        c.frame(seq).unwrap()
    }

    fn read(f: &Frame) -> ArmMessage {
        ArmMessage::decode(f.kind, &f.params).unwrap()
    }

    /// The frames that send `t` as motion `motion`, MOVE_START last.
    fn motion_frames(motion: u16, t: &TimedTrajectory) -> Vec<Frame> {
        let (start, segments) = segments_of(t);
        let mut out = vec![frame(
            ArmCommand::MoveBegin {
                motion,
                segments: segments.len() as u16,
                start,
            },
            1,
        )];
        for (i, chunk) in segments.chunks(MAX_SEGMENTS_PER_FRAME).enumerate() {
            out.push(frame(
                ArmCommand::MoveSegments {
                    motion,
                    first: (i * MAX_SEGMENTS_PER_FRAME) as u16,
                    segments: chunk.to_vec(),
                },
                2 + i as u8,
            ));
        }
        out.push(frame(ArmCommand::MoveStart { motion }, 100));
        out
    }

    fn long_path() -> TimedTrajectory {
        let path: Vec<Joints> = (0..40)
            .map(|i| {
                let x = i as f64 * 0.01;
                [x, -x, 0.5 * x, 0.0, x, 0.0]
            })
            .collect();
        TimedTrajectory::new(&path, &SPEED, &ACCEL).unwrap()
    }

    #[test]
    fn queries_are_answered_with_their_sequence_numbers() {
        let mut c = controller();
        let out = c.receive(
            0.0,
            &[
                frame(ArmCommand::Identify, 7),
                frame(ArmCommand::Heartbeat, 8),
                frame(ArmCommand::ReadState, 9),
                frame(ArmCommand::ReadLimits, 10),
            ],
            &at([0.0; 6]),
        );
        let seqs: Vec<u8> = out.frames.iter().map(|f| f.seq).collect();
        assert_eq!(seqs, [7, 8, 9, 10]);
        assert!(matches!(read(&out.frames[0]), ArmMessage::Identity(_)));
        assert_eq!(
            read(&out.frames[1]),
            ArmMessage::Ack {
                of: kind::HEARTBEAT
            }
        );
        assert_eq!(read(&out.frames[2]), ArmMessage::State(at([0.0; 6])));
        assert_eq!(
            read(&out.frames[3]),
            ArmMessage::Limits {
                speed: SPEED,
                accel: ACCEL
            }
        );
        assert!(out.actions.is_empty());
    }

    #[test]
    fn a_motion_sent_in_frames_runs_once_exactly_as_planned() {
        let mut c = controller();
        let t = long_path();
        let out = c.receive(0.0, &motion_frames(3, &t), &at([0.0; 6]));
        assert!(
            out.frames
                .iter()
                .all(|f| matches!(read(f), ArmMessage::Ack { .. })),
            "{out:?}"
        );
        assert_eq!(
            out.actions,
            [Action::Follow {
                motion: 3,
                trajectory: t.clone()
            }]
        );
        // A repeated MOVE_START (the ACK was lost) is acknowledged and starts nothing.
        let again = c.receive(
            0.01,
            &[frame(ArmCommand::MoveStart { motion: 3 }, 101)],
            &at([0.0; 6]),
        );
        assert_eq!(
            read(&again.frames[0]),
            ArmMessage::Ack {
                of: kind::MOVE_START
            }
        );
        assert!(again.actions.is_empty());
        // Another motion while it runs is refused.
        let busy = c.receive(0.02, &motion_frames(4, &t)[..1], &at([0.0; 6]));
        assert!(matches!(
            read(&busy.frames[0]),
            ArmMessage::Nak {
                refusal: Refusal::Busy,
                ..
            }
        ));
        let done = c
            .motion_ended(3, true, 5.0, *t.waypoints.last().unwrap())
            .unwrap();
        assert!(matches!(
            read(&done),
            ArmMessage::MotionDone {
                motion: 3,
                ending: Ending::Completed,
                ..
            }
        ));
        assert_eq!(c.running(), None);
    }

    #[test]
    fn an_estop_overtakes_the_frames_queued_with_it_and_latches() {
        let mut c = controller();
        let t = long_path();
        let mut frames = motion_frames(1, &t);
        frames.push(frame(ArmCommand::Estop, 200));
        let out = c.receive(0.0, &frames, &at([0.0; 6]));
        // ESTOP answered first; every motion command after it refused as latched.
        assert_eq!(out.frames[0].seq, 200);
        assert_eq!(out.actions, [Action::Estop]);
        assert!(out.frames[1..].iter().all(|f| matches!(
            read(f),
            ArmMessage::Nak {
                refusal: Refusal::Latched | Refusal::NoSuchMotion,
                ..
            }
        )));
        assert_eq!(c.latched(), Some(Ending::Estopped));
        let state = c.receive(0.01, &[frame(ArmCommand::ReadState, 1)], &at([0.0; 6]));
        assert!(matches!(read(&state.frames[0]), ArmMessage::State(s) if s.latched));
        // Until reset.
        let reset = c.receive(0.02, &[frame(ArmCommand::ResetStop, 2)], &at([0.0; 6]));
        assert_eq!(reset.actions, [Action::ResetStop]);
        let out = c.receive(0.03, &motion_frames(2, &t), &at([0.0; 6]));
        assert!(matches!(
            out.actions[..],
            [Action::Follow { motion: 2, .. }]
        ));
    }

    #[test]
    fn the_watchdog_stops_the_arm_when_the_host_falls_silent() {
        let mut c = controller();
        let t = long_path();
        // Before the host's first frame nothing is armed.
        assert!(c.tick(10.0).actions.is_empty());
        c.receive(10.0, &motion_frames(9, &t), &at([0.0; 6]));
        c.receive(10.05, &[frame(ArmCommand::Heartbeat, 1)], &at([0.0; 6]));
        assert!(
            c.tick(10.15).actions.is_empty(),
            "100 ms after the heartbeat"
        );
        assert_eq!(c.tick(10.151).actions, [Action::Estop]);
        assert!(c.tick(10.2).actions.is_empty(), "it fires once");
        assert_eq!(c.latched(), Some(Ending::Watchdog));
        let done = c.motion_ended(9, false, 10.16, [0.1; 6]).unwrap();
        assert!(matches!(
            read(&done),
            ArmMessage::MotionDone {
                ending: Ending::Watchdog,
                ..
            }
        ));
    }

    #[test]
    fn stop_ends_a_motion_without_latching() {
        let mut c = controller();
        c.receive(0.0, &motion_frames(5, &long_path()), &at([0.0; 6]));
        let out = c.receive(0.01, &[frame(ArmCommand::Stop, 3)], &at([0.0; 6]));
        assert_eq!(out.actions, [Action::Stop]);
        let done = c.motion_ended(5, false, 0.02, [0.0; 6]).unwrap();
        assert!(matches!(
            read(&done),
            ArmMessage::MotionDone {
                ending: Ending::Stopped,
                ..
            }
        ));
        assert_eq!(c.latched(), None);
    }

    #[test]
    fn motions_the_arm_cannot_follow_are_refused() {
        let mut c = controller();
        let t = long_path();
        // The arm is elsewhere.
        let out = c.receive(0.0, &motion_frames(1, &t)[..1], &at([0.01; 6]));
        assert!(matches!(
            read(&out.frames[0]),
            ArmMessage::Nak {
                refusal: Refusal::Limits,
                ..
            }
        ));
        // Twice as fast as the limits.
        let fast = TimedTrajectory::new(
            &[[0.0; 6], [0.5; 6]],
            &SPEED.map(|v| 2.0 * v),
            &ACCEL.map(|a| 4.0 * a),
        )
        .unwrap();
        let out = c.receive(0.0, &motion_frames(2, &fast), &at([0.0; 6]));
        let last = read(out.frames.last().unwrap());
        assert!(
            matches!(
                &last,
                ArmMessage::Nak {
                    refusal: Refusal::Limits,
                    ..
                }
            ),
            "{last:?}"
        );
        assert!(out.actions.is_empty());
        // Started with a segment missing.
        let mut frames = motion_frames(3, &t);
        frames.remove(1);
        let out = c.receive(0.0, &frames, &at([0.0; 6]));
        assert!(matches!(
            read(out.frames.last().unwrap()),
            ArmMessage::Nak {
                refusal: Refusal::NoSuchMotion,
                ..
            }
        ));
        // Garbage params and unknown kinds are named.
        let bad = Frame {
            id: id::ARM,
            kind: kind::MOVE_START,
            seq: 4,
            params: vec![1],
        };
        let unknown = Frame {
            id: id::ARM,
            kind: 0x7E,
            seq: 5,
            params: vec![],
        };
        let out = c.receive(0.0, &[bad, unknown], &at([0.0; 6]));
        assert!(matches!(
            read(&out.frames[0]),
            ArmMessage::Nak {
                refusal: Refusal::Malformed,
                ..
            }
        ));
        assert!(matches!(
            read(&out.frames[1]),
            ArmMessage::Nak {
                refusal: Refusal::UnknownCommand,
                ..
            }
        ));
    }
}
