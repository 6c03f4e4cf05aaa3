//! `vservo experiment`: the paper's experiments re-run through the real
//! stack. Every trial is a lockstep task like the API's: announced on Zenoh,
//! run by a worker's services, recorded to MCAP by this process. Trials go to
//! workers as they free up: workers in this process (`--local`), and worker
//! stacks found on the network (`vservo up` with the whole pipeline); a
//! worker that disappears gives its trial back. Lockstep makes a trial's
//! result the same wherever it ran.

mod plan;
mod report;

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use serde::Serialize;
use tokio::sync::mpsc;
use tokio::task::JoinSet;
use vservo_bus::Placement;
use vservo_bus::zenoh::Session;
use vservo_bus::zenoh::sample::SampleKind;
use vservo_schemas::keys::{ALL_WORKERS, TaskKeys, worker_of};
use vservo_schemas::messages::{Clock, Controller, Recorded, Status, TaskResult, TaskSpec};

pub use plan::{Experiment, Trial, plan};

/// How long a sweep waits for a first (or a next) worker before giving up.
const NO_WORKER_PATIENCE: Duration = Duration::from_secs(60);
/// Attempts per trial: a worker that dies gives its trial back, up to this.
const MAX_ATTEMPTS: u32 = 3;

pub struct Options {
    pub experiment: Experiment,
    pub trials: usize,
    pub controllers: Vec<Controller>,
    /// Swept values to run instead of the experiment's own.
    pub values: Vec<f64>,
    pub out: PathBuf,
    /// Worker stacks to run in this process.
    pub local: usize,
    pub zenoh: vservo_bus::ZenohArgs,
}

/// One trial's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    #[serde(flatten)]
    pub trial: Trial,
    pub result: TaskResult,
    /// The worker that ran the accepted attempt, and how many attempts it took.
    pub worker: String,
    pub attempts: u32,
    /// The trial's MCAP file, relative to --out.
    pub recording: String,
    pub wall_s: f64,
    #[serde(skip)]
    pub series: Vec<Status>,
}

enum WorkerEvent {
    Up(String),
    Down(String),
}

pub fn run(options: Options) -> Result<()> {
    let trials = plan(
        options.experiment,
        options.trials,
        &options.controllers,
        &options.values,
    )?;
    let remote = !(options.zenoh.listen.is_empty()
        && options.zenoh.connect.is_empty()
        && options.zenoh.zenoh_config.is_none());
    anyhow::ensure!(
        options.local > 0 || remote,
        "no workers: give --local N, or --connect to worker stacks (vservo up --services {})",
        vservo_supervisor::TASK_SERVICES.join(",")
    );
    let recordings = options.out.join("recordings");
    std::fs::create_dir_all(&recordings)
        .with_context(|| format!("creating the output folder {}", recordings.display()))?;
    let config = match remote {
        true => options.zenoh.config()?,
        false => vservo_bus::isolated_config()?,
    };
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let started = Instant::now();
    let outcomes = runtime.block_on(async {
        let session = vservo_bus::open(config).await?;
        sweep(&session, &options, trials, &recordings).await
    })?;
    let wall_s = started.elapsed().as_secs_f64();
    report::write(options.experiment, &outcomes, wall_s, &options.out)
}

