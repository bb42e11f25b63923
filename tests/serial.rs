//! The serial wire on real pseudo-terminals (issue 17's first part): frames of every byte value
//! cross a pty exactly, in both directions, through a port opened by its path the way a driver
//! opens a device, and the decoder resynchronises on the far side after garbage on the line.
//! Then the arm's driver (`SerialArm`) against the emulated controller (`sim::emulator`) on a
//! pty, the simulator's arm behind it: a motion as in process, an e-stop, the watchdog when the
//! host goes, a pulled cable. The triad, the camera and reconnection are not built yet.

use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_serial::{SerialPort, SerialPortBuilderExt, SerialStream};
use tubedock::drivers::serial::frame::{Decoder, Frame, encode, id};
use tubedock::drivers::serial::messages::{ArmCommand, ArmMessage, ArmState};

/// Frames whose params hold every byte value (the tty's control characters among them: XON,
/// XOFF, CR, ^C, ^D, DEL), and the header's own bytes.
fn frames() -> Vec<Frame> {
    let all: Vec<u8> = (0..=255).collect();
    let mut out = vec![
        Frame {
            id: id::ARM,
            kind: 0x11,
            seq: 0,
            params: all.clone(),
        },
        Frame {
            id: id::TRIAD,
            kind: 0x84,
            seq: 0x13,
            params: vec![
                0xFF, 0xFF, 0xFD, 0x00, 0x0D, 0x0A, 0x11, 0x13, 0x03, 0x04, 0x7F,
            ],
        },
    ];
    for seq in 0..40u8 {
        let mut params = all.clone();
        params.rotate_left(seq as usize * 7 % 256);
        params.truncate(seq as usize * 5);
        out.push(Frame {
            id: id::ARM,
            kind: 0xA0,
            seq,
            params,
        });
    }
    out
}

/// Reads from `port` until `n` frames decode (or 10 s pass).
async fn read_frames(port: &mut SerialStream, n: usize) -> (Vec<Frame>, Decoder) {
    let mut d = Decoder::new();
    let mut got = Vec::new();
    let mut buf = [0u8; 512];
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    while got.len() < n {
        let read = tokio::time::timeout_at(deadline, port.read(&mut buf))
            .await
            .unwrap_or_else(|_| panic!("only {} of {n} frames in 10 s", got.len()))
            .unwrap();
        assert!(read > 0, "the pty closed");
        d.push(&buf[..read]);
        while let Some(r) = d.next_frame() {
            if let Ok(f) = r {
                got.push(f);
            }
        }
    }
    (got, d)
}

/// Writes `bytes` in uneven chunks, as a UART's FIFO would hand them over.
async fn write_chunked(port: &mut SerialStream, bytes: &[u8]) {
    for chunk in bytes.chunks(97) {
        port.write_all(chunk).await.unwrap();
        tokio::task::yield_now().await;
    }
    port.flush().await.unwrap();
}

#[tokio::test]
async fn frames_cross_a_pseudo_terminal_byte_exact_after_garbage() {
    let (mut master, mut slave) = SerialStream::pair().unwrap();
    let sent = frames();
    let mut wire = Vec::new();
    for (i, f) in sent.iter().enumerate() {
        if i % 3 == 0 {
            // Noise on the line, a header and a cut frame among it.
            wire.extend_from_slice(&[0x00, 0xFF, 0x13, 0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x40]);
            let cut = encode(f).unwrap();
            wire.extend_from_slice(&cut[..cut.len() / 2]);
        }
        wire.extend_from_slice(&encode(f).unwrap());
    }
    let writer = tokio::spawn(async move {
        write_chunked(&mut master, &wire).await;
        master
    });
    let (got, d) = read_frames(&mut slave, sent.len()).await;
    let _master = writer.await.unwrap();
    assert_eq!(got, sent);
    let s = d.stats();
    assert!(s.garbage_bytes > 0 || s.bad_crc > 0, "{s:?}");
    eprintln!(
        "pty: {} frames through, {} garbage bytes and {} bad CRCs dropped",
        s.frames, s.garbage_bytes, s.bad_crc
    );
}

