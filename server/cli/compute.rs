//! `tubedock plan`, `tubedock calibrate` and `tubedock bench ...`.

use std::path::PathBuf;

use anyhow::Context;

use tubedock::tools::formats::images::DetectionFailure;
use tubedock::tools::{Report, eval, formats};

#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// Planning problem (JSON; hole centres, obstacles and start in the tubesheet plane in mm,
    /// sensors and plate polygon in the plate frame in mm, yaw in degrees).
    pub problem: PathBuf,
    /// Print one JSON document (the default prints a summary).
    #[arg(long)]
    pub json: bool,
    /// Also draw the problem, the explored cells and the path as SVG (the report's figures 5/6).
    #[arg(long, value_name = "OUT.svg")]
    pub svg: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// Points file (JSON): image_size, center_px, pixel_size_mm, points [{world_mm, image_px}].
    #[arg(long)]
    pub points: PathBuf,
    /// Keep the given image centre fixed instead of refining it.
    #[arg(long)]
    pub fixed_center: bool,
    /// Print one JSON document.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct DetectArgs {
    /// Smallest hole radius to search, px [default: a range that covers the mock-up's holes
    /// from about 80 to 400 mm].
    #[arg(long, value_name = "PX")]
    pub min_radius: Option<f64>,
    /// Largest hole radius to search, px.
    #[arg(long, value_name = "PX")]
    pub max_radius: Option<f64>,
    /// `dark`: holes darker than the plate (front-lit); `bright`: lit from behind.
    #[arg(long, value_enum, default_value_t = Polarity::Dark)]
    pub polarity: Polarity,
    /// One JSON line per image.
    #[arg(long)]
    pub json: bool,
    /// 8-bit grey or RGB PNG/JPEG images.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct TrialArgs {
    /// Number of autodocks, each on its own true world.
    #[arg(long, default_value_t = 100)]
    pub runs: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Scenario file (TOML, laid over the built-in mock-up).
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Bow of the true face, degrees [default: the scenario's].
    #[arg(long)]
    pub bow_deg: Option<f64>,
    /// Worker threads [default: every core].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print one JSON line (the default pretty-prints it).
    #[arg(long)]
    pub json: bool,
    /// What the cell is played on: `direct` (the trial's own synchronous cell), `sim` (the
    /// simulator behind the driver traits, as `serve` runs it) or `emulated` (the same behind
    /// the wire: emulated devices on ptys and HTTP, the serial and camera drivers).
    #[arg(long, value_enum, default_value = "direct")]
    pub hardware: Hardware,
}

/// `trial --hardware`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Hardware {
    Direct,
    Sim,
    Emulated,
}

