//! Faults an emulated device can be told to have (`tubedock emulate … --fault`), for tests and
//! demonstrations of what the drivers do with a device that misbehaves:
//!
//! | key | the device … |
//! |---|---|
//! | `drop-after-s=S` | closes its line S seconds after the host's first frame (a pulled cable) |
//! | `garbage-rate=P` | sends, before each frame, with probability P, 1–16 bytes that are no frame |
//! | `crc-error-rate=P` | corrupts, with probability P, one byte of a frame it sends |
//! | `stall-ms=N` | stops reading and sending for N ms, `stall-at-s` (default 1) after the host's first frame; a controller's own loop, its watchdog among it, goes on |
//! | `fault-at-s=S` | reports a fault S seconds after the host's first frame (the arm stops and latches) |
//! | `seed=N` | seeds the random choices (default 0) |
//!
//! Keys are joined with commas: `--fault garbage-rate=0.01,seed=3`.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What faults to inject; the default injects none.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultPlan {
    pub drop_after_s: Option<f64>,
    pub garbage_rate: f64,
    pub crc_error_rate: f64,
    pub stall_ms: Option<u64>,
    pub stall_at_s: f64,
    pub fault_at_s: Option<f64>,
    pub seed: u64,
}

/// A `--fault` value that does not read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FaultPlanError {
    #[error("--fault: `{0}` is not key=value")]
    NotKeyValue(String),
    #[error(
        "--fault: unknown key `{0}` (known: drop-after-s, garbage-rate, crc-error-rate, stall-ms, stall-at-s, fault-at-s, seed)"
    )]
    UnknownKey(String),
    #[error("--fault: {key}={value}: {why}")]
    BadValue {
        key: String,
        value: String,
        why: &'static str,
    },
}

impl std::str::FromStr for FaultPlan {
    type Err = FaultPlanError;

    fn from_str(s: &str) -> Result<FaultPlan, FaultPlanError> {
        let mut plan = FaultPlan {
            stall_at_s: 1.0,
            ..FaultPlan::default()
        };
        for item in s.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let (key, value) = item
                .split_once('=')
                .ok_or_else(|| FaultPlanError::NotKeyValue(item.to_string()))?;
            let bad = |why| FaultPlanError::BadValue {
                key: key.to_string(),
                value: value.to_string(),
                why,
            };
            let seconds = || -> Result<f64, FaultPlanError> {
                let v: f64 = value.parse().map_err(|_| bad("not a number"))?;
                if v.is_finite() && v >= 0.0 {
                    Ok(v)
                } else {
                    Err(bad("seconds must be finite and not negative"))
                }
            };
            let rate = || -> Result<f64, FaultPlanError> {
                let v: f64 = value.parse().map_err(|_| bad("not a number"))?;
                if (0.0..=1.0).contains(&v) {
                    Ok(v)
                } else {
                    Err(bad("a probability is between 0 and 1"))
                }
            };
            match key {
                "drop-after-s" => plan.drop_after_s = Some(seconds()?),
                "garbage-rate" => plan.garbage_rate = rate()?,
                "crc-error-rate" => plan.crc_error_rate = rate()?,
                "stall-ms" => {
                    plan.stall_ms = Some(value.parse().map_err(|_| bad("not a whole number"))?)
                }
                "stall-at-s" => plan.stall_at_s = seconds()?,
                "fault-at-s" => plan.fault_at_s = Some(seconds()?),
                "seed" => plan.seed = value.parse().map_err(|_| bad("not a whole number"))?,
                other => return Err(FaultPlanError::UnknownKey(other.to_string())),
            }
        }
        Ok(plan)
    }
}

/// Where a device's plan comes from: fixed at start, or changed while it runs (tests; a new
/// plan's times count from when it arrives, or from the host's first frame if none came yet).
pub type PlanSource = tokio::sync::watch::Receiver<FaultPlan>;

/// A plan that never changes.
pub fn fixed(plan: FaultPlan) -> PlanSource {
    tokio::sync::watch::channel(plan).1
}

/// A plan being carried out on one line: times count from the host's first frame.
#[derive(Debug)]
pub struct Injector {
    plan: FaultPlan,
    source: PlanSource,
    rng: ChaCha8Rng,
    first_heard_s: Option<f64>,
    fault_sent: bool,
}

impl Injector {
    pub fn new(mut source: PlanSource) -> Injector {
        let plan = source.borrow_and_update().clone();
        let rng = ChaCha8Rng::seed_from_u64(plan.seed);
        Injector {
            plan,
            source,
            rng,
            first_heard_s: None,
            fault_sent: false,
        }
    }

    /// Takes a new plan if one came; its times count from `now_s`.
    pub fn refresh(&mut self, now_s: f64) {
        if matches!(self.source.has_changed(), Ok(true)) {
            self.plan = self.source.borrow_and_update().clone();
            self.rng = ChaCha8Rng::seed_from_u64(self.plan.seed);
            self.fault_sent = false;
            if self.first_heard_s.is_some() {
                self.first_heard_s = Some(now_s);
            }
        }
    }

    /// The host sent something at `now_s`.
    pub fn heard(&mut self, now_s: f64) {
        self.first_heard_s.get_or_insert(now_s);
    }

    fn since_first(&self, now_s: f64) -> Option<f64> {
        self.first_heard_s.map(|t| now_s - t)
    }

