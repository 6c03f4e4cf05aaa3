//! The `vservo` command line (contract, "Commands").

use std::process::ExitCode;

use anyhow::Result;

mod analyze;
mod bag;
mod bench;
mod bench_detect;
mod bench_fusion;
mod bench_fuzz;
mod bench_loop;
mod bench_record;
mod bench_soak;
mod bench_trial;
mod calibration;
mod completions;
mod detect;
pub mod experiment;
mod kin;
mod render;
mod replay;
mod robot;
mod router;
mod run;
mod scenario;
pub mod stack;
mod up;
mod urdf;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "vservo",
    version,
    about = "Hybrid position-based visual servoing with online calibration"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one servo task on the embedded stack (every service in this
    /// process, talking over Zenoh) and print its result.
    Run(run::RunArgs),
    /// Run a long-lived stack: all services, or a subset so that the stack
    /// can be split over processes and machines that share Zenoh.
    Up(up::UpArgs),
    /// The sim as a robot on ROS 2 (camera images and joint states out;
    /// twists, head and LED commands in), for `vservo up --robot ros2`.
    Robot(robot::RobotArgs),
    /// A Zenoh router (in place of zenohd) for processes that connect to it
    /// rather than to each other; default --listen tcp/127.0.0.1:7447.
    Router(router::RouterArgs),
    /// Offline analysis of a recording: e_T and e_theta recomputed from the
    /// recorded messages, convergence time, LED visibility; CSV and plots.
    Analyze(analyze::AnalyzeArgs),
    /// Write a recording as a ROS 2 bag (CDR channels, the `ros2` profile)
    /// for `ros2 bag`, rosbags and RViz.
    Bag(bag::BagArgs),
    /// Re-run the estimator on a recording's measurements: with its own
    /// controller bit for bit, or as another controller would have.
    Replay(replay::ReplayArgs),
    /// Reproduce one experiment of the paper, or run the robustness
    /// campaign, through the real stack: every trial a recorded lockstep
    /// task on a worker; a table (Markdown, JSON) and plots in --out.
    Experiment(experiment::ExperimentArgs),
    /// Print the full scenario JSON of a preset, every default filled in.
    Scenario(scenario::ScenarioArgs),
    /// Print the calibration document (`schemas/json/calibration.schema.json`)
    /// that a scenario's robot believes, to edit and pass back with
    /// `vservo run --calibration FILE`.
    Calibration(calibration::CalibrationArgs),
    /// Print the robot (head, cameras, Puma 560, gripper and LEDs) as a URDF
    /// whose frames and joints are those of /tf and joint_states.
    Urdf(urdf::UrdfArgs),
    /// LED candidates of one image; with --predict, their association with
    /// the predicted LEDs by global matching.
    Detect(detect::DetectArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions(completions::CompletionsArgs),
    /// Time one hot path on this machine.
    Bench {
        #[command(subcommand)]
        command: bench::BenchCommand,
    },
    /// Puma 560 kinematics.
    Kin(kin::KinArgs),
    /// Write the simulated left.png and right.png (384x288 RGB) at sim time T.
    Render(render::RenderArgs),
}

/// `vservo run`'s exit code when its task ran but did not converge (the
/// result, printed as usual, says why); 1 is an error, 2 a command line that
/// does not parse.
pub const EXIT_NOT_CONVERGED: u8 = 3;
/// The exit code of a command line that does not parse (clap's).
pub const EXIT_USAGE: u8 = 2;

/// A task that ran to a result other than `converged`.
#[derive(Debug)]
struct NotConverged;

impl std::fmt::Display for NotConverged {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("the task did not converge")
    }
}

impl std::error::Error for NotConverged {}

/// Runs the command line; errors become one line on stderr and a non-zero exit.
pub fn main() -> ExitCode {
    // RUST_LOG as every Rust tool reads it; VSERVO_LOG, more specific, wins.
    let filter = tracing_subscriber::EnvFilter::try_from_env("VSERVO_LOG")
        .or_else(|_| tracing_subscriber::EnvFilter::try_from_default_env())
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,zenoh=error"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version print to stdout and exit 0.
        Err(e) if !e.use_stderr() => e.exit(),
        Err(e) => {
            eprintln!("vservo: {}", one_line(&e));
            return ExitCode::from(EXIT_USAGE);
        }
    };
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.is::<NotConverged>() => ExitCode::from(EXIT_NOT_CONVERGED),
        Err(e) => {
            eprintln!("vservo: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A command-line error as one line: what was wrong and the values allowed,
/// without clap's usage block.
fn one_line(e: &clap::Error) -> String {
    e.render()
        .to_string()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("Usage:") && !l.starts_with("For more"))
        .map(|l| l.strip_prefix("error: ").unwrap_or(l))
        .collect::<Vec<_>>()
        .join(" ")
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Up(a) => up::command(a)?,
        Command::Robot(a) => robot::command(a)?,
        Command::Router(a) => router::command(a)?,
        Command::Analyze(a) => analyze::command(a)?,
        Command::Replay(a) => replay::command(a)?,
        Command::Bag(a) => bag::command(a)?,
        Command::Experiment(a) => experiment::command(a)?,
        Command::Scenario(a) => scenario::command(a)?,
        Command::Calibration(args) => calibration::run(args)?,
        Command::Kin(a) => kin::command(a)?,
        Command::Urdf(a) => urdf::run(a)?,
        Command::Detect(a) => detect::command(a)?,
        Command::Completions(a) => completions::run(a.shell),
        Command::Run(args) => run::run(args)?,
        Command::Bench { command } => command.run()?,
        Command::Render(a) => render::command(a)?,
    }
    Ok(())
}

/// Median and 99th percentile of durations (µs).
fn percentiles(mut us: Vec<f64>) -> (f64, f64) {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}