/// `trial`: progress on stderr every 5 %, the summary on stdout.
pub fn trial(args: TrialArgs) -> anyhow::Result<()> {
    let cell = tubedock::setup::load_cell(args.scenario.as_deref())?;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    if threads == 0 {
        anyhow::bail!("--threads must be at least 1");
    }
    let started = std::time::Instant::now();
    let step = (args.runs / 20).max(1);
    let progress = |done: usize, total: usize| {
        if done.is_multiple_of(step) || done == total {
            eprintln!(
                "trial: {done}/{total} runs ({:.0} s)",
                started.elapsed().as_secs_f64()
            );
        }
    };
    let hardware = match args.hardware {
        Hardware::Direct => eval::trial::TrialHardware::Direct,
        Hardware::Sim => eval::trial::TrialHardware::Sim,
        Hardware::Emulated => eval::trial::TrialHardware::Emulated,
    };
    let report = eval::trial::bench_trial(
        &cell,
        args.runs,
        args.seed,
        args.bow_deg,
        threads,
        hardware,
        &eval::driven::runner(hardware),
        &progress,
    )
    .map_err(flat)?;
    print(&report, args.json)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Polarity {
    Dark,
    Bright,
}

#[derive(Debug, clap::Subcommand)]
pub enum BenchCommand {
    /// Recording cost: joint states at 50 Hz and camera frames at 10 Hz into MCAP, CPU as %
    /// of one core.
    Record(super::recording::BenchRecordArgs),
    /// Seek times in a one-hour recording, through the summary and without one.
    Seek(super::recording::BenchSeekArgs),
    /// Job submission under REST load: CLIENTS readers at RATE_PER_CLIENT reads/s each (0: as
    /// fast as they are answered), one job submitted every 50 ms; latency of both.
    Load {
        #[arg(long, default_value_t = 200)]
        clients: usize,
        #[arg(long, default_value_t = 10.0)]
        rate_per_client: f64,
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Hole detection on simulator images with known truth (or the detector's own synthetic
    /// generator with --synthetic).
    Vision {
        #[arg(long, default_value_t = 500)]
        images: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        synthetic: bool,
        #[arg(long)]
        json: bool,
    },
    /// Time of one 640x480 detection (median over many runs of the same image).
    VisionSingle {
        #[arg(long, default_value_t = 300)]
        iterations: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// Median planning time for the report's figure 5 and 6 scenes and a random set.
    Plan {
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Number of random problems.
        #[arg(long, default_value_t = 200)]
        problems: usize,
        #[arg(long)]
        json: bool,
    },
    /// Tsai calibration on seeded synthetic two-plane targets at about 6 in.
    Calibration {
        #[arg(long, default_value_t = 200)]
        trials: usize,
        /// Pixel noise σ, px.
        #[arg(long, default_value_t = 0.25)]
        noise_px: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// Simulated camera: time to render one 640x480 frame of the true tubesheet.
    Render {
        #[arg(long, default_value_t = 200)]
        frames: usize,
        #[arg(long)]
        json: bool,
    },
    /// Monte Carlo trials of the range-sensing phase on the simulator (or the toy truth).
    Range {
        #[arg(long, default_value_t = 1000)]
        trials: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Bow of the true face, degrees.
        #[arg(long, default_value_t = 0.0)]
        bow_deg: f64,
        /// With --toy: inject gross errors (footprints on holes). The simulator's holes
        /// make them anyway.
        #[arg(long)]
        gross: bool,
        /// Use the harness's toy truth instead of the simulator.
        #[arg(long)]
        toy: bool,
        /// Leave the arm's calibration errors out of the reported covariance (diagnostic).
        #[arg(long)]
        no_arm_calibration: bool,
        #[arg(long)]
        json: bool,
    },
}

/// A tools error as one message: its text already quotes its cause, which `main`'s `{:#}`
/// would print a second time.
fn flat(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

/// Prints a report: its `--json` document or its text.
fn print(report: &impl Report, json: bool) -> anyhow::Result<()> {
    let out = if json { report.json()? } else { report.text()? };
    println!("{out}");
    Ok(())
}

pub fn plan(args: PlanArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.problem)
        .with_context(|| format!("cannot read {}", args.problem.display()))?;
    let ctx = |e| anyhow::anyhow!("{}: {e}", args.problem.display());
    let output = match &args.svg {
        Some(out) => {
            let (output, svg) = formats::plan::plan_and_render(&text).map_err(ctx)?;
            std::fs::write(out, svg).with_context(|| format!("cannot write {}", out.display()))?;
            output
        }
        None => formats::plan::run_plan(&text).map_err(ctx)?,
    };
    print(&output, args.json)
}

pub fn calibrate(args: CalibrateArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.points)
        .with_context(|| format!("cannot read {}", args.points.display()))?;
    let output = formats::calibration::run_calibrate(&text, args.fixed_center)
        .map_err(|e| anyhow::anyhow!("{}: {e}", args.points.display()))?;
    print(&output, args.json)
}

pub fn bench(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Record(args) => super::recording::bench(args)?,
        BenchCommand::Seek(args) => super::recording::bench_seek(args)?,
        BenchCommand::Load {
            clients,
            rate_per_client,
            seconds,
            json,
        } => {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            let report = runtime
                .block_on(eval::load::bench_load(clients, rate_per_client, seconds))
                .map_err(flat)?;
            print(&report, json)?
        }
        BenchCommand::Vision {
            images,
            seed,
            synthetic,
            json,
        } => {
            if images == 0 {
                anyhow::bail!("--images must be at least 1");
            }
            if synthetic {
                print(
                    &eval::vision_synth::bench_vision_synthetic(images, seed),
                    json,
                )?
            } else {
                let cell = tubedock::setup::load_cell(None)?;
                print(
                    &eval::vision_sim::bench_vision_sim(&cell, images, seed).map_err(flat)?,
                    json,
                )?
            }
        }
        BenchCommand::VisionSingle {
            iterations,
            seed,
            json,
        } => {
            if iterations == 0 {
                anyhow::bail!("--iterations must be at least 1");
            }
            print(
                &eval::vision_synth::bench_vision_single(iterations, seed).map_err(flat)?,
                json,
            )?
        }
        BenchCommand::Plan {
            seed,
            problems,
            json,
        } => print(&eval::plan::bench_plan(seed, problems).map_err(flat)?, json)?,
        BenchCommand::Calibration {
            trials,
            noise_px,
            seed,
            json,
        } => {
            if trials == 0 || !(noise_px.is_finite() && noise_px >= 0.0) {
                anyhow::bail!("--trials must be at least 1 and --noise-px a non-negative number");
            }
            print(
                &eval::calibration::bench_calibration(trials, noise_px, seed),
                json,
            )?
        }
        BenchCommand::Render { frames, json } => {
            if frames == 0 {
                anyhow::bail!("--frames must be at least 1");
            }
            print(&eval::render::bench_render(frames).map_err(flat)?, json)?
        }
        BenchCommand::Range {
            trials,
            seed,
            bow_deg,
            gross,
            toy,
            no_arm_calibration,
            json,
        } => {
            if toy {
                print(
                    &eval::range_toy::bench_range_toy(trials, seed, bow_deg, gross)
                        .map_err(flat)?,
                    json,
                )?
            } else {
                let cell = tubedock::setup::load_cell(None)?;
                let mut config = tubedock::docking::ranging::RangeConfig::default();
                if no_arm_calibration {
                    config.arm_calibration = None;
                }
                print(
                    &eval::range_sim::bench_range_sim(&cell, trials, seed, bow_deg, &config)
                        .map_err(flat)?,
                    json,
                )?
            }
        }
    }
    Ok(())
}

/// `detect-holes`: one line per image; an image that cannot be read gives an error line for
/// that file and the others still run (exit status 1 if any failed).
pub fn detect_holes(args: DetectArgs) -> anyhow::Result<()> {
    let mut failed = 0;
    for path in &args.images {
        let p = path.display().to_string();
        match formats::images::detect_holes_file(
            &p,
            args.min_radius,
            args.max_radius,
            args.polarity == Polarity::Bright,
        ) {
            Ok(detections) => print(&detections, args.json)?,
            Err(e) => {
                failed += 1;
                if args.json {
                    let line = DetectionFailure {
                        image: p,
                        error: e.to_string(),
                    };
                    println!("{}", line.json()?);
                }
                eprintln!("error: {e}");
            }
        }
    }
    if failed > 0 {
        anyhow::bail!("{failed} of {} images could not be read", args.images.len());
    }
    Ok(())
}