    /// Whether the line is to be closed now.
    pub fn dropped(&self, now_s: f64) -> bool {
        matches!((self.plan.drop_after_s, self.since_first(now_s)), (Some(after), Some(t)) if t >= after)
    }

    /// Whether the device's communication is frozen now.
    pub fn stalled(&self, now_s: f64) -> bool {
        match (self.plan.stall_ms, self.since_first(now_s)) {
            (Some(ms), Some(t)) => {
                t >= self.plan.stall_at_s && t < self.plan.stall_at_s + ms as f64 / 1000.0
            }
            _ => false,
        }
    }

    /// Whether the device's fault is due now (once).
    pub fn fault_due(&mut self, now_s: f64) -> bool {
        let due = matches!((self.plan.fault_at_s, self.since_first(now_s)), (Some(at), Some(t)) if t >= at);
        if due && !self.fault_sent {
            self.fault_sent = true;
            return true;
        }
        false
    }

    /// The bytes of one encoded frame as the device puts them on the line.
    pub fn outgoing(&mut self, frame: Vec<u8>) -> Vec<u8> {
        let mut out = Vec::with_capacity(frame.len() + 16);
        if self.plan.garbage_rate > 0.0 && self.rng.random::<f64>() < self.plan.garbage_rate {
            let n = 1 + (self.rng.random::<u32>() % 16) as usize;
            // Never 0xFF: garbage that begins a header would swallow the frame after it.
            out.extend((0..n).map(|_| (self.rng.random::<u32>() % 0xFF) as u8));
        }
        let at = out.len();
        out.extend(frame);
        if self.plan.crc_error_rate > 0.0
            && self.rng.random::<f64>() < self.plan.crc_error_rate
            && out.len() > at + 7
        {
            // A byte after the header: the frame is still found, and fails its CRC.
            let i = at + 7 + (self.rng.random::<u32>() as usize) % (out.len() - at - 7);
            out[i] ^= 0x5A;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plans_read_and_bad_ones_are_named() {
        let p: FaultPlan = "drop-after-s=2.5, garbage-rate=0.1,stall-ms=300,seed=7"
            .parse()
            .unwrap();
        assert_eq!(p.drop_after_s, Some(2.5));
        assert_eq!(p.garbage_rate, 0.1);
        assert_eq!(p.stall_ms, Some(300));
        assert_eq!(p.stall_at_s, 1.0);
        assert_eq!(p.seed, 7);
        let none: FaultPlan = "".parse().unwrap();
        assert_eq!(none.drop_after_s, None);
        for (bad, says) in [
            ("garbage-rate=2", "between 0 and 1"),
            ("drop-after-s=-1", "not negative"),
            ("stall-ms=x", "whole number"),
            ("cable=cut", "unknown key `cable`"),
            ("fault-at-s", "not key=value"),
        ] {
            let e = bad.parse::<FaultPlan>().unwrap_err().to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
    }

    #[test]
    fn times_count_from_the_hosts_first_frame() {
        let mut i = Injector::new(fixed(
            "drop-after-s=1,stall-ms=200,stall-at-s=0.5,fault-at-s=2"
                .parse()
                .unwrap(),
        ));
        assert!(!i.dropped(10.0) && !i.stalled(10.0) && !i.fault_due(10.0));
        i.heard(10.0);
        i.heard(10.4);
        assert!(!i.stalled(10.4));
        assert!(i.stalled(10.6));
        assert!(!i.stalled(10.71));
        assert!(!i.dropped(10.9));
        assert!(i.dropped(11.0));
        assert!(!i.fault_due(11.9));
        assert!(i.fault_due(12.0));
        assert!(!i.fault_due(12.1), "once");
    }

    #[test]
    fn a_new_plan_counts_from_when_it_arrives() {
        let (tx, rx) = tokio::sync::watch::channel(FaultPlan::default());
        let mut i = Injector::new(rx);
        i.heard(1.0);
        assert!(!i.dropped(50.0));
        tx.send_replace("drop-after-s=2".parse().unwrap());
        i.refresh(60.0);
        assert!(!i.dropped(61.0));
        assert!(i.dropped(62.0));
    }

    #[test]
    fn corrupted_frames_fail_their_crc_and_garbage_is_skipped() {
        use crate::drivers::serial::frame::{Decoder, Frame, FrameError, encode};
        let frame = Frame {
            id: 1,
            kind: 0xA0,
            seq: 3,
            params: vec![1, 2, 3, 4, 5, 6, 7, 8],
        };
        let mut crc = Injector::new(fixed("crc-error-rate=1".parse().unwrap()));
        let mut d = Decoder::new();
        d.push(&crc.outgoing(encode(&frame).unwrap()));
        assert!(matches!(
            d.next_frame(),
            Some(Err(FrameError::BadCrc { .. }))
        ));
        let mut garbage = Injector::new(fixed("garbage-rate=1,seed=2".parse().unwrap()));
        let mut d = Decoder::new();
        let bytes = garbage.outgoing(encode(&frame).unwrap());
        assert!(bytes.len() > encode(&frame).unwrap().len());
        d.push(&bytes);
        assert_eq!(d.next_frame(), Some(Ok(frame)));
        assert!(d.stats().garbage_bytes > 0);
    }
}
