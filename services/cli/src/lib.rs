//! The `vservo` command line (contract, "Commands").

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};

mod analyze;
mod bench_fuzz;
mod bench_loop;
mod bench_soak;
mod bench_trial;
mod completions;
pub mod experiment;
mod replay;
mod router;
pub mod stack;
use clap::{Parser, Subcommand};
use vservo_schemas::messages::{Clock, Controller, Service};
use vservo_schemas::{CameraSide, Preset, Scenario};
use vservo_sim::{LED_COUNT, Renderer, World};
use vservo_vision::{Detector, Matcher, Roi};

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
    Run {
        #[arg(long, value_enum, default_value_t = Controller::Hybrid)]
        controller: Controller,
        /// A preset (table1, occlusion) or a scenario .json file.
        #[arg(long, default_value = "table1")]
        scenario: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// lockstep (deterministic) or realtime (25 Hz wall clock).
        #[arg(long, value_enum, default_value_t = Clock::Lockstep)]
        clock: Clock,
        /// Record the task to this MCAP file.
        #[arg(long)]
        record: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Run a long-lived stack: all services, or a subset so that the stack
    /// can be split over processes and machines that share Zenoh.
    Up {
        #[command(flatten)]
        http: HttpArgs,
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
        } => up(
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
        Command::Detect { image, predict } => detect(&image, predict.as_deref())?,
        Command::Completions { shell } => completions::run(shell),
        Command::Run {
            controller,
            scenario,
            seed,
            clock,
            record,
            json,
        } => run_embedded(controller, &scenario, seed, clock, record.as_deref(), json)?,
        Command::Bench {
            command: BenchCommand::Detect { iters, json },
        } => bench_detect(iters, json)?,
        Command::Bench {
            command: BenchCommand::Fusion { iters, json },
        } => bench_fusion(iters, json)?,
        Command::Bench {
            command: BenchCommand::Loop { iters, json },
        } => bench_loop::run(iters, json)?,
        Command::Bench {
            command: BenchCommand::Record { iters, json },
        } => bench_record(iters, json)?,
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
        } => render(&scenario, seed, time, &out, json)?,
    }
    Ok(())
}

fn render(scenario: &str, seed: u64, time: f64, out: &std::path::Path, json: bool) -> Result<()> {
    anyhow::ensure!(
        time.is_finite() && time >= 0.0,
        "--time must be a non-negative number of seconds, got {time}"
    );
    let scenario = Scenario::load(scenario)?;
    let mut world = World::new(&scenario, seed)?;
    world.set_time(time);
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    let mut renderer = Renderer::new(seed);
    let mut image = image::RgbImage::new(1, 1);
    let mut truths = serde_json::Map::new();
    for (side, name) in [(CameraSide::Left, "left"), (CameraSide::Right, "right")] {
        let truth = world.render(&mut renderer, side, &mut image);
        let path = out.join(format!("{name}.png"));
        image
            .save(&path)
            .with_context(|| format!("cannot write {}", path.display()))?;
        truths.insert(name.to_string(), serde_json::to_value(truth)?);
    }
    if json {
        truths.insert("time_s".into(), time.into());
        truths.insert("seed".into(), seed.into());
        println!("{}", serde_json::Value::Object(truths));
    } else {
        eprintln!("wrote {0}/left.png and {0}/right.png", out.display());
    }
    Ok(())
}

