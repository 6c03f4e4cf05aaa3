//! `vservo bench trial`: whole `vservo run` tasks, timed twice. Once as a
//! process of their own (start-up, Zenoh, every frame: what a user waits
//! for), and once in this process, where each service's stage timers say
//! where the task's time went. Run it under `taskset -c 0` to hold it to one core.

use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::Serialize;
use vservo_bus::stage::{self, StageTotal};
use vservo_schemas::messages::{Clock, Controller, TaskSpec};

#[derive(Serialize)]
struct Stage {
    stage: &'static str,
    seconds: f64,
    calls: u64,
    ms_per_frame: f64,
}

#[derive(Serialize)]
struct Trial {
    seed: u64,
    state: String,
    frames: u64,
    sim_s: f64,
    /// `vservo run`, as its own process, start to exit.
    process_wall_s: f64,
    realtime_factor: f64,
    /// The same task in this process, start to result.
    task_wall_s: f64,
    stages: Vec<Stage>,
}

#[derive(Serialize)]
struct Report {
    name: &'static str,
    scenario: String,
    controller: &'static str,
    record: bool,
    trials: Vec<Trial>,
    sim_s: f64,
    process_wall_s: f64,
    /// Simulated time over the processes' wall time, all trials together.
    realtime_factor: f64,
    /// Per frame over all trials: each stage, then what the stages leave of
    /// the task's wall time (Zenoh, encoding, scheduling, initialisation).
    ms_per_frame: Vec<(String, f64)>,
}

fn stages(before: &[StageTotal; 5], after: &[StageTotal; 5], frames: u64, wall: f64) -> Vec<Stage> {
    let mut out: Vec<Stage> = before
        .iter()
        .zip(after)
        .map(|(b, a)| Stage {
            stage: a.stage,
            seconds: a.seconds - b.seconds,
            calls: a.calls - b.calls,
            ms_per_frame: 1e3 * (a.seconds - b.seconds) / frames.max(1) as f64,
        })
        .collect();
    let counted: f64 = out.iter().map(|s| s.seconds).sum();
    let rest = (wall - counted).max(0.0);
    out.push(Stage {
        stage: "transport and the rest",
        seconds: rest,
        calls: 0,
        ms_per_frame: 1e3 * rest / frames.max(1) as f64,
    });
    out
}

pub fn run(
    scenario: &str,
    controller: Controller,
    seeds: &[u64],
    record: bool,
    json: bool,
) -> Result<()> {
    let parsed = vservo_schemas::Scenario::load(scenario)?;
    let dir = std::env::temp_dir().join(format!("vservo-trial-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut trials = Vec::new();
    for &seed in seeds {
        let file = dir.join(format!("seed{seed}.mcap"));
        let mut cmd = Command::new(std::env::current_exe()?);
        cmd.args([
            "run",
            "--scenario",
            scenario,
            "--controller",
            controller.name(),
        ])
        .args(["--seed", &seed.to_string(), "--json"])
        .env("VSERVO_LOG", "error")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
        if record {
            cmd.arg("--record").arg(&file);
        }
        let start = Instant::now();
        let out = cmd.output().context("running vservo run")?;
        let process_wall_s = start.elapsed().as_secs_f64();
        let result: serde_json::Value = serde_json::from_slice(&out.stdout)
            .with_context(|| format!("vservo run --seed {seed} printed no result"))?;
        let sim_s = result["sim_time_s"].as_f64().unwrap_or(0.0);

        let mut services = vservo_supervisor::TASK_SERVICES.to_vec();
        if record {
            services.push(vservo_recorder::NAME);
        }
        let spec = TaskSpec {
            recording: record.then(|| {
                dir.join(format!("seed{seed}-in.mcap"))
                    .display()
                    .to_string()
            }),
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
            id: vservo_schemas::keys::new_task_id(),
            controller,
            scenario: parsed.clone(),
            seed,
            clock: Clock::Lockstep,
            services,
        };
        let before = stage::totals();
        let start = Instant::now();
        let inside = crate::run::embedded_task(&spec, |_| {})?;
        let task_wall_s = start.elapsed().as_secs_f64();
        let after = stage::totals();
        if inside.frames != result["frames"].as_u64().unwrap_or(0) {
            bail!(
                "seed {seed}: the task ran {} frames in this process and {} in its own: a run is not deterministic",
                inside.frames,
                result["frames"]
            );
        }
        trials.push(Trial {
            seed,
            state: format!("{:?}", inside.state).to_lowercase(),
            frames: inside.frames,
            sim_s,
            process_wall_s,
            realtime_factor: sim_s / process_wall_s,
            task_wall_s,
            stages: stages(&before, &after, inside.frames, task_wall_s),
        });
    }
    let _ = std::fs::remove_dir_all(&dir);
    let sim_s: f64 = trials.iter().map(|t| t.sim_s).sum();
    let process_wall_s: f64 = trials.iter().map(|t| t.process_wall_s).sum();
    let frames: u64 = trials.iter().map(|t| t.frames).sum();
    let n_stages = trials.first().map_or(0, |t| t.stages.len());
    let ms_per_frame = (0..n_stages)
        .map(|k| {
            let s: f64 = trials.iter().map(|t| t.stages[k].seconds).sum();
            (
                trials[0].stages[k].stage.to_string(),
                1e3 * s / frames.max(1) as f64,
            )
        })
        .collect();
    let report = Report {
        name: "trial",
        scenario: scenario.to_string(),
        controller: controller.name(),
        record,
        trials,
        sim_s,
        process_wall_s,
        realtime_factor: sim_s / process_wall_s,
        ms_per_frame,
    };
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        for t in &report.trials {
            println!(
                "seed {}: {} after {:.2} s simulated ({} frames) in {:.2} s: {:.1}x real time",
                t.seed, t.state, t.sim_s, t.frames, t.process_wall_s, t.realtime_factor
            );
        }
        println!(
            "all: {:.2} s simulated in {:.2} s: {:.1}x real time; per frame:",
            report.sim_s, report.process_wall_s, report.realtime_factor
        );
        for (stage, ms) in &report.ms_per_frame {
            println!("  {stage:<24} {ms:.3} ms");
        }
    }
    Ok(())
}

/// `vservo bench trial`'s arguments.
#[derive(clap::Args)]
pub(crate) struct TrialArgs {
    /// A preset name or a scenario .json file.
    #[arg(long, default_value = "table1")]
    pub(crate) scenario: String,
    #[arg(long, value_enum, default_value_t = vservo_schemas::messages::Controller::Hybrid)]
    pub(crate) controller: vservo_schemas::messages::Controller,
    /// Task seeds (repeatable).
    #[arg(long = "seed", default_values_t = [1, 2, 3])]
    pub(crate) seeds: Vec<u64>,
    /// Record each task too (into a temporary folder), timing the recorder.
    #[arg(long)]
    pub(crate) record: bool,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: TrialArgs) -> Result<()> {
    run(&a.scenario, a.controller, &a.seeds, a.record, a.json)
}