#[tokio::test]
async fn a_port_opened_by_its_path_carries_commands_and_replies() {
    // The emulator's side keeps the master; the host opens the device by path, as a driver
    // opens /dev/ttyUSB0 or a /dev/serial/by-id link.
    let (mut device, slave) = SerialStream::pair().unwrap();
    let path = slave.name().expect("a pty slave has a path");
    drop(slave);
    let mut host = tokio_serial::new(&path, 1_000_000)
        .timeout(Duration::from_millis(100))
        .open_native_async()
        .unwrap_or_else(|e| panic!("cannot open {path}: {e}"));
    // Host → device: a command.
    let command = ArmCommand::ReadState;
    write_chunked(&mut host, &encode(&command.frame(5).unwrap()).unwrap()).await;
    let (frames, _) = read_frames(&mut device, 1).await;
    assert_eq!(frames[0].seq, 5);
    assert_eq!(
        ArmCommand::decode(frames[0].kind, &frames[0].params).unwrap(),
        command
    );
    // Device → host: its reply, with the command's sequence number.
    let reply = ArmMessage::State(ArmState {
        t_s: 12.5,
        joints: [0.0, -0.5, 1.0, 0.0, 1.25, 0.0],
        moving: false,
        latched: false,
    });
    write_chunked(&mut device, &encode(&reply.frame(5)).unwrap()).await;
    let (frames, _) = read_frames(&mut host, 1).await;
    assert_eq!(frames[0].seq, 5);
    assert_eq!(
        ArmMessage::decode(frames[0].kind, &frames[0].params).unwrap(),
        reply
    );
}

// ---- The arm driver against the emulated controller, over a pty.

use std::sync::Arc;

use tubedock::drivers::serial::arm::SerialArm;
use tubedock::drivers::serial::messages::{Identity, PROTOCOL_VERSION};
use tubedock::drivers::sim::{SimCell, SimClock};
use tubedock::drivers::{Arm, MotionOutcome};
use tubedock::engine::planning::trajectory::TimedTrajectory;
use tubedock::sim::emulator::arm::ControllerConfig;
use tubedock::sim::emulator::shell::serve_arm;
use tubedock::sim::world::TrueWorld;

/// A simulated cell (seed 4) at `speed` × real time, its arm at home.
fn cell(speed: f64) -> (Arc<SimCell>, tubedock::setup::Cell) {
    let c = tubedock::setup::load_cell(None).unwrap();
    let w = TrueWorld::draw(c.scenario.clone(), &c.truth, &c.arm, 4, None).unwrap();
    let home = c.scenario.arm.home_rad;
    (
        SimCell::new(w, home, SimClock::RealTime { speed }).unwrap(),
        c,
    )
}

/// The emulated controller on the master of a fresh pty, driving `sim`'s arm; the driver
/// connected to the slave by its path.
async fn emulated(sim: &Arc<SimCell>) -> (SerialArm, tokio::task::JoinHandle<std::io::Result<()>>) {
    let (device, slave) = SerialStream::pair().unwrap();
    let path = slave.name().unwrap();
    drop(slave);
    let arm = sim.hardware().arm;
    let config = ControllerConfig {
        identity: Identity {
            vendor: "tubedock".into(),
            model: "emulated arm".into(),
            firmware: env!("CARGO_PKG_VERSION").into(),
            protocol: PROTOCOL_VERSION,
        },
        limits: arm.limits(),
        watchdog_s: 0.1,
    };
    let emulator = tokio::spawn(serve_arm(
        device,
        arm,
        config,
        tubedock::sim::emulator::faults::fixed(Default::default()),
    ));
    let port = tokio_serial::new(&path, 1_000_000)
        .open_native_async()
        .unwrap();
    let driver = SerialArm::connect(port).await.unwrap();
    (driver, emulator)
}

/// From home, joint 1 a radian on, at the driver's limits: about 1.3 s of motion.
fn one_radian(
    c: &tubedock::setup::Cell,
    driver: &SerialArm,
) -> ([f64; 6], [f64; 6], TimedTrajectory) {
    let home = c.scenario.arm.home_rad;
    let mut goal = home;
    goal[0] += 1.0;
    let (v, a) = driver.limits();
    (
        home,
        goal,
        TimedTrajectory::new(&[home, goal], &v, &a).unwrap(),
    )
}

