//! The arm's driver fed random bytes on a real pseudo-terminal for a minute
//! (`TUBEDOCK_FUZZ_S` to change it): garbage, frames cut short, frames with bad CRCs, and frames
//! with good CRCs of every kind with random params (answers with random sequence numbers,
//! STATUS, FAULT, MOTION_DONE for motions the host never sent), while the host keeps asking for
//! motions. The driver must never panic, never report a motion it did not receive (a motion
//! of its own reported done is the only way `follow` may succeed here, and the device never
//! sends that), and keep reconnecting (the line fails on the first bad byte, by design).

use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_serial::{SerialPort, SerialStream};
use tubedock::drivers::Arm;
use tubedock::drivers::serial::arm::SerialArm;
use tubedock::drivers::serial::frame::{Decoder, Frame, encode, id};
use tubedock::drivers::serial::line::Opener;
use tubedock::drivers::serial::messages::{ArmCommand, ArmMessage, Identity, kind};
use tubedock::engine::planning::trajectory::TimedTrajectory;

/// A frame of a random kind (the arm's replies and unsolicited messages, and others) with
/// random params, its CRC good.
fn random_frame(rng: &mut ChaCha8Rng, host_motions: &[u16]) -> Frame {
    let kinds = [
        0x80, 0x81, 0x82, 0x83, 0x8F, 0xA0, 0xA1, 0xA2, 0xA3, 0x84, 0x55, 0xFF,
    ];
    let kind = kinds[rng.random::<u32>() as usize % kinds.len()];
    let n = rng.random::<u32>() as usize % 120;
    let mut params: Vec<u8> = (0..n).map(|_| rng.random()).collect();
    // A MOTION_DONE that reads, for a motion the host never sent.
    if kind == 0xA1 && rng.random::<f64>() < 0.5 {
        let mut motion: u16 = rng.random();
        while host_motions.contains(&motion) {
            motion = motion.wrapping_add(1);
        }
        params = ArmMessage::MotionDone {
            motion,
            ending: tubedock::drivers::serial::messages::Ending::Completed,
            t_s: 1.0,
            joints: [0.0; 6],
        }
        .frame(0)
        .params;
    }
    Frame {
        id: if rng.random::<f64>() < 0.95 {
            id::ARM
        } else {
            rng.random()
        },
        kind,
        seq: rng.random(),
        params,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_driver_fed_random_bytes_for_a_minute_never_panics_nor_reports_a_motion_it_did_not_get() {
    let seconds: f64 = std::env::var("TUBEDOCK_FUZZ_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(60.0);
    let (mut device, slave) = SerialStream::pair().unwrap();
    let path = slave.name().unwrap();
    // The device's own hold on the slave: the host's closes are not hangups (as on a real
    // line).
    let _held = slave;
    let arm = SerialArm::open(
        Opener::Path {
            path: path.clone().into(),
            baud: 1_000_000,
        },
        tokio::sync::broadcast::channel(1024).0,
    );
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let motions = std::sync::Arc::new(std::sync::Mutex::new(Vec::<u16>::new()));
    let seen = motions.clone();
    let fuzzer = tokio::spawn(async move {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut d = Decoder::new();
        let mut buf = [0u8; 4096];
        let (mut sent, mut answered) = (0u64, 0u64);
        while Instant::now() < deadline {
            // Read what the host sent (motion ids, to never report them), answering IDENTIFY
            // well now and then so that the line comes up and the host sends motions.
            if let Ok(Ok(n)) =
                tokio::time::timeout(Duration::from_millis(2), device.read(&mut buf)).await
                && n > 0
            {
                d.push(&buf[..n]);
                while let Some(r) = d.next_frame() {
                    let Ok(f) = r else { continue };
                    if let Ok(ArmCommand::MoveBegin { motion, .. }) =
                        ArmCommand::decode(f.kind, &f.params)
                    {
                        seen.lock().unwrap().push(motion);
                    }
                    let good = match f.kind {
                        kind::IDENTIFY => Some(ArmMessage::Identity(Identity {
                            vendor: "fuzz".into(),
                            model: "random".into(),
                            firmware: "0".into(),
                            protocol: 1,
                        })),
                        kind::READ_LIMITS => Some(ArmMessage::Limits {
                            speed: [1.0; 6],
                            accel: [2.0; 6],
                        }),
                        other if rng.random::<f64>() < 0.7 => Some(ArmMessage::Ack { of: other }),
                        _ => None,
                    };
                    if let Some(m) = good
                        && rng.random::<f64>() < 0.9
                    {
                        let _ = device.write_all(&encode(&m.frame(f.seq)).unwrap()).await;
                        answered += 1;
                    }
                }
            }
            // Then, now and then (so that the line is sometimes up long enough for motions to
            // begin), noise of one kind or another.
            if rng.random::<f64>() > 0.05 {
                continue;
            }
            let host = seen.lock().unwrap().clone();
            let bytes: Vec<u8> = match rng.random::<u32>() % 4 {
                0 => (0..rng.random::<u32>() % 64)
                    .map(|_| rng.random())
                    .collect(),
                1 => {
                    let mut b = encode(&random_frame(&mut rng, &host)).unwrap();
                    let i = rng.random::<u32>() as usize % b.len();
                    b[i] ^= 1 + rng.random::<u8>() % 255;
                    b
                }
                2 => {
                    let b = encode(&random_frame(&mut rng, &host)).unwrap();
                    b[..rng.random::<u32>() as usize % b.len()].to_vec()
                }
                _ => encode(&random_frame(&mut rng, &host)).unwrap(),
            };
            if device.write_all(&bytes).await.is_ok() {
                sent += bytes.len() as u64;
            }
        }
        (sent, answered)
    });
    // The host asks for motions all the while; none may succeed.
    let mut tries = 0u64;
    let mut errors = std::collections::BTreeMap::<String, u64>::new();
    while Instant::now() < deadline {
        let q = arm.state().joints;
        let mut goal = q;
        goal[0] += 0.1;
        let (v, a) = ([1.0; 6], [2.0; 6]);
        let t = TimedTrajectory::new(&[q, goal], &v, &a).unwrap();
        match tokio::time::timeout(Duration::from_secs(10), arm.follow(t)).await {
            Ok(Ok(outcome)) => panic!("the driver reported a motion it never got: {outcome:?}"),
            Ok(Err(e)) => {
                let class: String = e.to_string().chars().take(40).collect();
                *errors.entry(class).or_default() += 1;
            }
            Err(_) => panic!("follow() hung for 10 s"),
        }
        tries += 1;
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let (sent, answered) = fuzzer.await.unwrap();
    let status = arm.status();
    eprintln!(
        "fuzz: {seconds} s, {sent} bytes sent, {answered} good answers, {tries} motions refused; link errors {:?}",
        status.errors
    );
    eprintln!("fuzz: how the motions failed: {errors:?}");
    assert!(tries > 10, "the host kept asking");
    assert!(
        status.errors.get("disconnects").copied().unwrap_or(0) > 10,
        "the line failed and was opened again, over and over: {:?}",
        status.errors
    );
    let begun = motions.lock().unwrap().len();
    eprintln!("fuzz: {begun} motions reached the device as MOVE_BEGIN");
    assert!(
        begun > 0,
        "the noise let some motions begin, so their ends were fuzzed too"
    );
}
