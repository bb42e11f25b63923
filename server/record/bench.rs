//! `tubedock bench record`: what recording costs. Joint states at 50 Hz and camera frames
//! (a real 640×480 simulator view as PNG, base64, as `camera_frame` carries it) at 10 Hz are
//! published on a hub for a while, once with only a draining subscriber (the baseline) and once
//! with the real recorder task writing a file (zstd chunks, Foxglove messages, rotation checks,
//! the closing summary and hash). The recorder's cost is the difference in the process's CPU
//! time (user + system, all threads, from `/proc/self/stat`), as a percentage of one core.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use serde_json::{Value, json};

use super::writer::RunInfo;
use super::{RecordConfig, catalog};
use crate::docking::Runtime;
use crate::drivers::sim::{SimCell, SimClock};
use crate::hub::Hub;
use crate::protocol::{CameraFrame, Event, JointState};
use crate::store::Store;

/// Rates and duration of one run.
#[derive(Debug, Clone, Copy)]
pub struct BenchRecordArgs {
    pub seconds: f64,
    pub joint_hz: f64,
    pub image_hz: f64,
}

/// Process CPU time (user + system, every thread), seconds. Linux only.
fn process_cpu_s() -> anyhow::Result<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat")
        .context("bench record reads /proc/self/stat (Linux only)")?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = stat
        .rsplit_once(')')
        .map(|(_, r)| r)
        .context("unreadable /proc/self/stat")?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line, 12 and 13 after the name.
    let ticks = |i: usize| -> anyhow::Result<f64> {
        Ok(fields
            .get(i)
            .context("short /proc/self/stat")?
            .parse::<f64>()?)
    };
    // USER_HZ is 100 on every Linux tubedock runs on.
    Ok((ticks(11)? + ticks(12)?) / 100.0)
}