#[tokio::test]
async fn the_arm_follows_a_trajectory_over_the_wire_as_it_does_in_process() {
    let (sim, c) = cell(20.0);
    let (driver, _emulator) = emulated(&sim).await;
    assert_eq!(driver.identity().unwrap().model, "emulated arm");
    assert_eq!(driver.limits(), sim.limits());
    let home = c.scenario.arm.home_rad;
    let mut goal = home;
    goal[0] += 0.4;
    goal[2] -= 0.2;
    let (v, a) = driver.limits();
    let t = TimedTrajectory::new(&[home, goal], &v, &a).unwrap();
    let started = std::time::Instant::now();
    let outcome = driver.follow(t.clone()).await.unwrap();
    assert_eq!(outcome, MotionOutcome::Completed { joints: goal });
    // The simulated arm followed the very trajectory: it is where the in-process driver ends.
    assert_eq!(sim.hardware().arm.state().joints, t.sample(t.duration_s()));
    assert!(driver.state().t_s > 0.0, "STATUS reached the driver");
    let mut trips: Vec<f64> = Vec::new();
    for _ in 0..50 {
        trips.push(driver.round_trip().await.unwrap().as_secs_f64() * 1e3);
    }
    trips.sort_by(f64::total_cmp);
    eprintln!(
        "command round trip over the pty: median {:.2} ms, max {:.2} ms (50 heartbeats)",
        trips[25], trips[49]
    );
    eprintln!(
        "a {:.2} s motion (simulated, at 20x) over the pty took {:.0} ms",
        t.duration_s(),
        started.elapsed().as_secs_f64() * 1e3
    );
}

#[tokio::test]
async fn an_estop_from_the_driver_stops_the_motion_and_latches() {
    let (sim, c) = cell(1.0);
    let (driver, _emulator) = emulated(&sim).await;
    let driver = Arc::new(driver);
    let (home, goal, t) = one_radian(&c, &driver);
    let d = driver.clone();
    let stopper = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(300)).await;
        let at = std::time::Instant::now();
        d.stop();
        at
    });
    let outcome = driver.follow(t.clone()).await.unwrap();
    let pressed = stopper.await.unwrap();
    let MotionOutcome::Stopped { joints, .. } = outcome else {
        panic!("not stopped: {outcome:?}");
    };
    assert!(joints[0] > home[0] && joints[0] < goal[0], "{joints:?}");
    eprintln!(
        "e-stop to MOTION_DONE on the driver: {:.0} ms",
        pressed.elapsed().as_secs_f64() * 1e3
    );
    // Latched: a motion is refused until reset.
    let (v, a) = driver.limits();
    let back = TimedTrajectory::new(&[joints, home], &v, &a).unwrap();
    let refused = driver.follow(back.clone()).await.unwrap_err().to_string();
    assert!(refused.contains("Latched"), "{refused}");
    driver.reset_stop();
    let outcome = driver.follow(back).await.unwrap();
    assert_eq!(outcome, MotionOutcome::Completed { joints: home });
}

#[tokio::test]
async fn the_controller_stops_the_arm_when_the_host_falls_silent() {
    let (sim, c) = cell(1.0);
    let (driver, _emulator) = emulated(&sim).await;
    let (_, _, t) = one_radian(&c, &driver);
    let arm = sim.hardware().arm;
    let mut states = arm.subscribe();
    let driver = Arc::new(driver);
    let d = driver.clone();
    let motion = tokio::spawn(async move { d.follow(t).await });
    // Moving: then the host dies (its task ends, its heartbeats stop, its end of the line
    // closes).
    while !arm.state().moving {
        states.changed().await.unwrap();
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let silent = std::time::Instant::now();
    motion.abort();
    drop(driver);
    // The arm stops by itself within the watchdog (100 ms) and a control step or two.
    while arm.state().moving {
        tokio::time::timeout(Duration::from_secs(2), states.changed())
            .await
            .expect("the arm never stopped")
            .unwrap();
    }
    let stopped_ms = silent.elapsed().as_secs_f64() * 1e3;
    eprintln!("host silent to arm stopped: {stopped_ms:.0} ms");
    // The watchdog, three 50 Hz control steps, and room for a loaded machine.
    assert!(
        stopped_ms < 100.0 + 3.0 * 20.0 + 100.0,
        "{stopped_ms:.0} ms"
    );
}

#[tokio::test]
async fn a_pulled_cable_fails_the_motion_and_marks_the_link_down() {
    let (sim, c) = cell(1.0);
    let (driver, emulator) = emulated(&sim).await;
    let (_, _, t) = one_radian(&c, &driver);
    let pull = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(300)).await;
        // The device end goes away: its task ends and the pty's master closes.
        emulator.abort();
    });
    let err = driver.follow(t).await.unwrap_err();
    pull.await.unwrap();
    assert!(
        matches!(err, tubedock::drivers::DriverError::Io(_)),
        "{err}"
    );
    let why = driver.link_down().expect("the link is down");
    assert!(why.contains("EOF") || why.contains("failed"), "{why}");
    assert!(
        err.to_string().contains(&why),
        "the motion fails with the line's reason: {err}"
    );
}

