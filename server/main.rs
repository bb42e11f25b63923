//! The `tubedock` command line. Human text by default, one JSON document with `--json`;
//! errors are one line on stderr and a non-zero exit.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

use tubedock::config::{ServeArgs, ServeConfig};

mod cli;

#[derive(Debug, Parser)]
#[command(
    name = "tubedock",
    version,
    about = "Autonomous docking of a six-axis arm to a steam-generator tubesheet"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Parsed once at start: the size of the `serve` variant (its many options) does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the operator console and the REST API (simulated hardware by default).
    ///
    /// Every option can also be set as a TUBEDOCK_* environment variable or in the --config
    /// TOML file; precedence is flag > environment > file > default.
    Serve(ServeArgs),
    /// Inspect a scenario (the cell's geometry).
    #[command(subcommand)]
    Scenario(ScenarioCommand),
    /// Run the simulator by itself.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Find the nearest plate configuration whose range footprints miss every hole
    /// (configuration-space planner, the report's section 7).
    Plan(cli::compute::PlanArgs),
    /// Find the holes in images (Canny edges, circle Hough, robust circle fit).
    DetectHoles(cli::compute::DetectArgs),
    /// Calibrate the camera from point correspondences (Tsai's method, refined).
    Calibrate(cli::compute::CalibrateArgs),
    /// Full autodocks (calibrate, range, vision, insertion) on randomised simulated worlds,
    /// judged against the truth; prints one JSON summary.
    Trial(cli::compute::TrialArgs),
    /// The tamper-evident audit log: sign a checkpoint of its hash chain, or verify the chain
    /// (against a checkpoint).
    #[command(subcommand)]
    Audit(cli::audit::AuditCommand),
    /// API tokens: create (printed once), list, revoke.
    #[command(subcommand)]
    Token(cli::token::TokenCommand),
    /// Serve the viewer on a recording: its messages through the same stream as live, with
    /// play, pause, speed and seek; nothing can be commanded.
    Replay(cli::recording::ReplayArgs),
    /// MCAP recordings: check and summarise a file.
    #[command(subcommand)]
    Recording(cli::recording::RecordingCommand),
    /// Emulate a cell's devices on their wire (`docs/protocols/`): the arm controller and the
    /// range-sensor box on pseudo-terminals, the camera at an HTTP snapshot URL, all on the
    /// simulator's true world; prints where they are as one JSON line.
    Emulate(cli::emulate::EmulateArgs),
    /// Benchmarks (release builds): they print their measured figures.
    #[command(subcommand)]
    Bench(cli::compute::BenchCommand),
}

#[derive(Debug, Subcommand)]
enum ScenarioCommand {
    /// Summarise a scenario: hole count, pitch, bounds, pegs, sensors, arm joints and limits.
    Show(cli::scenario::ShowArgs),
}

#[derive(Debug, Subcommand)]
enum SimCommand {
    /// Render the simulated camera's view at an arm pose, with the true hole positions.
    Render(cli::scenario::RenderArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn init_logging() {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Lines go to stderr and, while a recorder runs, into its file (`/log`, foxglove.Log).
    tracing_subscriber::registry()
        .with(filter)
        .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr))
        .with(tubedock::record::log::layer())
        .init();
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => serve(args),
        Command::Scenario(ScenarioCommand::Show(args)) => cli::scenario::show(args),
        Command::Sim(SimCommand::Render(args)) => cli::scenario::render(args),
        Command::Plan(args) => cli::compute::plan(args),
        Command::Calibrate(args) => cli::compute::calibrate(args),
        Command::DetectHoles(args) => cli::compute::detect_holes(args),
        Command::Bench(cmd) => cli::compute::bench(cmd),
        Command::Trial(args) => cli::compute::trial(args),
        Command::Token(cmd) => cli::token::run(cmd),
        Command::Audit(cmd) => cli::audit::run(cmd),
        Command::Recording(cmd) => cli::recording::run(cmd),
        Command::Replay(args) => cli::recording::replay(args),
        Command::Emulate(args) => cli::emulate::run(args),
    }
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config = ServeConfig::resolve(&args)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let server = tubedock::serve::start(&config, true).await?;
        let scheme = if config.net.tls.is_some() {
            "https"
        } else {
            "http"
        };
        let url = match server.addr {
            std::net::SocketAddr::V4(a) if a.ip().is_unspecified() => {
                format!("{scheme}://127.0.0.1:{}/", a.port())
            }
            a => format!("{scheme}://{a}/"),
        };
        if let Some(token) = &server.initial_admin_token {
            println!("first start: created the admin token (shown once, keep it safe): {token}");
            println!("open the console signed in: {url}#token={token}");
        }
        println!(
            "tubedock serving on {url} (database {})",
            config.db.display()
        );
        server.wait().await
    })
}
