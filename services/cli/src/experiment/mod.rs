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
use vservo_schemas::messages::{Clock, Recorded, Status, TaskResult, TaskSpec, TaskState};

pub use plan::{
    CAMPAIGN_SCENES, Experiment, Request, SceneInfo, StartKind, Trial, campaign_scene, plan,
    plan_request,
};

/// How long a sweep waits for a first (or a next) worker before giving up.
const NO_WORKER_PATIENCE: Duration = Duration::from_secs(60);
/// Attempts per trial: a worker that dies gives its trial back, up to this.
const MAX_ATTEMPTS: u32 = 3;

pub struct Options {
    pub experiment: Experiment,
    /// Trials or scenes, controllers, swept values, campaign seed.
    pub request: Request,
    pub out: PathBuf,
    /// Which trials' MCAP files stay in --out.
    pub keep: Keep,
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
    /// The trial's MCAP file, relative to --out; None: deleted (--keep-recordings).
    pub recording: Option<String>,
    pub wall_s: f64,
    #[serde(skip)]
    pub series: Vec<Status>,
}

/// Which recordings an experiment keeps (a table1 trial's is about 70 MB,
/// a 30 s time-out's 200 to 370 MB).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Keep {
    /// Every trial's.
    All,
    /// Trials that did not converge, and silent failures.
    Failures,
    /// No trial's: nothing is recorded, which also spares the recorder's work.
    None,
}

impl Keep {
    /// The default: every recording for the paper's experiments, the
    /// failures' for a campaign.
    pub fn default_for(experiment: Experiment) -> Keep {
        match experiment {
            Experiment::Campaign => Keep::Failures,
            _ => Keep::All,
        }
    }

    fn keeps(self, r: &TaskResult) -> bool {
        match self {
            Keep::All => true,
            Keep::Failures => r.state != TaskState::Converged || report::silent_failure(r),
            Keep::None => false,
        }
    }
}

enum WorkerEvent {
    Up(String),
    Down(String),
}

