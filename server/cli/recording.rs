//! `tubedock recording info FILE` and `tubedock bench record`: printing only; the reading and
//! the benchmark live in `tubedock::record`.

use std::path::PathBuf;

use anyhow::Context;
use serde_json::{Value, json};

use tubedock::record::read::{ReadLimits, ScanReport, scan_file};

#[derive(Debug, clap::Subcommand)]
pub enum RecordingCommand {
    /// Check an MCAP file and summarise it: schemas, topics and message counts, time range,
    /// chunks, metadata. A truncated, corrupted or non-MCAP file is reported with what is
    /// readable and exits non-zero naming the problem.
    Info {
        file: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, clap::Args)]
pub struct BenchRecordArgs {
    /// How long each phase (baseline, recording) publishes, seconds.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    #[arg(long, default_value_t = 50.0)]
    pub joint_hz: f64,
    #[arg(long, default_value_t = 10.0)]
    pub image_hz: f64,
    #[arg(long)]
    pub json: bool,
}

/// The report as JSON.
pub fn report_json(file: &std::path::Path, r: &ScanReport) -> Value {
    let ms = |t: Option<u64>| t.map(|t| t / 1_000_000);
    json!({
        "file": file.display().to_string(),
        "profile": r.profile,
        "library": r.library,
        "complete": r.complete && r.damage.is_none(),
        "has_data_end": r.has_data_end,
        "bytes": r.total_bytes,
        "readable_bytes": r.readable_bytes,
        "chunks": r.chunks,
        "messages": r.messages,
        "first_ms": ms(r.first_ns),
        "last_ms": ms(r.last_ns),
        "schemas": r.schema_names(),
        "topics": r.channels.values().map(|c| json!({
            "topic": c.topic, "schema": c.schema_name, "encoding": c.message_encoding,
            "messages": r.messages_per_topic.get(&c.topic).copied().unwrap_or(0),
        })).collect::<Vec<_>>(),
        "metadata": r.metadata.iter().map(|(name, m)| json!({"name": name, "values": m})).collect::<Vec<_>>(),
        "attachments": r.attachments,
        "damage": r.damage.as_ref().map(|d| d.to_string()),
    })
}

pub fn run(cmd: RecordingCommand) -> anyhow::Result<()> {
    match cmd {
        RecordingCommand::Info { file, json } => {
            let report = scan_file(&file, ReadLimits::default(), &mut |_| {})
                .with_context(|| format!("cannot read {}", file.display()))?;
            let doc = report_json(&file, &report);
            if json {
                println!("{doc}");
            } else {
                print_human(&doc);
            }
            report
                .ensure_complete()
                .map_err(|d| anyhow::anyhow!("{}: {d}", file.display()))
        }
    }
}

fn print_human(doc: &Value) {
    println!(
        "{}: {} messages in {} chunks, {} of {} bytes readable{}",
        doc["file"].as_str().unwrap_or(""),
        doc["messages"],
        doc["chunks"],
        doc["readable_bytes"],
        doc["bytes"],
        if doc["complete"] == true {
            ", complete with summary"
        } else {
            ""
        }
    );
    if let Some(topics) = doc["topics"].as_array() {
        for t in topics {
            println!(
                "  {:<28} {:<28} {:>8}",
                t["topic"].as_str().unwrap_or(""),
                t["schema"].as_str().unwrap_or(""),
                t["messages"]
            );
        }
    }
    if let Some(meta) = doc["metadata"].as_array() {
        for m in meta {
            println!(
                "  metadata {}: {}",
                m["name"].as_str().unwrap_or(""),
                m["values"]
            );
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct BenchSeekArgs {
    /// Length of the synthetic recording, hours.
    #[arg(long, default_value_t = 1.0)]
    pub hours: f64,
    #[arg(long, default_value_t = 200)]
    pub seeks: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
}

pub fn bench_seek(args: BenchSeekArgs) -> anyhow::Result<()> {
    let doc = tubedock::record::bench::bench_seek(args.hours, args.seeks, args.seed)?;
    print_doc(&doc, args.json);
    Ok(())
}

fn print_doc(doc: &Value, json: bool) {
    if json {
        println!("{doc}");
    } else {
        println!(
            "{}",
            serde_json::to_string_pretty(doc).unwrap_or_else(|_| doc.to_string())
        );
    }
}

pub fn bench(args: BenchRecordArgs) -> anyhow::Result<()> {
    let doc = tubedock::record::bench::bench_record(tubedock::record::bench::BenchRecordArgs {
        seconds: args.seconds,
        joint_hz: args.joint_hz,
        image_hz: args.image_hz,
    })?;
    print_doc(&doc, args.json);
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The MCAP file (a closed recording, or a recovered one without a summary).
    pub file: PathBuf,
    /// Address to serve the viewer on.
    #[arg(long, default_value = "127.0.0.1:8080", value_name = "HOST:PORT")]
    pub addr: String,
    /// Playback speed, 0.1 to 10.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Start paused at the beginning (play with `POST /api/v1/replay {"action":"play"}`).
    #[arg(long)]
    pub paused: bool,
}

pub fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let addr: std::net::SocketAddr = args.addr.parse().map_err(|_| {
        anyhow::anyhow!(
            "invalid --addr {:?}: expected HOST:PORT, e.g. 127.0.0.1:8080",
            args.addr
        )
    })?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let options = tubedock::serve::ReplayOptions {
            addr,
            play: !args.paused,
            speed: args.speed,
        };
        let server = tubedock::serve::replay(&args.file, options, true).await?;
        let i = &server.index;
        println!(
            "replaying {} ({} chunks, {:.1} s, indexed from its {}){}",
            args.file.display(),
            i.chunks.len(),
            (i.end_ns.saturating_sub(i.start_ns)) as f64 / 1e9,
            if i.from_summary {
                "summary"
            } else {
                "one scan"
            },
            i.warning
                .as_ref()
                .map(|w| format!("; warning: {w}"))
                .unwrap_or_default()
        );
        println!(
            "open the viewer: http://{}/#token={} (control: GET/POST /api/v1/replay)",
            server.addr, server.token
        );
        server.wait().await
    })
}