/// A device that never answers the first IDENTIFY: the driver asks again with a new sequence
/// number and connects.
#[tokio::test]
async fn a_lost_answer_to_a_query_is_asked_again() {
    use tubedock::drivers::serial::messages::kind;
    let (host, mut device) = tokio::io::duplex(1 << 16);
    let seen = tokio::spawn(async move {
        let mut d = Decoder::new();
        let mut buf = [0u8; 1024];
        let mut identifies = Vec::new();
        loop {
            let n = device.read(&mut buf).await.unwrap();
            if n == 0 {
                return identifies;
            }
            d.push(&buf[..n]);
            while let Some(Ok(f)) = d.next_frame() {
                let answer = match f.kind {
                    kind::IDENTIFY => {
                        identifies.push(f.seq);
                        if identifies.len() == 1 {
                            continue;
                        }
                        stub_answer(f.kind, "forgetful")
                    }
                    other => stub_answer(other, "forgetful"),
                };
                device
                    .write_all(&encode(&answer.frame(f.seq)).unwrap())
                    .await
                    .unwrap();
            }
        }
    });
    let driver = SerialArm::connect(host).await.unwrap();
    assert_eq!(driver.identity().unwrap().model, "forgetful");
    drop(driver);
    let identifies = seen.await.unwrap();
    assert_eq!(identifies.len(), 2, "{identifies:?}");
    assert_ne!(identifies[0], identifies[1], "a new sequence number");
}

/// What a stub controller called `model` answers to a command of kind `of`: who it is, limits
/// of 1 rad/s and 2 rad/s², the arm at rest at zero, and `ACK` for the rest.
fn stub_answer(of: u8, model: &str) -> ArmMessage {
    use tubedock::drivers::serial::messages::kind;
    match of {
        kind::IDENTIFY => ArmMessage::Identity(Identity {
            vendor: "test".into(),
            model: model.into(),
            firmware: "0".into(),
            protocol: PROTOCOL_VERSION,
        }),
        kind::READ_LIMITS => ArmMessage::Limits {
            speed: [1.0; 6],
            accel: [2.0; 6],
        },
        kind::READ_STATE => ArmMessage::State(ArmState {
            t_s: 0.0,
            joints: [0.0; 6],
            moving: false,
            latched: false,
        }),
        other => ArmMessage::Ack { of: other },
    }
}

/// A stub controller on a pty: answers IDENTIFY, READ_LIMITS and READ_STATE, ACKs the rest
/// after `ack_delay` (a slow controller, so that commands queue behind one another), and logs
/// every frame with when it was read (its reader never waits on its answers).
async fn stub(
    device: SerialStream,
    ack_delay: Duration,
    log: Arc<std::sync::Mutex<Vec<(std::time::Instant, u8)>>>,
) {
    use tubedock::drivers::serial::messages::kind;
    let (mut rx, mut tx) = tokio::io::split(device);
    let (frames, mut to_answer) = tokio::sync::mpsc::unbounded_channel::<Frame>();
    let answerer = tokio::spawn(async move {
        while let Some(f) = to_answer.recv().await {
            let answer = match f.kind {
                kind::IDENTIFY
                | kind::READ_LIMITS
                | kind::READ_STATE
                | kind::HEARTBEAT
                | kind::ESTOP => stub_answer(f.kind, "slow"),
                other => {
                    tokio::time::sleep(ack_delay).await;
                    stub_answer(other, "slow")
                }
            };
            if tx
                .write_all(&encode(&answer.frame(f.seq)).unwrap())
                .await
                .is_err()
            {
                return;
            }
        }
    });
    let mut d = Decoder::new();
    let mut buf = [0u8; 4096];
    loop {
        let n = match rx.read(&mut buf).await {
            Ok(n) if n > 0 => n,
            _ => break,
        };
        d.push(&buf[..n]);
        while let Some(Ok(f)) = d.next_frame() {
            log.lock()
                .unwrap()
                .push((std::time::Instant::now(), f.kind));
            let _ = frames.send(f);
        }
    }
    answerer.abort();
}