pub fn run(options: Options) -> Result<()> {
    if options.experiment == Experiment::Campaign {
        // Each scene's start is checked against the geometry: a few seconds.
        eprintln!(
            "campaign: drawing {} scenes",
            options.request.scenes.unwrap_or(CAMPAIGN_SCENES)
        );
    }
    let trials = plan_request(options.experiment, &options.request)?;
    let remote = !(options.zenoh.listen.is_empty()
        && options.zenoh.connect.is_empty()
        && options.zenoh.zenoh_config.is_none());
    anyhow::ensure!(
        options.local > 0 || remote,
        "no workers: give --local N, or --connect to worker stacks (vservo up --services {})",
        vservo_schemas::messages::Service::list(&vservo_supervisor::TASK_SERVICES)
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
    let recorders = vservo_recorder::Recorders::default();
    crate::stack::spawn(
        session,
        &[vservo_schemas::messages::Service::Record],
        recordings,
        &Placement::Shared,
        &Placement::Owned(format!("{prefix}-").into()),
        &recorders,
        None,
    );
    let (tx, mut events) = mpsc::unbounded_channel();
    for k in 0..options.local {
        let id = format!("{prefix}-local{k}");
        let names = vservo_supervisor::TASK_SERVICES;
        let placement = Placement::Worker(id.as_str().into());
        crate::stack::spawn(
            session,
            &names,
            recordings,
            &placement,
            &Placement::Shared,
            &recorders,
            None,
        );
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
    let mut plan = Schedule::new(trials.len());
    let mut outcomes: Vec<Option<Outcome>> = vec![None; trials.len()];
    let mut handles: HashMap<String, (String, tokio::task::AbortHandle)> = HashMap::new();
    let mut running = JoinSet::new();
    let mut abandoned: Vec<PathBuf> = Vec::new();
    let mut lonely_since = Instant::now();
    while !plan.is_done() {
        while let Some((k, attempt, worker)) = plan.assign() {
            let id = format!("{prefix}-{k}-{attempt}");
            let file = recordings.join(format!("{}.attempt{attempt}.mcap", trials[k].name));
            let spec = spec_of(
                &trials[k],
                &id,
                &worker,
                (options.keep != Keep::None).then_some(file.as_path()),
            );
            bar.started(&trials[k].name, &worker);
            let (session, worker2) = (session.clone(), worker.clone());
            let handle = running.spawn(async move {
                let t0 = Instant::now();
                let outcome = run_trial(&session, &spec).await;
                let wall_s = t0.elapsed().as_secs_f64();
                (k, worker2, spec.id, file, outcome, wall_s)
            });
            handles.insert(worker, (id, handle));
        }
        if plan.alive.is_empty() && lonely_since.elapsed() > NO_WORKER_PATIENCE {
            bail!(
                "no worker for {NO_WORKER_PATIENCE:?} with {} trial(s) left: start worker stacks (vservo up --services {}) that this process reaches",
                plan.left(),
                vservo_schemas::messages::Service::list(&vservo_supervisor::TASK_SERVICES)
            );
        }
        tokio::select! {
            Some(event) = events.recv() => match event {
                WorkerEvent::Up(id) => {
                    if plan.joined(&id) {
                        bar.note(&format!("worker {id} joined"));
                    }
                }
                WorkerEvent::Down(id) => {
                    let was = plan.busy.get(&id).map(|&k| trials[k].name.clone());
                    let lost = plan
                        .gone(&id)
                        .with_context(|| format!("trial {}", was.unwrap_or_default()))?;
                    if plan.alive.is_empty() {
                        lonely_since = Instant::now();
                    }
                    if let Some((task, handle)) = handles.remove(&id) {
                        handle.abort();
                        let _ = vservo_supervisor::cancel(session, &task, "experiment").await;
                    }
                    match lost {
                        Some(k) => bar.note(&format!(
                            "worker {id} left during {}; the trial goes back in the queue",
                            trials[k].name
                        )),
                        None => bar.note(&format!("worker {id} left")),
                    }
                }
            },
            Some(done) = running.join_next() => {
                let Ok((k, worker, task, file, outcome, wall_s)) = done else {
                    continue; // aborted: its worker left, the trial is queued again
                };
                handles.remove(&worker);
                match outcome {
                    Ok((mut result, series)) => {
                        plan.finished(&worker, k);
                        let name = format!("{}.mcap", trials[k].name);
                        let recording = match options.keep.keeps(&result) {
                            true => {
                                let kept = recordings.join(&name);
                                std::fs::rename(&file, &kept)
                                    .with_context(|| format!("renaming {}", file.display()))?;
                                result.recording = Some(kept.display().to_string());
                                Some(format!("recordings/{name}"))
                            }
                            false => {
                                if file.exists() {
                                    std::fs::remove_file(&file)
                                        .with_context(|| format!("removing {}", file.display()))?;
                                }
                                result.recording = None;
                                None
                            }
                        };
                        bar.finished(&trials[k].name, &worker, &result);
                        outcomes[k] = Some(Outcome {
                            trial: trials[k].clone(),
                            result,
                            worker,
                            attempts: plan.attempts[k],
                            recording,
                            wall_s,
                            series,
                        });
                    }
                    Err(e) => {
                        let _ = vservo_supervisor::cancel(session, &task, "experiment").await;
                        abandoned.push(file);
                        bar.note(&format!("{} failed on worker {worker}: {e:#}", trials[k].name));
                        plan.failed(&worker, k)
                            .with_context(|| format!("trial {}", trials[k].name))?;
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
    for (k, trial) in trials.iter().enumerate() {
        for a in 1..plan.attempts[k] {
            let _ =
                std::fs::remove_file(recordings.join(format!("{}.attempt{a}.mcap", trial.name)));
        }
    }
    Ok(outcomes
        .into_iter()
        .map(|o| o.expect("every trial"))
        .collect())
}

/// Which trial runs where: the queue, and the workers idle or busy. A
/// worker runs one trial at a time; a trial whose worker left, or whose
/// attempt failed, goes back to the front of the queue.
struct Schedule {
    pending: VecDeque<usize>,
    attempts: Vec<u32>,
    done: Vec<bool>,
    alive: HashSet<String>,
    idle: VecDeque<String>,
    /// The trial each busy worker runs.
    busy: HashMap<String, usize>,
}

impl Schedule {
    fn new(trials: usize) -> Schedule {
        Schedule {
            pending: (0..trials).collect(),
            attempts: vec![0; trials],
            done: vec![false; trials],
            alive: HashSet::new(),
            idle: VecDeque::new(),
            busy: HashMap::new(),
        }
    }

    fn is_done(&self) -> bool {
        self.done.iter().all(|d| *d)
    }

    fn left(&self) -> usize {
        self.done.iter().filter(|d| !**d).count()
    }

    /// A worker appeared; false if it was known.
    fn joined(&mut self, worker: &str) -> bool {
        let new = self.alive.insert(worker.to_string());
        if new {
            self.idle.push_back(worker.to_string());
        }
        new
    }

    /// The next (trial, attempt, worker), while a trial waits and a worker is idle.
    fn assign(&mut self) -> Option<(usize, u32, String)> {
        if self.pending.is_empty() {
            return None;
        }
        let worker = self.idle.pop_front()?;
        let k = self.pending.pop_front().expect("checked");
        self.attempts[k] += 1;
        self.busy.insert(worker.clone(), k);
        Some((k, self.attempts[k], worker))
    }

    /// A worker left; returns the trial it was running, queued again.
    fn gone(&mut self, worker: &str) -> Result<Option<usize>> {
        self.alive.remove(worker);
        self.idle.retain(|w| w != worker);
        match self.busy.remove(worker) {
            Some(k) => self.again(k).map(|()| Some(k)),
            None => Ok(None),
        }
    }

    fn freed(&mut self, worker: &str) {
        self.busy.remove(worker);
        if self.alive.contains(worker) && !self.idle.iter().any(|w| w == worker) {
            self.idle.push_back(worker.to_string());
        }
    }

    /// Trial `k` has its result (its worker may have left just as it ended).
    fn finished(&mut self, worker: &str, k: usize) {
        self.done[k] = true;
        self.pending.retain(|&p| p != k);
        self.freed(worker);
    }

    /// Trial `k`'s attempt failed on a worker that is still there.
    fn failed(&mut self, worker: &str, k: usize) -> Result<()> {
        self.freed(worker);
        self.again(k)
    }

    fn again(&mut self, k: usize) -> Result<()> {
        if self.attempts[k] >= MAX_ATTEMPTS {
            bail!("it did not finish in {MAX_ATTEMPTS} attempts");
        }
        if !self.done[k] && !self.pending.contains(&k) {
            self.pending.push_front(k);
        }
        Ok(())
    }
}

fn spec_of(trial: &Trial, id: &str, worker: &str, file: Option<&Path>) -> TaskSpec {
    let mut services = vservo_supervisor::TASK_SERVICES.to_vec();
    if file.is_some() {
        services.push(vservo_recorder::NAME);
    }
    TaskSpec {
        id: id.to_string(),
        controller: trial.controller,
        scenario: trial.scenario.clone(),
        seed: trial.seed,
        clock: Clock::Lockstep,
        services,
        recording: file.map(|f| f.display().to_string()),
        worker: Some(worker.to_string()),
        control: Default::default(),
        filter: Default::default(),
        calibration: Some(vservo_sim::RobotModel::believed(&trial.scenario).calibration()),
    }
}

/// Runs one trial to its result and, if it is recorded, waits until its
/// recording is complete.
async fn run_trial(session: &Session, spec: &TaskSpec) -> Result<(TaskResult, Vec<Status>)> {
    let keys = TaskKeys::new(&spec.id);
    let mut recorded = vservo_bus::Inbox::subscribe(session, &[&keys.recorded()]).await?;
    let mut series = Vec::new();
    let result = vservo_supervisor::follow(session, spec, |s| series.push(s.clone())).await?;
    while spec.recording.is_some() {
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

#[cfg(test)]
mod tests {
    use super::Schedule;

    #[test]
    fn a_trial_given_back_goes_to_a_worker_that_was_idle_with_nothing_to_do() {
        let mut s = Schedule::new(2);
        assert!(s.joined("a") && s.joined("b") && !s.joined("a"));
        assert_eq!(s.assign(), Some((0, 1, "a".into())));
        assert_eq!(s.assign(), Some((1, 1, "b".into())));
        assert_eq!(s.assign(), None);
        s.finished("b", 1);
        // b is idle and the queue empty; asking for work must not lose b.
        assert_eq!(s.assign(), None);
        assert_eq!(s.gone("a").unwrap(), Some(0));
        assert_eq!(s.assign(), Some((0, 2, "b".into())));
        s.finished("b", 0);
        assert!(s.is_done());
    }

    #[test]
    fn a_result_that_beats_its_workers_departure_is_kept_once() {
        let mut s = Schedule::new(1);
        s.joined("a");
        s.joined("b");
        assert_eq!(s.assign(), Some((0, 1, "a".into())));
        assert_eq!(s.gone("a").unwrap(), Some(0));
        s.finished("a", 0);
        assert!(s.is_done());
        assert_eq!(s.assign(), None, "nothing is run twice");
        assert_eq!(s.idle, ["b"]);
    }

    #[test]
    fn failed_attempts_are_retried_up_to_the_limit() {
        let mut s = Schedule::new(1);
        s.joined("a");
        for attempt in 1..=3 {
            assert_eq!(s.assign(), Some((0, attempt, "a".into())));
            let r = s.failed("a", 0);
            assert_eq!(r.is_err(), attempt == 3, "attempt {attempt}");
        }
        assert_eq!(s.left(), 1);
    }
}

/// `vservo experiment`'s arguments.
#[derive(clap::Args)]
pub struct ExperimentArgs {
    #[arg(value_enum)]
    pub(crate) experiment: Experiment,
    /// Trials (seeds 1..N) per controller and swept value (default: 5
    /// for table1, else 1; not for campaign).
    #[arg(long)]
    pub(crate) trials: Option<usize>,
    /// Campaign only: random scenes, each run by every controller
    /// (default 200).
    #[arg(long)]
    pub(crate) scenes: Option<usize>,
    /// Campaign only: the seed its scenes are drawn from (default 1);
    /// scene i of seed S is the same on every machine.
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    /// Run only these controllers (repeatable; default: the experiment's,
    /// hybrid-verge and hybrid for campaign).
    #[arg(long = "controller", value_enum)]
    pub(crate) controllers: Vec<vservo_schemas::messages::Controller>,
    /// Run the sweep (baseline, verge) at these values only (repeatable).
    #[arg(long = "at", allow_negative_numbers = true)]
    pub(crate) values: Vec<f64>,
    /// Output folder (default: experiment-<name>).
    #[arg(long)]
    pub(crate) out: Option<std::path::PathBuf>,
    /// Which trials' MCAP files stay in --out/recordings: all, failures
    /// (not converged, or converged but truly more than 5 mm or 0.05 rad
    /// off) or none (default: failures for campaign, else all).
    #[arg(long, value_enum)]
    pub(crate) keep_recordings: Option<Keep>,
    /// Worker stacks in this process (default: one per core); 0 runs
    /// every trial on the worker stacks found through --connect/--listen.
    #[arg(long)]
    pub(crate) local: Option<usize>,
    #[command(flatten)]
    pub(crate) zenoh: vservo_bus::ZenohArgs,
}

/// Runs `vservo experiment` with its defaults filled in.
pub fn command(a: ExperimentArgs) -> anyhow::Result<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    run(Options {
        experiment: a.experiment,
        request: Request {
            trials: a.trials,
            scenes: a.scenes,
            seed: a.seed,
            controllers: a.controllers,
            values: a.values,
        },
        out: a
            .out
            .unwrap_or_else(|| format!("experiment-{}", a.experiment.name()).into()),
        keep: a.keep_recordings.unwrap_or(Keep::default_for(a.experiment)),
        local: a.local.unwrap_or(cores),
        zenoh: a.zenoh,
    })
}
