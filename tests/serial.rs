//! The serial wire on real pseudo-terminals (issue 17's first part): frames of every byte value
//! cross a pty exactly, in both directions, through a port opened by its path the way a driver
//! opens a device, and the decoder resynchronises on the far side after garbage on the line.
//! The drivers and emulators that will talk over this are not built yet.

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
