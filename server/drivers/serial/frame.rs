//! The frame of every serial device here (`docs/protocols/framing.md`): Dynamixel 2.0's
//! layout and CRC, with a sequence number.
//!
//! ```text
//! FF FF FD 00 | id | len (u16 LE) | kind | seq | params… | crc (u16 LE)
//! ```
//!
//! `len` counts the bytes after itself: kind, seq, the params as sent (stuffed) and the CRC.
//! Inside kind, seq and params every `FF FF FD` is sent as `FF FF FD FD` (byte stuffing), so a
//! header never appears inside a frame. The CRC is CRC-16/BUYPASS (polynomial 0x8005, initial
//! value 0, no reflection), Dynamixel 2.0's, over every byte from the header to the last
//! param as sent.
//!
//! [`Decoder`] is sans-I/O: bytes in, frames out. It resynchronises after garbage, a cut frame
//! or a bad CRC by dropping one byte and looking for the next header, and counts what it
//! dropped ([`DecoderStats`]); no input makes it panic or grow without bound.

/// The four bytes every frame starts with.
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];

/// The largest `len` a frame may carry (params up to about 2 KiB).
pub const MAX_LEN: usize = 2048;

/// The bytes before the body: header, id, len.
const PREFIX: usize = 7;

/// Device ids.
pub mod id {
    /// The arm controller.
    pub const ARM: u8 = 0x01;
    /// The range-sensor box.
    pub const TRIAD: u8 = 0x02;
}

/// One frame, unstuffed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// The device it is from or to ([`id`]).
    pub id: u8,
    /// What it is (the device's protocol names the kinds).
    pub kind: u8,
    /// The host's sequence number of a command, echoed by its reply; a device's own counter on
    /// unsolicited messages.
    pub seq: u8,
    pub params: Vec<u8>,
}

/// CRC-16/BUYPASS (Dynamixel 2.0): polynomial 0x8005, initial value 0, no reflection, no final
/// XOR. Its check value (of `"123456789"`) is 0xFEE8.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0;
    for &b in bytes {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x8005
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// `FF FF FD` → `FF FF FD FD`.
fn stuff(body: &[u8], out: &mut Vec<u8>) {
    for (i, &b) in body.iter().enumerate() {
        out.push(b);
        if b == 0xFD && i >= 2 && body[i - 2] == 0xFF && body[i - 1] == 0xFF {
            out.push(0xFD);
        }
    }
}

/// `FF FF FD FD` → `FF FF FD`.
fn unstuff(sent: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(sent.len());
    let mut i = 0;
    while i < sent.len() {
        out.push(sent[i]);
        if sent[i] == 0xFD
            && i >= 2
            && sent[i - 2] == 0xFF
            && sent[i - 1] == 0xFF
            && sent.get(i + 1) == Some(&0xFD)
        {
            i += 1;
        }
        i += 1;
    }
    out
}

/// Why a frame could not be encoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    #[error("a frame's params are {got} bytes as sent; at most {max} fit")]
    TooLong { got: usize, max: usize },
}

/// The bytes of `frame` on the wire.
pub fn encode(frame: &Frame) -> Result<Vec<u8>, EncodeError> {
    let mut body = Vec::with_capacity(frame.params.len() + 2);
    body.push(frame.kind);
    body.push(frame.seq);
    body.extend_from_slice(&frame.params);
    let mut sent = Vec::with_capacity(body.len() + body.len() / 8);
    stuff(&body, &mut sent);
    let len = sent.len() + 2;
    if len > MAX_LEN {
        return Err(EncodeError::TooLong {
            got: sent.len() - 2,
            max: MAX_LEN - 4,
        });
    }
    let mut out = Vec::with_capacity(PREFIX + len);
    out.extend_from_slice(&HEADER);
    out.push(frame.id);
    out.extend_from_slice(&(len as u16).to_le_bytes());
    out.extend_from_slice(&sent);
    let crc = crc16(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(out)
}

/// Something the decoder dropped; it goes on with the bytes after.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error(
        "a frame for device {id:#04x} failed its CRC (sent {sent:#06x}, computed {computed:#06x})"
    )]
    BadCrc { id: u8, sent: u16, computed: u16 },
    #[error("a frame header announced {len} bytes (a frame holds 4 to {MAX_LEN})")]
    BadLength { len: usize },
}