/// Standard base64 (RFC 4648, with padding).
pub fn base64_encode(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ALPHABET[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// A simulator view of the first docking hole from 150 mm, as PNG bytes.
fn camera_png(runtime: &Runtime, world: &crate::sim::world::TrueWorld) -> anyhow::Result<Vec<u8>> {
    use crate::engine::geometry::poses::flange_for_camera_under;
    use crate::sim::render::CameraRenderer;
    let cell = &runtime.cell;
    let s = &cell.scenario;
    let model = s.nominal_model();
    let hole = s.docking.site[0];
    let target = flange_for_camera_under(&model, &s.end_effector, hole, 0.15, 0.0)
        .context("the docking site is not on the sheet")?;
    let joints = cell
        .arm
        .inverse_nearest(&target, &s.arm.home_rad)
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .context("the arm cannot reach the camera pose")?;
    let renderer = CameraRenderer::new(
        world.holes.clone(),
        world.face,
        world.lighting,
        crate::sim::render::Materials::default(),
    )?;
    let frame = renderer.render(&world.camera, &world.tubesheet_from_camera(&joints), 1)?;
    let img = image::GrayImage::from_raw(frame.width, frame.height, frame.pixels)
        .context("frame size does not match its pixels")?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

/// Publishes joint states and camera frames on `hub` at the given rates for `seconds`.
async fn publish(hub: &Hub, args: BenchRecordArgs, frame: &Event) -> u64 {
    let start = Instant::now();
    let mut joints = tokio::time::interval(Duration::from_secs_f64(1.0 / args.joint_hz));
    let mut images = tokio::time::interval(Duration::from_secs_f64(1.0 / args.image_hz));
    let mut sent = 0u64;
    while start.elapsed().as_secs_f64() < args.seconds {
        tokio::select! {
            _ = joints.tick() => {
                let t = start.elapsed().as_secs_f64();
                let q: Vec<f64> = (0..6).map(|i| 0.3 * (t + i as f64).sin()).collect();
                hub.publish(Event::JointState(JointState { t_s: t, joints_rad: q, moving: true }));
            }
            _ = images.tick() => { hub.publish(frame.clone()); }
        }
        sent += 1;
    }
    sent
}

/// Runs the benchmark; returns its figures as JSON.
pub fn bench_record(args: BenchRecordArgs) -> anyhow::Result<Value> {
    if !(args.seconds >= 1.0 && args.joint_hz > 0.0 && args.image_hz > 0.0) {
        anyhow::bail!("--seconds must be at least 1 and the rates positive");
    }
    let cell = crate::setup::load_cell(None)?;
    let world =
        crate::sim::world::TrueWorld::draw(cell.scenario.clone(), &cell.truth, &cell.arm, 1, None)?;
    let home = cell.scenario.arm.home_rad;
    let sim = SimCell::new(world, home, SimClock::RealTime { speed: 1.0 })
        .map_err(|e| anyhow::anyhow!("cannot start the simulator: {e}"))?;
    let truth = Some(sim.world.overlay());
    let runtime: Arc<Runtime> = Runtime::new(
        cell,
        sim.hardware(),
        Hub::new(),
        truth,
        std::time::Duration::from_secs_f64(crate::config::DEFAULT_LEASE_TIMEOUT_S),
    );
    let png = camera_png(&runtime, &sim.world)?;
    let frame = Event::CameraFrame(CameraFrame {
        png_base64: base64_encode(&png),
        width: 640,
        height: 480,
        circles: Vec::new(),
    });
    let dir = std::env::temp_dir().join(format!("tubedock-bench-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let store = Store::open(&dir.join("tubedock.db"))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let result = rt.block_on(async {
        // Baseline: the same publishing with one subscriber that only drains.
        let mut drain = runtime.hub.subscribe();
        let drainer = tokio::spawn(async move { while drain.recv().await.is_ok() {} });
        let cpu0 = process_cpu_s()?;
        let wall0 = Instant::now();
        let sent_baseline = publish(&runtime.hub, args, &frame).await;
        let baseline_cpu = process_cpu_s()? - cpu0;
        let baseline_wall = wall0.elapsed().as_secs_f64();

        let (stop, stop_rx) = tokio::sync::oneshot::channel();
        let info = RunInfo::simulated(&runtime.cell.source);
        let cpu1 = process_cpu_s()?;
        let wall1 = Instant::now();
        let recorder = super::spawn_recorder(
            runtime.clone(),
            store.clone(),
            dir.join("recordings"),
            RecordConfig::default(),
            info,
            stop_rx,
        )?;
        let sent = publish(&runtime.hub, args, &frame).await;
        // Let the recorder take what is queued, then close (summary, hash, row).
        tokio::time::sleep(Duration::from_millis(50)).await;
        let _ = stop.send(());
        recorder.await?;
        let recording_cpu = process_cpu_s()? - cpu1;
        let recording_wall = wall1.elapsed().as_secs_f64();
        drainer.abort();
        anyhow::Ok((
            sent_baseline,
            baseline_cpu,
            baseline_wall,
            sent,
            recording_cpu,
            recording_wall,
        ))
    });
    let (sent_baseline, baseline_cpu, baseline_wall, sent, recording_cpu, recording_wall) = result?;
    let rows = store.with_conn(|c| {
        catalog::list(
            c,
            &catalog::ListQuery {
                limit: 10,
                ..Default::default()
            },
        )
    })?;
    let _ = store.close();
    let _ = std::fs::remove_dir_all(&dir);
    let row = rows.first().context("the recorder listed no file")?;
    let size = row.size_bytes.unwrap_or(0) as f64;
    let baseline_pct = 100.0 * baseline_cpu / baseline_wall;
    let with_pct = 100.0 * recording_cpu / recording_wall;
    Ok(json!({
        "seconds": args.seconds,
        "joint_hz": args.joint_hz,
        "image_hz": args.image_hz,
        "image_png_bytes": png.len(),
        "published": {"baseline": sent_baseline, "recording": sent},
        "messages_recorded": row.messages,
        "file_bytes": row.size_bytes,
        "file_mb_per_s": size / 1e6 / recording_wall,
        "state": row.state,
        "cpu_baseline_pct_of_one_core": baseline_pct,
        "cpu_with_recorder_pct_of_one_core": with_pct,
        "recorder_cpu_pct_of_one_core": with_pct - baseline_pct,
    }))
}

/// `tubedock bench seek`: seek times in a long recording. A file of `hours` of joint states at
/// 50 Hz (with their `/tf` link chains, cut into chunks as the recorder cuts them) is written
/// with synthetic times, then `seeks` random positions are sought through the summary's chunk
/// index, and again in a copy without its summary (indexed by one scan, then cached).
pub fn bench_seek(hours: f64, seeks: usize, seed: u64) -> anyhow::Result<Value> {
    use super::derive::Frames;
    use super::player::{Player, index_file};
    use super::read::ReadLimits;
    use super::schemas::{frame_transform_channel, hub_channel};
    use super::writer::McapFile;
    use rand::{RngExt, SeedableRng};
    if !(hours > 0.0 && hours <= 24.0) || seeks == 0 {
        anyhow::bail!("--hours must be in (0, 24] and --seeks at least 1");
    }
    let cell = crate::setup::load_cell(None)?;
    let frames = Frames::new(cell.arm.clone(), &cell.scenario.end_effector);
    let dir = std::env::temp_dir().join(format!("tubedock-bench-seek-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("long.mcap");
    let info = RunInfo::simulated(&cell.source);
    let written = Instant::now();
    let mut file = McapFile::create(&path, &info, 1, 0)?;
    let (js, tf) = (hub_channel("joint_state"), frame_transform_channel());
    let chunk_bytes = RecordConfig::default().chunk_bytes;
    let t0_ns: u64 = 1_800_000_000_000_000_000;
    let n = (hours * 3600.0 * 50.0) as u64;
    for i in 0..n {
        let t_ns = t0_ns + i * 20_000_000;
        let t = i as f64 * 0.02;
        let q: Vec<f64> = (0..6).map(|k| 0.3 * (t * 0.1 + k as f64).sin()).collect();
        let m = serde_json::to_value(Event::JointState(JointState {
            t_s: t,
            joints_rad: q,
            moving: true,
        }))?;
        file.write(&js, t_ns, m.to_string().as_bytes())?;
        for (_, bytes) in frames.derive(&m, t_ns) {
            file.write(&tf, t_ns, &bytes)?;
        }
        if file.pending_bytes() >= chunk_bytes {
            file.flush_chunk()?;
        }
    }
    let messages = file.messages;
    let closed = file.finish()?;
    let write_s = written.elapsed().as_secs_f64();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut run = |path: &std::path::Path| -> anyhow::Result<Value> {
        let t = Instant::now();
        let index = Arc::new(index_file(path, ReadLimits::default())?);
        let index_ms = t.elapsed().as_secs_f64() * 1e3;
        let mut player = Player::open(index.clone(), ReadLimits::default())?;
        let mut times = Vec::with_capacity(seeks);
        for _ in 0..seeks {
            let target = rng.random_range(index.start_ns..=index.end_ns);
            let t = Instant::now();
            player.seek(target);
            let got = player.peek_time().context("a message after every seek")?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            // The message found is the first at or after the target, at most one period on.
            anyhow::ensure!(
                got >= target && got - target <= 20_000_000,
                "seek landed at {got}, target {target}"
            );
        }
        times.sort_by(f64::total_cmp);
        let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
        Ok(json!({
            "indexed_from": if index.from_summary { "summary" } else { "scan" },
            "index_ms": index_ms, "chunks": index.chunks.len(),
            "seek_ms": {"median": at(0.5), "p95": at(0.95), "max": at(1.0)},
        }))
    };
    let with_summary = run(&path)?;
    // The same file as a killed server would leave it: cut after its last chunk.
    let index = index_file(&path, ReadLimits::default())?;
    let last = index.chunks.last().context("chunks")?;
    let cut = dir.join("recovered.mcap");
    let bytes = std::fs::read(&path)?;
    std::fs::write(&cut, &bytes[..(last.offset + last.length) as usize])?;
    let without_summary = run(&cut)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(json!({
        "hours": hours, "joint_states": n, "messages": messages,
        "file_bytes": closed.size_bytes, "write_s": write_s, "seeks": seeks, "seed": seed,
        "with_summary": with_summary, "without_summary": without_summary,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors() {
        for (plain, encoded) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64_encode(plain.as_bytes()), encoded);
        }
    }

    #[test]
    fn process_cpu_time_is_read_and_grows() {
        let a = process_cpu_s().unwrap();
        let mut x = 0u64;
        let t = Instant::now();
        while t.elapsed() < Duration::from_millis(60) {
            x = x.wrapping_add(std::hint::black_box(1));
        }
        let b = process_cpu_s().unwrap();
        assert!(b >= a && x > 0, "{a} {b}");
    }
}
