//! `tubedock emulate arm|triad|camera|cell`: the simulator's true world behind the devices'
//! wire (`docs/protocols/`), for `serve --hardware serial` to dock against as against real
//! devices. Prints one JSON line first (where each device is), then serves until stopped.

use std::path::PathBuf;

use tubedock::serve::CellSpec;
use tubedock::sim::emulator::cell::{EmulateOptions, EmulatedCell};
use tubedock::sim::emulator::faults::FaultPlan;

/// What to emulate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Device {
    Arm,
    Triad,
    Camera,
    /// All three, on one true world.
    Cell,
}

#[derive(Debug, clap::Args)]
pub struct EmulateArgs {
    pub device: Device,
    /// Put the serial devices on pseudo-terminals (the only lines the emulator makes; needed
    /// for arm, triad and cell).
    #[arg(long)]
    pub pty: bool,
    /// Keep DIR/arm and DIR/triad as links to the current ptys, so that a restarted emulator
    /// is found again at the same path.
    #[arg(long, value_name = "DIR")]
    pub link: Option<PathBuf>,
    /// Seed of the true world (as `serve --seed`).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Scenario TOML file [default: the built-in mock-up].
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Simulated motion runs this many times faster than real time.
    #[arg(long, default_value_t = 1.0)]
    pub sim_speed: f64,
    /// Faults the serial devices inject, KEY=VALUE joined by commas: drop-after-s,
    /// garbage-rate, crc-error-rate, stall-ms, stall-at-s, fault-at-s, seed.
    #[arg(long, value_name = "PLAN")]
    pub fault: Option<FaultPlan>,
    /// Where the camera's snapshot endpoint listens [default: 127.0.0.1 on a free port].
    #[arg(long, value_name = "HOST:PORT")]
    pub camera_addr: Option<std::net::SocketAddr>,
}

pub fn run(args: EmulateArgs) -> anyhow::Result<()> {
    if !(0.01..=1000.0).contains(&args.sim_speed) {
        anyhow::bail!(
            "invalid --sim-speed {}: expected a number from 0.01 to 1000",
            args.sim_speed
        );
    }
    let serial = args.device != Device::Camera;
    if serial && !args.pty {
        anyhow::bail!("the serial devices are emulated on pseudo-terminals only: pass --pty");
    }
    let spec = CellSpec {
        scenario: args.scenario.clone(),
        seed: args.seed,
        start_joints: None,
        sim_speed: args.sim_speed,
        retention: Default::default(),
        lease_timeout: std::time::Duration::from_secs(10),
        hardware: Default::default(),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let (_, sim) = tubedock::serve::sim_cell(&spec)?;
        let options = EmulateOptions {
            arm: matches!(args.device, Device::Arm | Device::Cell),
            triad: matches!(args.device, Device::Triad | Device::Cell),
            camera: matches!(args.device, Device::Camera | Device::Cell),
            faults: args.fault.clone().unwrap_or_default(),
            link_dir: args.link.clone(),
            camera_addr: args.camera_addr,
        };
        let cell = EmulatedCell::start(&sim, options).await?;
        println!("{}", serde_json::to_string(&cell.announcement)?);
        eprintln!(
            "tubedock emulating {:?} (seed {}, {}x); stop with Ctrl-C",
            args.device, args.seed, args.sim_speed
        );
        tubedock::serve::termination_signal().await;
        cell.stop();
        Ok(())
    })
}