/// What a decoder has seen and dropped since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderStats {
    pub frames: u64,
    /// Bytes dropped while looking for a header.
    pub garbage_bytes: u64,
    pub bad_crc: u64,
    pub bad_length: u64,
}

/// Bytes in, frames out.
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    stats: DecoderStats,
}

impl Decoder {
    pub fn new() -> Decoder {
        Decoder::default()
    }

    /// Adds bytes as they arrive.
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes held for a frame not complete yet.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// The next frame, or what was dropped on the way to it; `None` until more bytes arrive.
    pub fn next_frame(&mut self) -> Option<Result<Frame, FrameError>> {
        // Up to the next header (or the tail that may begin one).
        let start = find_header(&self.buf);
        let dropped = start.unwrap_or(self.buf.len().saturating_sub(HEADER.len() - 1));
        if dropped > 0 {
            self.stats.garbage_bytes += dropped as u64;
            self.buf.drain(..dropped);
        }
        start?;
        if self.buf.len() < PREFIX {
            return None;
        }
        let id = self.buf[4];
        let len = u16::from_le_bytes([self.buf[5], self.buf[6]]) as usize;
        if !(4..=MAX_LEN).contains(&len) {
            self.stats.bad_length += 1;
            self.buf.drain(..1);
            return Some(Err(FrameError::BadLength { len }));
        }
        let total = PREFIX + len;
        if self.buf.len() < total {
            return None;
        }
        let sent = u16::from_le_bytes([self.buf[total - 2], self.buf[total - 1]]);
        let computed = crc16(&self.buf[..total - 2]);
        if sent != computed {
            self.stats.bad_crc += 1;
            self.buf.drain(..1);
            return Some(Err(FrameError::BadCrc { id, sent, computed }));
        }
        let body = unstuff(&self.buf[PREFIX..total - 2]);
        self.buf.drain(..total);
        if body.len() < 2 {
            // A valid CRC over a body shorter than kind and seq: count it as a bad length.
            self.stats.bad_length += 1;
            return Some(Err(FrameError::BadLength { len }));
        }
        self.stats.frames += 1;
        Some(Ok(Frame {
            id,
            kind: body[0],
            seq: body[1],
            params: body[2..].to_vec(),
        }))
    }
}