/// Runs every trial on the workers there are; returns the outcomes in plan
/// order.
async fn sweep(
    session: &Session,
    options: &Options,
    trials: Vec<Trial>,
    recordings: &Path,
) -> Result<Vec<Outcome>> {
    let prefix = format!(
        "x{:x}{:04x}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_micros())
            .unwrap_or(0),
        std::process::id() & 0xffff
    );
    // This process records its own trials, wherever they run.
    let mut services = crate::stack::spawn(
        session,
        &["record".to_string()],
        recordings,
        &Placement::Shared,
        &Placement::Owned(format!("{prefix}-").into()),
    );
    let (tx, mut events) = mpsc::unbounded_channel();
    for k in 0..options.local {
        let id = format!("{prefix}-local{k}");
        let names = vservo_supervisor::TASK_SERVICES.map(String::from);
        let placement = Placement::Worker(id.as_str().into());
        services.extend(crate::stack::spawn(
            session,
            &names,
            recordings,
            &placement,
            &Placement::Shared,
        ));
        let _ = tx.send(WorkerEvent::Up(id));
    }
    let _watch = session
        .liveliness()
        .declare_subscriber(ALL_WORKERS)
        .history(true)
        .callback(move |sample| {
            if let Some(id) = worker_of(sample.key_expr().as_str()) {
                let _ = tx.send(match sample.kind() {
                    SampleKind::Put => WorkerEvent::Up(id.to_string()),
                    SampleKind::Delete => WorkerEvent::Down(id.to_string()),
                });
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("watching for workers on {ALL_WORKERS}: {e}"))?;

    let bar = report::progress(options.experiment, trials.len());
    let mut pending: VecDeque<usize> = (0..trials.len()).collect();
    let mut attempts = vec![0u32; trials.len()];
    let mut outcomes: Vec<Option<Outcome>> = vec![None; trials.len()];
    let mut alive = HashSet::new();
    let mut idle: VecDeque<String> = VecDeque::new();
    let mut busy: HashMap<String, (usize, String, tokio::task::AbortHandle)> = HashMap::new();
    let mut running = JoinSet::new();
    let mut abandoned: Vec<PathBuf> = Vec::new();
    let mut lonely_since = Instant::now();
    while outcomes.iter().any(Option::is_none) {
        while let (Some(_), Some(worker)) = (pending.front(), idle.pop_front()) {
            let k = pending.pop_front().expect("checked");
            attempts[k] += 1;
            let id = format!("{prefix}-{k}-{}", attempts[k]);
            let file = recordings.join(format!("{}.attempt{}.mcap", trials[k].name, attempts[k]));
            let spec = spec_of(&trials[k], &id, &worker, &file);
            bar.started(&trials[k].name, &worker);
            let (session, worker2) = (session.clone(), worker.clone());
            let handle = running.spawn(async move {
                let t0 = Instant::now();
                let outcome = run_trial(&session, &spec).await;
                (
                    k,
                    worker2,
                    spec.id,
                    file,
                    outcome,
                    t0.elapsed().as_secs_f64(),
                )
            });
            busy.insert(worker, (k, id, handle));
        }
        if alive.is_empty() && lonely_since.elapsed() > NO_WORKER_PATIENCE {
            bail!(
                "no worker for {NO_WORKER_PATIENCE:?} with {} trial(s) left: start worker stacks (vservo up --services {}) that this process reaches",
                outcomes.iter().filter(|o| o.is_none()).count(),
                vservo_supervisor::TASK_SERVICES.join(",")
            );
        }
        tokio::select! {
            Some(event) = events.recv() => match event {
                WorkerEvent::Up(id) => {
                    if alive.insert(id.clone()) {
                        bar.note(&format!("worker {id} joined"));
                        idle.push_back(id);
                    }
                }
                WorkerEvent::Down(id) => {
                    alive.remove(&id);
                    idle.retain(|w| *w != id);
                    if alive.is_empty() {
                        lonely_since = Instant::now();
                    }
                    if let Some((k, task, handle)) = busy.remove(&id) {
                        handle.abort();
                        let _ = vservo_supervisor::cancel(session, &task, "experiment").await;
                        bar.note(&format!("worker {id} left during {}; the trial goes back in the queue", trials[k].name));
                        give_back(k, &mut attempts, &mut pending, &trials)?;
                    } else {
                        bar.note(&format!("worker {id} left"));
                    }
                }
            },
            Some(done) = running.join_next() => {
                let Ok((k, worker, task, file, outcome, wall_s)) = done else {
                    continue; // aborted: its worker left, the trial is queued again
                };
                busy.remove(&worker);
                if alive.contains(&worker) {
                    idle.push_back(worker.clone());
                }
                match outcome {
                    Ok((result, series)) => {
                        // Its worker may have left just as it finished.
                        pending.retain(|&p| p != k);
                        let name = format!("{}.mcap", trials[k].name);
                        let kept = recordings.join(&name);
                        std::fs::rename(&file, &kept)
                            .with_context(|| format!("renaming {}", file.display()))?;
                        let mut result = result;
                        result.recording = Some(kept.display().to_string());
                        bar.finished(&trials[k].name, &worker, &result);
                        outcomes[k] = Some(Outcome {
                            trial: trials[k].clone(),
                            result,
                            worker,
                            attempts: attempts[k],
                            recording: format!("recordings/{name}"),
                            wall_s,
                            series,
                        });
                    }
                    Err(e) => {
                        let _ = vservo_supervisor::cancel(session, &task, "experiment").await;
                        abandoned.push(file);
                        bar.note(&format!("{} failed on worker {worker}: {e:#}", trials[k].name));
                        give_back(k, &mut attempts, &mut pending, &trials)?;
                    }
                }
            }
            _ = tokio::time::sleep(Duration::from_secs(1)) => {}
        }
    }
    bar.done();
    // Partial recordings of attempts that did not finish are misleading.
    for file in abandoned {
        let _ = std::fs::remove_file(file);
    }
    for k in 0..trials.len() {
        for a in 1..attempts[k] {
            let _ = std::fs::remove_file(
                recordings.join(format!("{}.attempt{a}.mcap", trials[k].name)),
            );
        }
    }
    Ok(outcomes
        .into_iter()
        .map(|o| o.expect("every trial"))
        .collect())
}

fn give_back(
    k: usize,
    attempts: &mut [u32],
    pending: &mut VecDeque<usize>,
    trials: &[Trial],
) -> Result<()> {
    if attempts[k] >= MAX_ATTEMPTS {
        bail!(
            "trial {} did not finish in {MAX_ATTEMPTS} attempts",
            trials[k].name
        );
    }
    pending.push_front(k);
    Ok(())
}

fn spec_of(trial: &Trial, id: &str, worker: &str, file: &Path) -> TaskSpec {
    let mut services = vservo_supervisor::TASK_SERVICES.map(String::from).to_vec();
    services.push(vservo_recorder::NAME.into());
    TaskSpec {
        id: id.to_string(),
        controller: trial.controller,
        scenario: trial.scenario.clone(),
        seed: trial.seed,
        clock: Clock::Lockstep,
        services,
        recording: Some(file.display().to_string()),
        worker: Some(worker.to_string()),
    }
}

/// Runs one trial to its result and waits until its recording is complete.
async fn run_trial(session: &Session, spec: &TaskSpec) -> Result<(TaskResult, Vec<Status>)> {
    let keys = TaskKeys::new(&spec.id);
    let mut recorded = vservo_bus::Inbox::subscribe(session, &[keys.recorded()]).await?;
    let mut series = Vec::new();
    let result = vservo_supervisor::follow(session, spec, |s| series.push(s.clone())).await?;
    loop {
        let msg = recorded
            .next(vservo_recorder::IDLE)
            .await
            .context("the recorder did not finish the file")?;
        if msg.decode::<Recorded>().is_ok() {
            break;
        }
    }
    Ok((result, series))
}
