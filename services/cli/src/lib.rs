//! The `vservo` command line (contract, "Commands").

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;

mod analyze;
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
mod render;
mod replay;
mod router;
mod run;
pub mod stack;
mod up;

use clap::{Parser, Subcommand};
use vservo_schemas::Preset;
use vservo_schemas::messages::{Controller, Service};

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
    Up {
        #[command(flatten)]
        http: up::HttpArgs,
        /// Services to run here, comma-separated.
        #[arg(
            long,
            env = "VSERVO_SERVICES",
            value_enum,
            value_delimiter = ',',
            default_value = "sim,vision,fusion,control,supervisor,record,api"
        )]
        services: Vec<Service>,
        /// Where task recordings go.
        #[arg(long, env = "VSERVO_RECORDINGS", default_value = "recordings")]
        recordings: PathBuf,
        /// The name this stack announces as a worker (when --services holds
        /// the whole pipeline); default: <host>-<pid>.
        #[arg(long, env = "VSERVO_WORKER")]
        worker: Option<String>,
        /// Serve every task's messages live to Foxglove over its WebSocket
        /// protocol at this host:port (e.g. 127.0.0.1:8765; port 0 picks one).
        #[arg(long, env = "VSERVO_FOXGLOVE")]
        foxglove: Option<String>,
        #[command(flatten)]
        zenoh: vservo_bus::ZenohArgs,
    },
    /// A Zenoh router (in place of zenohd) for processes that connect to it
    /// rather than to each other; default --listen tcp/127.0.0.1:7447.
    Router {
        #[command(flatten)]
        zenoh: vservo_bus::ZenohArgs,
    },
    /// Offline analysis of a recording: e_T and e_theta recomputed from the
    /// recorded messages, convergence time, LED visibility; CSV and plots.
    Analyze {
        /// A recording (.mcap) written by vservo.
        file: PathBuf,
        #[arg(long)]
        json: bool,
        /// Write the per-frame time series as <DIR>/<task>.csv.
        #[arg(long)]
        csv: Option<PathBuf>,
        /// Plot e_T, e_theta, K1 and the LEDs seen as <DIR>/<task>.svg.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Re-run the estimator on a recording's measurements: with its own
    /// controller bit for bit, or as another controller would have.
    Replay {
        /// A recording (.mcap) written by vservo.
        file: PathBuf,
        /// The controller to replay as (default: the recorded one).
        #[arg(long, value_enum)]
        controller: Option<Controller>,
        /// Write the replayed estimates to this MCAP file.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Reproduce one experiment of the paper, or run the robustness
    /// campaign, through the real stack: every trial a recorded lockstep
    /// task on a worker; a table (Markdown, JSON) and plots in --out.
    Experiment {
        #[arg(value_enum)]
        experiment: experiment::Experiment,
        /// Trials (seeds 1..N) per controller and swept value (default: 5
        /// for table1, else 1; not for campaign).
        #[arg(long)]
        trials: Option<usize>,
        /// Campaign only: random scenes, each run by every controller
        /// (default 200).
        #[arg(long)]
        scenes: Option<usize>,
        /// Campaign only: the seed its scenes are drawn from (default 1);
        /// scene i of seed S is the same on every machine.
        #[arg(long)]
        seed: Option<u64>,
        /// Run only these controllers (repeatable; default: the experiment's,
        /// hybrid-verge and hybrid for campaign).
        #[arg(long = "controller", value_enum)]
        controllers: Vec<Controller>,
        /// Run the sweep (baseline, verge) at these values only (repeatable).
        #[arg(long = "at", allow_negative_numbers = true)]
        values: Vec<f64>,
        /// Output folder (default: experiment-<name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Which trials' MCAP files stay in --out/recordings: all, failures
        /// (not converged, or converged but truly more than 5 mm or 0.05 rad
        /// off) or none (default: failures for campaign, else all).
        #[arg(long, value_enum)]
        keep_recordings: Option<experiment::Keep>,
        /// Worker stacks in this process (default: one per core); 0 runs
        /// every trial on the worker stacks found through --connect/--listen.
        #[arg(long)]
        local: Option<usize>,
        #[command(flatten)]
        zenoh: vservo_bus::ZenohArgs,
    },
    /// Print the full scenario JSON of a preset, every default filled in.
    Scenario {
        /// table1 or occlusion.
        preset: String,
    },
    /// Print the calibration document (`schemas/json/calibration.schema.json`)
    /// that a scenario's robot believes, to edit and pass back with
    /// `vservo run --calibration FILE`.
    Calibration(calibration::CalibrationArgs),
    /// LED candidates of one image; with --predict, their association with
    /// the predicted LEDs by global matching.
    Detect {
        /// An 8-bit RGB PNG.
        image: PathBuf,
        /// Predicted LEDs: {"leds": [{"id": 1..6, "x", "y"}, ...]}.
        #[arg(long)]
        predict: Option<PathBuf>,
    },
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions {
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Time one hot path on this machine.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Puma 560 kinematics.
    Kin {
        #[command(subcommand)]
        command: KinCommand,
    },
    /// Write the simulated left.png and right.png (384x288 RGB) at sim time T.
    Render {
        /// A preset name (table1, occlusion) or a scenario .json file.
        #[arg(long)]
        scenario: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Sim time (s); the arm holds its start pose.
        #[arg(long, default_value_t = 0.0)]
        time: f64,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Print where every LED and marker truly projects, as one JSON document.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// LED detection on the table1 stereo pair (seed 1, t = 0), full frame and
    /// in the LEDs' region of interest.
    Detect {
        #[arg(long, default_value_t = 2000)]
        iters: usize,
        #[arg(long)]
        json: bool,
    },
    /// One hybrid filter update (6 LEDs in both cameras plus the kinematic
    /// pose) per frame of a moving table1 stream; only the update is timed.
    Fusion {
        #[arg(long, default_value_t = 2000)]
        iters: usize,
        #[arg(long)]
        json: bool,
    },
    /// Stereo image pair published to control screw received, over Zenoh on
    /// TCP loopback (frames of lockstep table1 tasks), and a bare Zenoh
    /// ping-pong of the same payloads in the same run.
    Loop {
        #[arg(long, default_value_t = 500)]
        iters: usize,
        #[arg(long)]
        json: bool,
    },
    /// The recorder's write path: one frame (a rendered stereo pair and the
    /// frame's JSON messages) into a zstd-chunked MCAP file, per iteration.
    Record {
        #[arg(long, default_value_t = 250)]
        iters: usize,
        #[arg(long)]
        json: bool,
    },
    /// Every decoder a peer or file reaches (the codec's messages, images,
    /// scenarios, the MCAP reader), fed mutated copies of a real recording's
    /// messages; exits non-zero if any input made one panic.
    Fuzz {
        /// Inputs in all, shared among the four decoders.
        #[arg(long, default_value_t = 2_000_000)]
        inputs: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// A recording to take the seeds from (default: a table1 task run now).
        #[arg(long)]
        corpus: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Whole lockstep tasks: each as a `vservo run` process of its own (sim
    /// time over wall time), then in this process with each stage's time.
    Trial {
        /// A preset name or a scenario .json file.
        #[arg(long, default_value = "table1")]
        scenario: String,
        #[arg(long, value_enum, default_value_t = Controller::Hybrid)]
        controller: Controller,
        /// Task seeds (repeatable).
        #[arg(long = "seed", default_values_t = [1, 2, 3])]
        seeds: Vec<u64>,
        /// Record each task too (into a temporary folder), timing the recorder.
        #[arg(long)]
        record: bool,
        #[arg(long)]
        json: bool,
    },
    /// Many short tasks through the HTTP API of a `vservo up` of its own,
    /// its resident memory and open file descriptors sampled as they go.
    Soak {
        #[arg(long, default_value_t = 2000)]
        tasks: usize,
        /// Tasks at once (the server's --max-running).
        #[arg(long, default_value_t = 2)]
        concurrency: usize,
        /// Simulated seconds per task (its scenario's max_time_s).
        #[arg(long, default_value_t = 0.4)]
        sim_s: f64,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum KinCommand {
    /// Nominal forward kinematics, base to flange: {"T": 4x4 row-major}.
    #[command(allow_negative_numbers = true)]
    Fk {
        /// Six joint angles (rad).
        #[arg(num_args = 6, value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        q: Vec<f64>,
    },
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
        Command::Up {
            http,
            services,
            recordings,
            worker,
            foxglove,
            zenoh,
        } => up::run(
            &http,
            &services,
            &recordings,
            worker,
            foxglove.as_deref(),
            zenoh,
        )?,
        Command::Router { zenoh } => router::run(&zenoh)?,
        Command::Analyze {
            file,
            json,
            csv,
            plot,
        } => analyze::run(&file, json, csv.as_deref(), plot.as_deref())?,
        Command::Replay {
            file,
            controller,
            out,
            json,
        } => replay::run(&file, controller, out.as_deref(), json)?,
        Command::Experiment {
            experiment,
            trials,
            scenes,
            seed,
            controllers,
            values,
            out,
            keep_recordings,
            local,
            zenoh,
        } => {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            experiment::run(experiment::Options {
                experiment,
                request: experiment::Request {
                    trials,
                    scenes,
                    seed,
                    controllers,
                    values,
                },
                out: out.unwrap_or_else(|| format!("experiment-{}", experiment.name()).into()),
                keep: keep_recordings.unwrap_or(experiment::Keep::default_for(experiment)),
                local: local.unwrap_or(cores),
                zenoh,
            })?
        }
        Command::Scenario { preset } => {
            let scenario = Preset::from_name(&preset)?.scenario();
            println!("{}", serde_json::to_string_pretty(&scenario)?);
        }
        Command::Calibration(args) => calibration::run(args)?,
        Command::Kin {
            command: KinCommand::Fk { q },
        } => {
            anyhow::ensure!(
                q.iter().all(|x| x.is_finite()),
                "joint angles must be finite numbers, got {q:?}"
            );
            let q: [f64; 6] = q
                .try_into()
                .map_err(|_| anyhow::anyhow!("give exactly six joint angles"))?;
            let t = vservo_sim::Puma560::nominal().fk(&q).to_homogeneous();
            let rows: Vec<[f64; 4]> = (0..4)
                .map(|r| [t[(r, 0)], t[(r, 1)], t[(r, 2)], t[(r, 3)]])
                .collect();
            println!("{}", serde_json::json!({ "T": rows }));
        }
        Command::Detect { image, predict } => detect::run(&image, predict.as_deref())?,
        Command::Completions { shell } => completions::run(shell),
        Command::Run(args) => run::run(args)?,
        Command::Bench {
            command: BenchCommand::Detect { iters, json },
        } => bench_detect::run(iters, json)?,
        Command::Bench {
            command: BenchCommand::Fusion { iters, json },
        } => bench_fusion::run(iters, json)?,
        Command::Bench {
            command: BenchCommand::Loop { iters, json },
        } => bench_loop::run(iters, json)?,
        Command::Bench {
            command: BenchCommand::Record { iters, json },
        } => bench_record::run(iters, json)?,
        Command::Bench {
            command:
                BenchCommand::Trial {
                    scenario,
                    controller,
                    seeds,
                    record,
                    json,
                },
        } => bench_trial::run(&scenario, controller, &seeds, record, json)?,
        Command::Bench {
            command:
                BenchCommand::Fuzz {
                    inputs,
                    seed,
                    corpus,
                    json,
                },
        } => bench_fuzz::run(inputs, seed, corpus.as_deref(), json)?,
        Command::Bench {
            command:
                BenchCommand::Soak {
                    tasks,
                    concurrency,
                    sim_s,
                    json,
                },
        } => bench_soak::run(tasks, concurrency, sim_s, json)?,
        Command::Render {
            scenario,
            seed,
            time,
            out,
            json,
        } => render::run(&scenario, seed, time, &out, json)?,
    }
    Ok(())
}

/// Median and 99th percentile of durations (µs).
fn percentiles(mut us: Vec<f64>) -> (f64, f64) {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}