/// A predicted LED in a `--predict` file (ids as in the paper, G1 to G6).
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct PredictedLed {
    id: usize,
    x: f64,
    y: f64,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Predictions {
    leds: Vec<PredictedLed>,
}

fn read_rgb_png(path: &std::path::Path) -> Result<image::RgbImage> {
    let img = image::open(path)
        .with_context(|| format!("cannot read {} as a PNG image", path.display()))?;
    match img {
        image::DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        other => anyhow::bail!(
            "{} is a {:?} image; vservo detect needs 8-bit RGB",
            path.display(),
            other.color()
        ),
    }
}

fn detect(path: &std::path::Path, predict: Option<&std::path::Path>) -> Result<()> {
    let image = read_rgb_png(path)?;
    let predicted = predict
        .map(|p| -> Result<[Option<[f64; 2]>; LED_COUNT]> {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            let de = &mut serde_json::Deserializer::from_str(&text);
            let file: Predictions = serde_path_to_error::deserialize(de).map_err(|e| {
                anyhow::anyhow!("{}: field `{}`: {}", p.display(), e.path(), e.inner())
            })?;
            let mut out = [None; LED_COUNT];
            for (k, led) in file.leds.iter().enumerate() {
                anyhow::ensure!(
                    (1..=LED_COUNT).contains(&led.id),
                    "{}: leds[{k}].id must be 1 to 6, got {}",
                    p.display(),
                    led.id
                );
                anyhow::ensure!(
                    led.x.is_finite() && led.y.is_finite(),
                    "{}: leds[{k}] needs finite x and y",
                    p.display()
                );
                out[led.id - 1] = Some([led.x, led.y]);
            }
            Ok(out)
        })
        .transpose()?;
    let roi = predicted.and_then(|p| {
        Roi::around(
            p.iter().flatten().copied(),
            30.0,
            image.width(),
            image.height(),
        )
    });
    let mut found = Vec::new();
    Detector::default().detect(&image, roi, &mut found);
    let mut doc = serde_json::json!({ "candidates": found });
    if let Some(p) = predicted {
        let assoc: Vec<_> = Matcher::default()
            .associate(&p, &found)
            .into_iter()
            .map(|a| serde_json::json!({ "led": a.led + 1, "candidate": a.candidate }))
            .collect();
        doc["associations"] = assoc.into();
    }
    println!("{doc}");
    Ok(())
}

/// Median and 99th percentile of durations (µs).
fn percentiles(mut us: Vec<f64>) -> (f64, f64) {
    us.sort_by(f64::total_cmp);
    let at = |q: f64| us[((us.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99))
}

fn bench_detect(iters: usize, json: bool) -> Result<()> {
    anyhow::ensure!(iters > 0, "--iters must be at least 1");
    let world = World::new(&Preset::Table1.scenario(), 1)?;
    let mut renderer = Renderer::new(1);
    let mut pair = [image::RgbImage::new(1, 1), image::RgbImage::new(1, 1)];
    let mut rois = [None; 2];
    for (k, side) in [CameraSide::Left, CameraSide::Right]
        .into_iter()
        .enumerate()
    {
        let truth = world.render(&mut renderer, side, &mut pair[k]);
        rois[k] = Roi::around(truth.leds.iter().flatten().copied(), 30.0, 384, 288);
    }
    let mut detector = Detector::default();
    let mut found = Vec::with_capacity(64);
    let mut time = |roi: [Option<Roi>; 2]| {
        (0..iters)
            .map(|_| {
                let t0 = std::time::Instant::now();
                for k in 0..2 {
                    found.clear();
                    detector.detect(&pair[k], roi[k], &mut found);
                }
                std::hint::black_box(&found);
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect::<Vec<_>>()
    };
    let (median, p99) = percentiles(time([None; 2]));
    let (roi_median, roi_p99) = percentiles(time(rois));
    let doc = serde_json::json!({
        "name": "detect", "iters": iters, "median_us": median, "p99_us": p99,
        "roi_median_us": roi_median, "roi_p99_us": roi_p99,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!("detect (stereo pair, full frame): median {median:.1} us, p99 {p99:.1} us");
        eprintln!(
            "detect (stereo pair, LED ROI):    median {roi_median:.1} us, p99 {roi_p99:.1} us"
        );
    }
    Ok(())
}

fn bench_fusion(iters: usize, json: bool) -> Result<()> {
    use rand::SeedableRng;
    use vservo_fusion::{Filter, FilterConfig, Variant, synthetic};
    anyhow::ensure!(iters > 0, "--iters must be at least 1");
    let mut world = World::new(&Preset::Table1.scenario(), 1)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let z = synthetic::measure(&mut world, &mut rng, 0.3, [false; 2]);
    let start = synthetic::initial_state(&world, &z).context("the gripper is not in view")?;
    let mut filter = Filter::new(Variant::Hybrid, FilterConfig::default(), start)?;
    let (mut update, mut predict) = (Vec::with_capacity(iters), Vec::with_capacity(iters));
    let mut iterations = 0u64;
    for _ in 0..iters {
        world.step(&synthetic::wander(world.t));
        let z = synthetic::measure(&mut world, &mut rng, 0.3, [false; 2]);
        anyhow::ensure!(
            z.visible() == [LED_COUNT; 2],
            "the benchmark stream lost sight of an LED at t = {:.2} s",
            world.t
        );
        let geometry = synthetic::geometry(&world);
        let t0 = std::time::Instant::now();
        filter.predict(vservo_sim::FRAME_DT_S)?;
        let t1 = std::time::Instant::now();
        let report = filter.update(&geometry, &z)?;
        let t2 = std::time::Instant::now();
        std::hint::black_box(&report);
        iterations += u64::from(report.iterations);
        predict.push((t1 - t0).as_secs_f64() * 1e6);
        update.push((t2 - t1).as_secs_f64() * 1e6);
    }
    let (median, p99) = percentiles(update);
    let (predict_median, _) = percentiles(predict);
    let mean_iterations = iterations as f64 / iters as f64;
    let doc = serde_json::json!({
        "name": "fusion", "iters": iters, "median_us": median, "p99_us": p99,
        "predict_median_us": predict_median, "mean_gauss_newton_iterations": mean_iterations,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!(
            "fusion update (12 LED images + kinematic pose, {mean_iterations:.2} iterations): median {median:.1} us, p99 {p99:.1} us; predict median {predict_median:.1} us"
        );
    }
    Ok(())
}

fn bench_record(iters: usize, json: bool) -> Result<()> {
    use vservo_recorder::{Recording, Sample};
    use vservo_schemas::codec::{IMAGE_SCHEMA, encode_image};
    use vservo_schemas::messages::{ImageHeader, TaskSpec};
    anyhow::ensure!(iters > 0, "--iters must be at least 1");
    let mut world = World::new(&Preset::Table1.scenario(), 1)?;
    let mut renderer = Renderer::new(1);
    // Eight frames of fresh pixel noise, cycled: more than zstd's window, so
    // no frame compresses against an earlier copy of itself.
    let pairs: Vec<_> = (0..8)
        .map(|k| {
            world.set_time(k as f64 * vservo_sim::FRAME_DT_S);
            [CameraSide::Left, CameraSide::Right].map(|side| {
                let mut image = image::RgbImage::new(1, 1);
                world.render(&mut renderer, side, &mut image);
                (side, image)
            })
        })
        .collect();
    let spec = TaskSpec {
        id: "bench".into(),
        controller: vservo_schemas::messages::Controller::Hybrid,
        scenario: Preset::Table1.scenario(),
        seed: 1,
        clock: Default::default(),
        services: Vec::new(),
        recording: None,
        worker: None,
    };
    // A frame's small messages, at their real sizes: the supervisor's status
    // and a full estimate with its covariance.
    let json_payload = vec![b' '; 6 * 1024];
    let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
    let dir = std::env::temp_dir().join(format!("vservo-bench-record-{}", std::process::id()));
    let path = dir.join("bench.mcap");
    let mut rec = Recording::create(&path, &spec)?;
    let (mut buf, mut bytes_in) = (Vec::new(), 0u64);
    let mut per_frame = Vec::with_capacity(iters);
    let t0 = std::time::Instant::now();
    for frame in 0..iters as u64 {
        let t1 = std::time::Instant::now();
        for (side, image) in &pairs[frame as usize % pairs.len()] {
            let header = ImageHeader {
                frame,
                t: frame as f64 * vservo_sim::FRAME_DT_S,
                side: *side,
                width: image.width(),
                height: image.height(),
                gaze: [0.0; 2],
                lit: [true; LED_COUNT],
            };
            encode_image(&header, image.as_raw(), &mut buf);
            bytes_in += buf.len() as u64;
            rec.write(&Sample {
                key: keys.image(*side),
                schema: Some(IMAGE_SCHEMA.into()),
                payload: buf.clone().into(),
                log_time: vservo_recorder::now_ns(),
            })?;
        }
        for key in [
            "status",
            "fusion/estimate",
            "sim/truth",
            "vision/leds/left",
            "vision/leds/right",
        ] {
            bytes_in += json_payload.len() as u64;
            rec.write(&Sample {
                key: format!("vservo/bench/{key}"),
                schema: None,
                payload: json_payload.clone().into(),
                log_time: vservo_recorder::now_ns(),
            })?;
        }
        per_frame.push(t1.elapsed().as_secs_f64() * 1e6);
    }
    let recorded = rec.finish()?;
    let seconds = t0.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    let (median, p99) = percentiles(per_frame);
    let mb_s = bytes_in as f64 / 1e6 / seconds;
    let doc = serde_json::json!({
        "name": "record", "iters": iters, "median_us": median, "p99_us": p99,
        "input_mb_per_s": mb_s, "frames_per_s": iters as f64 / seconds,
        "input_bytes": bytes_in, "file_bytes": recorded.bytes,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!(
            "recorder: {mb_s:.1} MB/s in ({:.0} frames/s, 25 needed), median {median:.0} us a frame; file {:.1}% of the input",
            iters as f64 / seconds,
            100.0 * recorded.bytes as f64 / bytes_in as f64
        );
    }
    Ok(())
}

/// The HTTP API's settings (when `api` is among the services).
#[derive(clap::Args, Debug)]
struct HttpArgs {
    /// Address of the HTTP API.
    #[arg(long, env = "VSERVO_HTTP", default_value = "127.0.0.1:8080")]
    http: String,
    /// Tasks that run at once; more wait in the queue.
    #[arg(long, env = "VSERVO_MAX_RUNNING", default_value_t = 4, value_parser = clap::value_parser!(u16).range(1..))]
    max_running: u16,
    /// Tasks that may wait; past that a new task is answered 429.
    #[arg(long, env = "VSERVO_QUEUE", default_value_t = 64)]
    queue: u16,
    /// HTTP connections served at once; more wait in the kernel's backlog.
    #[arg(long, env = "VSERVO_MAX_CONNECTIONS", default_value_t = 256, value_parser = clap::value_parser!(u16).range(1..))]
    max_connections: u16,
    /// Seconds a client has to send a request's headers, and then its body;
    /// a slower one is cut off (headers) or answered 408 (body).
    #[arg(long, env = "VSERVO_HEADER_TIMEOUT_S", default_value_t = 10.0, value_parser = positive_seconds)]
    header_timeout_s: f64,
    #[arg(long, env = "VSERVO_BODY_TIMEOUT_S", default_value_t = 10.0, value_parser = positive_seconds)]
    body_timeout_s: f64,
    /// A file holding the bearer token that POST and DELETE must carry;
    /// required when --http binds beyond loopback.
    #[arg(long, env = "VSERVO_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// Ended tasks kept: listed, with their result and recording files in
    /// the recordings folder. The oldest beyond it are deleted.
    #[arg(long, env = "VSERVO_RETAIN_TASKS", default_value_t = 10_000, value_parser = clap::value_parser!(u32).range(1..))]
    retain_tasks: u32,
    /// Ended tasks older than this many days are deleted too.
    #[arg(long, env = "VSERVO_RETAIN_DAYS", value_parser = positive_days)]
    retain_days: Option<f64>,
}

/// A retention age in days: a number in (0, 36500].
fn positive_days(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of days"))?;
    (v > 0.0 && v <= 36500.0)
        .then_some(v)
        .ok_or_else(|| format!("{v} days is out of range: give more than 0 and at most 36500"))
}

/// A timeout in seconds: a number in (0, 3600].
fn positive_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("`{s}` is not a number of seconds"))?;
    (v > 0.0 && v <= 3600.0)
        .then_some(v)
        .ok_or_else(|| format!("{v} s is out of range: give more than 0 and at most 3600"))
}

impl HttpArgs {
    fn token(&self) -> Result<Option<String>> {
        let Some(path) = &self.token_file else {
            let loopback = self
                .http
                .parse::<std::net::SocketAddr>()
                .map(|a| a.ip().is_loopback())
                .unwrap_or(self.http.starts_with("localhost:"));
            anyhow::ensure!(
                loopback,
                "refusing to serve the API on {} without --token-file: anyone who can reach it \
                 could start and cancel tasks (bind 127.0.0.1, or give a token file)",
                self.http
            );
            return Ok(None);
        };
        let token = std::fs::read_to_string(path)
            .with_context(|| format!("reading the token file {}", path.display()))?
            .trim()
            .to_string();
        anyhow::ensure!(
            token.len() >= 16 && token.is_ascii() && !token.contains(char::is_whitespace),
            "the token in {} must be at least 16 printable characters on one line",
            path.display()
        );
        Ok(Some(token))
    }
}

/// A worker id unique on the network in practice: the host and the process.
fn default_worker_id() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let host: String = host
        .trim()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    match host.is_empty() {
        true => format!("worker-{}", std::process::id()),
        false => format!("{host}-{}", std::process::id()),
    }
}

fn up(
    http: &HttpArgs,
    services: &[Service],
    recordings: &std::path::Path,
    worker: Option<String>,
    foxglove: Option<&str>,
    mut zenoh: vservo_bus::ZenohArgs,
) -> Result<()> {
    let names = stack::distinct(services);
    if let Some(id) = &worker {
        anyhow::ensure!(
            vservo_schemas::keys::valid_task_id(id),
            "--worker `{id}` must be 1 to 64 of A-Z, a-z, 0-9, _ and -"
        );
        anyhow::ensure!(
            stack::is_worker(&names),
            "--worker needs the whole pipeline in --services ({})",
            vservo_schemas::messages::Service::list(&vservo_supervisor::TASK_SERVICES)
        );
    }
    if zenoh.listen.is_empty() && zenoh.connect.is_empty() && zenoh.zenoh_config.is_none() {
        zenoh.listen.push("tcp/127.0.0.1:7447".into());
    }
    std::fs::create_dir_all(recordings)
        .with_context(|| format!("creating the recordings folder {}", recordings.display()))?;
    let token = match names.contains(&Service::Api) {
        true => http.token()?,
        false => None,
    };
    let config = zenoh.config()?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let session = vservo_bus::open(config).await?;
        // A stack with the whole pipeline is a worker: experiments find it
        // by its token and hand it trials. Its recorder keeps to unassigned
        // tasks, as an experiment records its trials itself.
        let worker = stack::is_worker(&names).then(|| worker.unwrap_or_else(default_worker_id));
        let placement = match &worker {
            Some(id) => vservo_bus::Placement::Worker(id.as_str().into()),
            None => vservo_bus::Placement::Shared,
        };
        let _token = match &worker {
            Some(id) => Some(vservo_bus::declare_worker(&session, id).await?),
            None => None,
        };
        let mut running = stack::spawn(
            &session,
            &names,
            recordings,
            &placement,
            &vservo_bus::Placement::Shared,
        );
        if let Some(addr) = foxglove {
            let port = vservo_recorder::live::serve(session.clone(), addr).await?;
            let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
            eprintln!("vservo up: Foxglove live view on ws://{host}:{port}");
        }
        if names.contains(&Service::Api) {
            let limits = vservo_api::Limits {
                running: http.max_running.into(),
                queued: http.queue.into(),
                connections: http.max_connections.into(),
                header_timeout: std::time::Duration::from_secs_f64(http.header_timeout_s),
                body_timeout: std::time::Duration::from_secs_f64(http.body_timeout_s),
                retain_tasks: http.retain_tasks as usize,
                retain_age: http
                    .retain_days
                    .map(|d| std::time::Duration::from_secs_f64(d * 86_400.0)),
            };
            let api = vservo_api::Api::new(
                session.clone(),
                names.clone(),
                recordings.to_path_buf(),
                limits,
                token,
            );
            let (addr, server) = vservo_api::bind(api, &http.http).await?;
            eprintln!("vservo up: dashboard on http://{addr}/");
            eprintln!("vservo up: HTTP API on http://{addr}/api/v1");
            running.push(server);
        }
        let endpoints: Vec<String> = zenoh.listen.iter().chain(&zenoh.connect).cloned().collect();
        let role = worker
            .as_ref()
            .map(|id| format!(" as worker {id}"))
            .unwrap_or_default();
        eprintln!(
            "vservo up: running {}{role} (Zenoh {}); Ctrl-C stops",
            Service::list(&names),
            endpoints.join(" ")
        );
        let stopped = until_stopped(running).await;
        let open = tokio::task::spawn_blocking(|| {
            vservo_recorder::finish_all(std::time::Duration::from_secs(10))
        })
        .await
        .unwrap_or(0);
        if open > 0 {
            eprintln!("vservo up: {open} recording(s) could not be finished in time");
        }
        stopped
    })
}

/// Resolves on SIGINT or SIGTERM.
async fn shutdown() -> Result<()> {
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("installing the SIGTERM handler")?;
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    tokio::signal::ctrl_c()
        .await
        .context("waiting for Ctrl-C")?;
    Ok(())
}

/// Waits for SIGINT/SIGTERM, or for the first service to end (with its
/// error, if it failed).
async fn until_stopped(running: Vec<tokio::task::JoinHandle<Result<()>>>) -> Result<()> {
    let mut set = tokio::task::JoinSet::new();
    for handle in running {
        set.spawn(handle);
    }
    tokio::select! {
        r = shutdown() => r,
        Some(ended) = set.join_next() => match ended {
            Ok(Ok(Ok(()))) => Ok(()),
            Ok(Ok(Err(e))) => Err(e.context("a service stopped")),
            Ok(Err(e)) | Err(e) => Err(anyhow::anyhow!("a service panicked: {e}")),
        },
    }
}

/// A progress line over the task's sim time, on stderr when it is a
/// terminal (so nothing is drawn into logs, pipes or tests).
fn progress_line(spec: &vservo_schemas::messages::TaskSpec) -> Option<indicatif::ProgressBar> {
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        return None;
    }
    let bar = indicatif::ProgressBar::new((spec.scenario.max_time_s * 100.0) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:24} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    Some(bar)
}

/// One status as the progress line shows it.
fn status_line(s: &vservo_schemas::messages::Status) -> String {
    let or_dash = |v: Option<f64>, digits: usize| v.map_or("-".into(), |v| format!("{v:.digits$}"));
    format!(
        "t {:.2} s  e_T {} mm  e_theta {} rad  LEDs {}/{}  {}",
        s.t,
        or_dash(s.e_t_mm, 2),
        or_dash(s.e_theta_rad, 4),
        s.visible[0],
        s.visible[1],
        s.gating
    )
}

/// Runs `spec` on every service in this process, over one isolated Zenoh
/// session, and returns its result once the recording (if any) is complete.
pub(crate) fn embedded_task(
    spec: &vservo_schemas::messages::TaskSpec,
    on_status: impl FnMut(&vservo_schemas::messages::Status),
) -> Result<vservo_schemas::messages::TaskResult> {
    use vservo_schemas::messages::Recorded;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let session = vservo_bus::open(vservo_bus::isolated_config()?).await?;
        let shared = vservo_bus::Placement::Shared;
        // The recorder writes only inside its folder: the one --record names.
        let path = spec.recording.as_deref().map(std::path::Path::new);
        let folder = path
            .and_then(|p| p.parent())
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        let _services = stack::spawn(&session, &spec.services, folder, &shared, &shared);
        let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
        let mut recorded = vservo_bus::Inbox::subscribe(&session, &[keys.recorded()]).await?;
        let result = vservo_supervisor::follow(&session, spec, on_status).await?;
        // The file is complete once the recorder says so.
        while spec.recording.is_some() {
            let msg = recorded
                .next(vservo_recorder::IDLE)
                .await
                .context("the recorder did not finish the file")?;
            if let Ok(r) = msg.decode::<Recorded>() {
                tracing::info!(path = %r.path, messages = r.messages, bytes = r.bytes, "recorded");
                if let Some(e) = &r.error {
                    eprintln!(
                        "vservo run: warning: the recording {} stopped short ({e}); it holds the first {} messages",
                        r.path, r.messages
                    );
                }
                break;
            }
        }
        anyhow::Ok(result)
    })
}