fn find_header(buf: &[u8]) -> Option<usize> {
    buf.windows(HEADER.len()).position(|w| w == HEADER)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn frame(kind: u8, seq: u8, params: &[u8]) -> Frame {
        Frame {
            id: id::ARM,
            kind,
            seq,
            params: params.to_vec(),
        }
    }

    fn all(d: &mut Decoder) -> (Vec<Frame>, Vec<FrameError>) {
        let (mut frames, mut errors) = (Vec::new(), Vec::new());
        while let Some(r) = d.next_frame() {
            match r {
                Ok(f) => frames.push(f),
                Err(e) => errors.push(e),
            }
        }
        (frames, errors)
    }

    #[test]
    fn the_crc_is_dynamixels() {
        assert_eq!(crc16(b"123456789"), 0xFEE8);
        // Dynamixel 2.0's manual: ping to id 1 is FF FF FD 00 01 03 00 01 19 4E.
        assert_eq!(
            crc16(&[0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x03, 0x00, 0x01]),
            0x4E19
        );
    }

    #[test]
    fn frames_round_trip_whole_and_byte_by_byte() {
        let frames = [
            frame(0x01, 0, &[]),
            frame(0x10, 7, &[1, 2, 3]),
            // A header inside the params is stuffed and comes back.
            frame(0x10, 255, &[0xFF, 0xFF, 0xFD, 0x00, 0xFF, 0xFF, 0xFD, 0xFD]),
            frame(0xFF, 0xFF, &[0xFF, 0xFF]),
            frame(0x84, 3, &vec![0xAB; 2000]),
        ];
        let mut d = Decoder::new();
        for f in &frames {
            d.push(&encode(f).unwrap());
        }
        assert_eq!(all(&mut d).0, frames);
        let mut d = Decoder::new();
        let mut got = Vec::new();
        for f in &frames {
            for b in encode(f).unwrap() {
                d.push(&[b]);
                got.extend(all(&mut d).0);
            }
        }
        assert_eq!(got, frames);
        assert_eq!(d.stats().garbage_bytes, 0);
        assert_eq!(d.pending(), 0);
    }

    #[test]
    fn params_made_of_header_bytes_round_trip() {
        // Params drawn from the header's own bytes meet every stuffing case.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let alphabet = [0xFF, 0xFD, 0x00];
        let mut d = Decoder::new();
        for seq in 0..2000u32 {
            let n = rng.random_range(0..24);
            let params: Vec<u8> = (0..n).map(|_| alphabet[rng.random_range(0..3)]).collect();
            let f = Frame {
                id: id::TRIAD,
                kind: alphabet[seq as usize % 3],
                seq: alphabet[(seq as usize / 3) % 3],
                params,
            };
            let bytes = encode(&f).unwrap();
            assert_eq!(
                find_header(&bytes[1..]),
                None,
                "a header inside a frame: {bytes:02x?}"
            );
            d.push(&bytes);
            assert_eq!(d.next_frame(), Some(Ok(f)));
        }
    }

    #[test]
    fn a_frame_too_long_is_refused_before_it_is_sent() {
        let e = encode(&frame(0x10, 0, &vec![0; MAX_LEN])).unwrap_err();
        assert!(matches!(e, EncodeError::TooLong { .. }), "{e}");
    }

    #[test]
    fn it_resynchronises_after_garbage_cut_frames_and_bad_crcs() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut wire = Vec::new();
        let mut sent = Vec::new();
        for i in 0..300u32 {
            let n = rng.random_range(0..40);
            let params: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            let f = frame((i % 200) as u8, i as u8, &params);
            let bytes = encode(&f).unwrap();
            match i % 5 {
                // Random garbage before the frame (headers in it included).
                0 => {
                    let g = rng.random_range(1..50);
                    wire.extend((0..g).map(|_| rng.random::<u8>()));
                    if i % 10 == 0 {
                        wire.extend_from_slice(&HEADER);
                    }
                }
                // A frame cut short before this one.
                1 => wire.extend_from_slice(&bytes[..bytes.len() / 2]),
                // A frame with a flipped bit (bad CRC) before this one.
                2 => {
                    let mut bad = bytes.clone();
                    let at = rng.random_range(PREFIX..bad.len());
                    bad[at] ^= 1 << rng.random_range(0..8);
                    wire.extend_from_slice(&bad);
                }
                _ => {}
            }
            wire.extend_from_slice(&bytes);
            sent.push(f);
        }
        let mut d = Decoder::new();
        let mut got = Vec::new();
        for chunk in wire.chunks(13) {
            d.push(chunk);
            got.extend(all(&mut d).0);
        }
        // Every good frame comes through, in order; nothing else does.
        assert_eq!(got.len(), sent.len());
        assert_eq!(got, sent);
        let s = d.stats();
        assert!(s.bad_crc > 0 && s.garbage_bytes > 0, "{s:?}");
    }

    #[test]
    fn random_bytes_never_panic_and_stay_bounded() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut d = Decoder::new();
        let mut frames = 0;
        for _ in 0..20_000 {
            let n = rng.random_range(0..64);
            let mut bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            // Headers and lengths often enough that every branch is met.
            if rng.random_bool(0.2) {
                bytes.extend_from_slice(&HEADER);
                bytes.push(id::ARM);
                bytes.extend_from_slice(&rng.random_range(0u16..4096).to_le_bytes());
            }
            d.push(&bytes);
            while let Some(r) = d.next_frame() {
                frames += r.is_ok() as u64;
            }
            assert!(d.pending() <= PREFIX + MAX_LEN, "{}", d.pending());
        }
        // A random frame passes a 16-bit CRC about once in 65536 tries.
        assert!(frames <= 2, "{frames} frames from random bytes");
    }
}