/// The e-stop overtakes a motion being queued: the driver sends it ahead of the segments
/// still to go, so the controller reads ESTOP before them (and a controller latches and
/// refuses their MOVE_START). Measured: stop() to the ESTOP frame read at the device.
#[tokio::test]
async fn an_estop_overtakes_a_queued_motion_on_the_wire() {
    use tubedock::drivers::serial::messages::kind;
    let (device, slave) = SerialStream::pair().unwrap();
    let path = slave.name().unwrap();
    let log = Arc::new(std::sync::Mutex::new(Vec::new()));
    let device_task = tokio::spawn(stub(device, Duration::from_millis(8), log.clone()));
    let port = tokio_serial::new(&path, 1_000_000)
        .open_native_async()
        .unwrap();
    let driver = Arc::new(SerialArm::connect(port).await.unwrap());
    // 60 segments: MOVE_BEGIN and four MOVE_SEGMENTS frames, each waiting 8 ms for its ACK.
    let waypoints: Vec<[f64; 6]> = (0..=60)
        .map(|i| [i as f64 * 0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
        .collect();
    let t = TimedTrajectory::new(&waypoints, &[1.0; 6], &[2.0; 6]).unwrap();
    let d = driver.clone();
    let motion = tokio::spawn(async move { d.follow(t).await });
    // Once MOVE_BEGIN is at the device, the e-stop.
    let begun = loop {
        if log
            .lock()
            .unwrap()
            .iter()
            .any(|(_, k)| *k == kind::MOVE_BEGIN)
        {
            break std::time::Instant::now();
        }
        tokio::time::sleep(Duration::from_micros(200)).await;
    };
    let pressed = std::time::Instant::now();
    driver.stop();
    let ended = tokio::time::timeout(Duration::from_secs(2), motion).await;
    let refused = ended
        .expect("the motion ended")
        .unwrap()
        .unwrap_err()
        .to_string();
    assert!(refused.contains("not started"), "{refused}");
    let log = log.lock().unwrap().clone();
    let estop = log
        .iter()
        .position(|(_, k)| *k == kind::ESTOP)
        .expect("ESTOP reached the device");
    let on_wire_ms = (log[estop].0 - pressed).as_secs_f64() * 1e3;
    let segments_after = log[estop..]
        .iter()
        .filter(|(_, k)| *k == kind::MOVE_SEGMENTS)
        .count();
    let segments_before = log[..estop]
        .iter()
        .filter(|(_, k)| *k == kind::MOVE_SEGMENTS)
        .count();
    eprintln!(
        "e-stop: stop() to the ESTOP frame read at the device {on_wire_ms:.2} ms; {segments_before} segment frames before it, {segments_after} after (of 4); MOVE_BEGIN seen {:.1} ms before the press",
        (pressed - begun).as_secs_f64() * 1e3
    );
    assert!(
        segments_before < 4,
        "the e-stop went out before the motion was all queued: {log:?}"
    );
    assert!(
        !log.iter().any(|(_, k)| *k == kind::MOVE_START),
        "the motion was never started: {log:?}"
    );
    assert!(
        segments_after <= 1,
        "at most the frame in flight went after it: {log:?}"
    );
    assert!(on_wire_ms < 20.0, "{on_wire_ms:.2} ms");
    drop(driver);
    device_task.abort();
    drop(slave);
}

/// A controller that answers two commands in swapped order: the line fails at once with that
/// reason (an answer cannot be trusted to be the one it seems), and the link is down.
#[tokio::test]
async fn answers_out_of_order_fail_the_line() {
    use tubedock::drivers::serial::messages::kind;
    let (host, mut device) = tokio::io::duplex(1 << 16);
    let device_task = tokio::spawn(async move {
        let mut d = Decoder::new();
        let mut buf = [0u8; 1024];
        let mut held: Option<Frame> = None;
        loop {
            let n = match device.read(&mut buf).await {
                Ok(n) if n > 0 => n,
                _ => return,
            };
            d.push(&buf[..n]);
            while let Some(Ok(f)) = d.next_frame() {
                let answer = stub_answer(f.kind, "swapper");
                let frame = answer.frame(f.seq);
                // The first heartbeat's answer is held back and sent after the next one's.
                if f.kind == kind::HEARTBEAT && held.is_none() {
                    held = Some(frame);
                    continue;
                }
                let mut bytes = encode(&frame).unwrap();
                if let Some(h) = held.take_if(|_| f.kind == kind::HEARTBEAT) {
                    bytes.extend(encode(&h).unwrap());
                }
                if device.write_all(&bytes).await.is_err() {
                    return;
                }
            }
        }
    });
    let driver = SerialArm::connect(host).await.unwrap();
    let mut why = None;
    for _ in 0..100 {
        why = driver.link_down();
        if why.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let why = why.expect("the line failed");
    assert!(why.contains("after a command sent later"), "{why}");
    assert_eq!(driver.status().errors.get("out_of_order"), Some(&1));
    drop(driver);
    let _ = device_task.await;
}