fn run_embedded(
    controller: Controller,
    scenario: &str,
    seed: u64,
    clock: Clock,
    record: Option<&std::path::Path>,
    json: bool,
) -> Result<()> {
    use vservo_schemas::messages::TaskSpec;
    let mut services = vservo_supervisor::TASK_SERVICES.to_vec();
    if record.is_some() {
        services.push(vservo_recorder::NAME);
    }
    let spec = TaskSpec {
        recording: record.map(|p| p.display().to_string()),
        worker: None,
        id: vservo_schemas::keys::new_task_id(),
        controller,
        scenario: Scenario::load(scenario)?,
        seed,
        clock,
        services,
    };
    // The services refuse a spec that fails its check; say why here instead.
    vservo_schemas::check::Check::check(&spec).context("--record")?;
    let progress = progress_line(&spec);
    let result = embedded_task(&spec, |s| {
        if let Some(bar) = &progress {
            bar.set_position((s.t * 100.0) as u64);
            bar.set_message(status_line(s));
        }
    });
    if let Some(bar) = progress {
        bar.finish_and_clear();
    }
    let result = result?;
    if json {
        println!("{}", serde_json::to_string(&result)?);
    } else {
        let f = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
        println!(
            "{} {}: {:?} after {:.2} s ({} frames); e_T {} mm, e_theta {} rad (true {} mm, {} rad); K1 {}{}",
            result.controller.name(),
            result.id,
            result.state,
            result.sim_time_s,
            result.frames,
            f(result.e_t_mm, 2),
            f(result.e_theta_rad, 4),
            f(result.true_e_t_mm, 2),
            f(result.true_e_theta_rad, 4),
            f(result.k1, 4),
            result
                .error
                .as_ref()
                .map(|e| format!("; {e}"))
                .unwrap_or_default()
        );
    }
    if result.state != vservo_schemas::messages::TaskState::Converged {
        return Err(NotConverged.into());
    }
    Ok(())
}
