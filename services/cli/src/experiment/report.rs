//! What an experiment leaves in --out: `results.json` (every trial, and the
//! summary), `results.md` (the table), `series/<trial>.csv` (each control
//! cycle) and SVG plots after the paper's figures (a campaign: the CDFs of
//! the true errors).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;
use plotters::prelude::*;
use serde::Serialize;
use vservo_schemas::messages::{Controller, TaskResult, TaskState};

use super::{Experiment, Outcome, SceneInfo, StartKind};

/// The progress bar, and a line per event where there is no terminal to draw it on.
pub struct Progress(ProgressBar);

pub fn progress(experiment: Experiment, trials: usize) -> Progress {
    let bar = ProgressBar::new(trials as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} trials (eta {eta}) {msg}",
        )
        .expect("a valid template"),
    );
    bar.set_prefix(format!("experiment {}", experiment.name()));
    Progress(bar)
}

impl Progress {
    pub fn note(&self, line: &str) {
        match self.0.is_hidden() {
            true => eprintln!("{line}"),
            false => self.0.println(line),
        }
    }

    pub fn started(&self, trial: &str, worker: &str) {
        self.0.set_message(format!("{trial} on {worker}"));
        if self.0.is_hidden() {
            eprintln!("started {trial} on worker {worker}");
        }
    }

    pub fn finished(&self, trial: &str, worker: &str, r: &TaskResult) {
        self.0.inc(1);
        let f = |v: Option<f64>, d: usize| v.map_or("-".into(), |v| format!("{v:.d$}"));
        self.note(&format!(
            "finished {trial} on worker {worker}: {} after {:.2} s, true e_T {} mm, e_theta {} rad, K1 {}",
            state_name(r.state),
            r.sim_time_s,
            f(r.true_e_t_mm, 2),
            f(r.true_e_theta_rad, 4),
            f(r.k1, 3)
        ));
    }

    pub fn done(&self) {
        self.0.finish_and_clear();
    }
}

fn state_name(s: TaskState) -> String {
    serde_json::to_value(s)
        .ok()
        .and_then(|v| v.as_str().map(String::from))
        .unwrap_or_default()
}

/// Mean and sample variance (n − 1) of the values there are, and how many.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Stat {
    pub n: usize,
    pub mean: Option<f64>,
    pub var: Option<f64>,
}

fn stat(values: impl Iterator<Item = Option<f64>>) -> Stat {
    let v: Vec<f64> = values.flatten().collect();
    let n = v.len();
    let mean = (n > 0).then(|| v.iter().sum::<f64>() / n as f64);
    let var = mean
        .filter(|_| n > 1)
        .map(|m| v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64);
    Stat { n, mean, var }
}

/// One row of the summary: a controller (at a swept value).
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub controller: Controller,
    pub x: Option<f64>,
    pub trials: usize,
    pub converged: usize,
    pub e_t_mm: Stat,
    pub e_theta_rad: Stat,
    pub true_e_t_mm: Stat,
    pub true_e_theta_rad: Stat,
    pub k1: Stat,
}

fn rows(outcomes: &[Outcome]) -> Vec<Row> {
    let mut keys: Vec<(Controller, Option<f64>)> = Vec::new();
    for o in outcomes {
        let key = (o.trial.controller, o.trial.x);
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    keys.into_iter()
        .map(|(controller, x)| {
            let of: Vec<&TaskResult> = outcomes
                .iter()
                .filter(|o| o.trial.controller == controller && o.trial.x == x)
                .map(|o| &o.result)
                .collect();
            Row {
                controller,
                x,
                trials: of.len(),
                converged: of
                    .iter()
                    .filter(|r| r.state == TaskState::Converged)
                    .count(),
                e_t_mm: stat(of.iter().map(|r| r.e_t_mm)),
                e_theta_rad: stat(of.iter().map(|r| r.e_theta_rad)),
                true_e_t_mm: stat(of.iter().map(|r| r.true_e_t_mm)),
                true_e_theta_rad: stat(of.iter().map(|r| r.true_e_theta_rad)),
                k1: stat(of.iter().map(|r| r.k1)),
            }
        })
        .collect()
}

#[derive(Serialize)]
struct Document<'a> {
    experiment: Experiment,
    wall_s: f64,
    workers: Vec<&'a str>,
    summary: serde_json::Value,
    trials: &'a [Outcome],
}

pub fn write(experiment: Experiment, outcomes: &[Outcome], wall_s: f64, out: &Path) -> Result<()> {
    let mut workers: Vec<&str> = outcomes.iter().map(|o| o.worker.as_str()).collect();
    workers.sort();
    workers.dedup();
    let json = out.join("results.json");
    let write_json = |summary: serde_json::Value| -> Result<()> {
        let doc = Document {
            experiment,
            wall_s,
            workers: workers.clone(),
            summary,
            trials: outcomes,
        };
        std::fs::write(&json, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", json.display()))
    };
    write_series(out, outcomes)?;
    let md = match experiment {
        Experiment::Campaign => {
            let summary = campaign_summary(outcomes);
            write_json(serde_json::to_value(&summary)?)?;
            let plot = plot_campaign(&summary, outcomes, out)?;
            campaign_markdown(&summary, outcomes, wall_s, &plot)
        }
        _ => {
            let summary = rows(outcomes);
            write_json(serde_json::to_value(&summary)?)?;
            let plots = plot(experiment, outcomes, &summary, out)?;
            markdown(experiment, &summary, outcomes, wall_s, &plots)
        }
    };
    let path = out.join("results.md");
    std::fs::write(&path, &md).with_context(|| format!("writing {}", path.display()))?;
    print!("{md}");
    eprintln!(
        "experiment {}: {} trials in {wall_s:.1} s; {} and {} written",
        experiment.name(),
        outcomes.len(),
        path.display(),
        json.display()
    );
    Ok(())
}

fn cell(s: &Stat, digits: usize) -> String {
    match (s.mean, s.var) {
        (Some(m), Some(v)) => format!("{m:.digits$} ({v:.*})", digits + 1),
        (Some(m), None) => format!("{m:.digits$}"),
        _ => "-".into(),
    }
}

fn markdown(
    experiment: Experiment,
    summary: &[Row],
    outcomes: &[Outcome],
    wall_s: f64,
    plots: &[String],
) -> String {
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# vservo experiment {}\n\n{} trials in {wall_s:.1} s (wall). Cells: mean (sample variance) over the trials; \
         e_T in mm, e_theta in rad; measured = the paper's stereo reconstructions averaged over ten frames, \
         true = the simulator's ground truth.\n",
        experiment.name(),
        outcomes.len()
    );
    let swept = experiment.sweep().map(|(name, _)| name);
    let lead = swept.map(|n| format!("| {n} ")).unwrap_or_default();
    let _ = writeln!(
        md,
        "{lead}| controller | converged | e_T | e_theta | true e_T | true e_theta | K1 |"
    );
    let _ = writeln!(
        md,
        "{}|---|---|---|---|---|---|---|",
        swept.map(|_| "|---").unwrap_or_default()
    );
    for r in summary {
        let lead = r.x.map(|x| format!("| {x:+.2} ")).unwrap_or_default();
        let _ = writeln!(
            md,
            "{lead}| {} | {}/{} | {} | {} | {} | {} | {} |",
            r.controller.name(),
            r.converged,
            r.trials,
            cell(&r.e_t_mm, 2),
            cell(&r.e_theta_rad, 4),
            cell(&r.true_e_t_mm, 2),
            cell(&r.true_e_theta_rad, 4),
            cell(&r.k1, 3),
        );
    }
    if !plots.is_empty() {
        let _ = writeln!(md);
        for p in plots {
            let _ = writeln!(md, "![{p}]({p})");
        }
    }
    md
}

fn write_series(out: &Path, outcomes: &[Outcome]) -> Result<()> {
    let dir = out.join("series");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let f = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    for o in outcomes {
        let mut csv = String::from(
            "frame,t,state,e_t_mm,e_theta_rad,true_e_t_mm,true_e_theta_rad,k1,visible_left,visible_right,gating\n",
        );
        for s in &o.series {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{},{},{}",
                s.frame,
                s.t,
                state_name(s.state),
                f(s.e_t_mm),
                f(s.e_theta_rad),
                f(s.true_e_t_mm),
                f(s.true_e_theta_rad),
                f(s.k1),
                s.visible[0],
                s.visible[1],
                s.gating
            );
        }
        let path = dir.join(format!("{}.csv", o.trial.name));
        std::fs::write(&path, csv).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn plot_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing the plot: {e}")
}

fn colour(c: Controller) -> RGBColor {
    match c {
        Controller::Hybrid => RGBColor(200, 30, 30),
        Controller::HybridVerge => RGBColor(20, 140, 60),
        Controller::Ecl => RGBColor(30, 60, 200),
        Controller::Eol => RGBColor(120, 120, 120),
    }
}

type Line = (String, RGBColor, Vec<(f64, f64)>);

/// How a panel looks: markers on the points, the y axis from zero, the legend left or right.
struct Look {
    points: bool,
    from_zero: bool,
    legend_left: bool,
}

const SWEEP: Look = Look {
    points: true,
    from_zero: true,
    legend_left: true,
};
const TIME: Look = Look {
    points: false,
    from_zero: true,
    legend_left: false,
};

/// One panel of lines; a line with an empty name stays out of the legend.
fn panel(
    area: &DrawingArea<SVGBackend, plotters::coord::Shift>,
    title: &str,
    x_desc: &str,
    lines: &[Line],
    look: &Look,
) -> Result<()> {
    let all = lines.iter().flat_map(|(_, _, p)| p.iter());
    let (mut x0, mut x1, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    for (x, y) in all {
        (x0, x1, y1) = (x0.min(*x), x1.max(*x), y1.max(*y));
    }
    if !x0.is_finite() {
        (x0, x1) = (0.0, 1.0);
    }
    let pad = ((x1 - x0) * 0.04).max(1e-3);
    let low = lines
        .iter()
        .flat_map(|(_, _, p)| p.iter().map(|(_, y)| *y))
        .fold(f64::INFINITY, f64::min);
    let y_lo = match look.from_zero || !low.is_finite() {
        true => low.min(0.0),
        false => low - (y1 - low).max(1e-3) * 0.08,
    };
    let y_hi = (y1 + (y1 - y_lo) * 0.08).max(y_lo + 1e-6);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(56)
        .build_cartesian_2d(x0 - pad..x1 + pad, y_lo..y_hi)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .draw()
        .map_err(plot_err)?;
    for (name, c, p) in lines {
        let c = *c;
        let drawn = chart
            .draw_series(LineSeries::new(p.iter().copied(), c.stroke_width(2)))
            .map_err(plot_err)?;
        if !name.is_empty() {
            drawn
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], c));
        }
        if look.points {
            chart
                .draw_series(p.iter().map(|&xy| Circle::new(xy, 3, c.filled())))
                .map_err(plot_err)?;
        }
    }
    chart
        .configure_series_labels()
        .position(match look.legend_left {
            true => SeriesLabelPosition::UpperLeft,
            false => SeriesLabelPosition::UpperRight,
        })
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

/// The experiment's figures; returns their file names.
fn plot(
    experiment: Experiment,
    outcomes: &[Outcome],
    summary: &[Row],
    out: &Path,
) -> Result<Vec<String>> {
    let name = format!("{}.svg", experiment.name());
    let path = out.join(&name);
    let rows = if experiment.sweep().is_some() { 2 } else { 3 };
    let root = SVGBackend::new(&path, (900, 380 * rows)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let panels = root.split_evenly((rows as usize, 1));
    match experiment.sweep() {
        // Figs. 9 and 10: the final true e_T and K1 against the swept error.
        Some((x_desc, _)) => {
            let mut controllers: Vec<Controller> = Vec::new();
            for r in summary {
                if !controllers.contains(&r.controller) {
                    controllers.push(r.controller);
                }
            }
            let lines = |f: &dyn Fn(&Row) -> Option<f64>| -> Vec<Line> {
                controllers
                    .iter()
                    .map(|&c| {
                        let p = summary
                            .iter()
                            .filter(|r| r.controller == c)
                            .filter_map(|r| Some((r.x?, f(r)?)))
                            .collect();
                        (c.name().to_string(), colour(c), p)
                    })
                    .collect()
            };
            panel(
                &panels[0],
                "final true e_T (mm)",
                x_desc,
                &lines(&|r| r.true_e_t_mm.mean),
                &SWEEP,
            )?;
            panel(
                &panels[1],
                "final K1",
                x_desc,
                &lines(&|r| r.k1.mean),
                &SWEEP,
            )?;
        }
        // Table I and Fig. 8: true e_T, K1 and the left camera's LEDs over
        // time, a line per trial.
        None => {
            // The legend names each controller once.
            let lines = |f: &dyn Fn(&vservo_schemas::messages::Status) -> Option<f64>| {
                let mut named = Vec::new();
                outcomes
                    .iter()
                    .map(|o| {
                        let p = o.series.iter().filter_map(|s| Some((s.t, f(s)?))).collect();
                        let c = o.trial.controller;
                        let name = match named.contains(&c) {
                            true => String::new(),
                            false => {
                                named.push(c);
                                c.name().to_string()
                            }
                        };
                        (name, colour(c), p)
                    })
                    .collect::<Vec<Line>>()
            };
            panel(
                &panels[0],
                "true e_T (mm)",
                "sim time (s)",
                &lines(&|s| s.true_e_t_mm),
                &TIME,
            )?;
            let k1 = Look {
                from_zero: false,
                ..TIME
            };
            panel(&panels[1], "K1", "sim time (s)", &lines(&|s| s.k1), &k1)?;
            panel(
                &panels[2],
                "LEDs the left camera sees",
                "sim time (s)",
                &lines(&|s| Some(s.visible[0] as f64)),
                &TIME,
            )?;
        }
    }
    root.present().map_err(plot_err)?;
    Ok(vec![name])
}

/// A converged trial truly further off than this is a silent failure: its
/// controller stopped, sure it was done.
pub const SILENT_E_T_MM: f64 = 5.0;
pub const SILENT_E_THETA_RAD: f64 = 0.05;
/// The paper's verge range: within it a linear error model holds.
const PAPER_VERGE_RAD: f64 = 0.05;
/// A timed-out trial whose true e_T is within this fraction of its start's
/// distance never got anywhere.
const STUCK_FRACTION: f64 = 0.1;
/// Example trial names per reason.
const EXAMPLES: usize = 4;

pub fn silent_failure(r: &TaskResult) -> bool {
    r.state == TaskState::Converged
        && (r.true_e_t_mm.is_some_and(|e| e > SILENT_E_T_MM)
            || r.true_e_theta_rad.is_some_and(|e| e > SILENT_E_THETA_RAD))
}

/// Timed out within 10 % of the start's distance from the goal.
fn stuck(o: &Outcome) -> bool {
    let start_mm = 1e3 * Vector3::from(o.trial.scenario.initial_error.translation_m).norm();
    o.result.state == TaskState::TimedOut
        && o.result
            .true_e_t_mm
            .is_some_and(|e| (e - start_mm).abs() <= STUCK_FRACTION * start_mm)
}

/// Median, 95th percentile and maximum of the values there are (quantiles
/// interpolated linearly between order statistics), and how many were missing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Spread {
    pub n: usize,
    pub missing: usize,
    pub median: Option<f64>,
    pub p95: Option<f64>,
    pub max: Option<f64>,
}

fn spread(values: impl Iterator<Item = Option<f64>>) -> Spread {
    let (mut v, mut missing) = (Vec::new(), 0);
    for x in values {
        match x {
            Some(x) => v.push(x),
            None => missing += 1,
        }
    }
    v.sort_by(f64::total_cmp);
    let q = |q: f64| {
        let h = (v.len() - 1) as f64 * q;
        let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
        v[lo] + (h - lo as f64) * (v[hi] - v[lo])
    };
    let any = !v.is_empty();
    Spread {
        n: v.len(),
        missing,
        median: any.then(|| q(0.5)),
        p95: any.then(|| q(0.95)),
        max: v.last().copied(),
    }
}

/// Similar reasons count together: the text before the first ':' with
/// every number as '#' ("timed out after # s without a target to servo to").
fn reason_group(error: Option<&str>) -> String {
    let Some(e) = error else {
        return "(no reason given)".into();
    };
    let head: Vec<char> = e
        .split(':')
        .next()
        .unwrap_or_default()
        .trim()
        .chars()
        .collect();
    let mut group = String::new();
    for (k, &c) in head.iter().enumerate() {
        let decimal_point =
            c == '.' && group.ends_with('#') && head.get(k + 1).is_some_and(char::is_ascii_digit);
        match c.is_ascii_digit() || decimal_point {
            true if group.ends_with('#') => {}
            true => group.push('#'),
            false => group.push(c),
        }
    }
    group
}

/// Failed or timed-out trials of one controller that share a reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Reason {
    pub state: TaskState,
    pub group: String,
    pub count: usize,
    /// The first one's full reason.
    pub example: Option<String>,
    /// A few of their names.
    pub trials: Vec<String>,
}

fn reasons(of: &[&Outcome]) -> Vec<Reason> {
    let mut out: Vec<Reason> = Vec::new();
    for o in of {
        let state = o.result.state;
        if !matches!(state, TaskState::Failed | TaskState::TimedOut) {
            continue;
        }
        let group = reason_group(o.result.error.as_deref());
        match out
            .iter_mut()
            .find(|r| r.state == state && r.group == group)
        {
            Some(r) => {
                r.count += 1;
                if r.trials.len() < EXAMPLES {
                    r.trials.push(o.trial.name.clone());
                }
            }
            None => out.push(Reason {
                state,
                group,
                count: 1,
                example: o.result.error.clone(),
                trials: vec![o.trial.name.clone()],
            }),
        }
    }
    out.sort_by_key(|x| std::cmp::Reverse(x.count));
    out
}

/// A silent failure, with what the cameras measured and what the scene drew.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Silent {
    pub trial: String,
    pub true_e_t_mm: Option<f64>,
    pub true_e_theta_rad: Option<f64>,
    pub e_t_mm: Option<f64>,
    pub e_theta_rad: Option<f64>,
    /// Why the cameras could not measure them.
    pub unmeasured_reason: Option<String>,
    pub k1: Option<f64>,
    pub verge_offset_rad: f64,
    pub baseline_scale: f64,
    pub start: Option<StartKind>,
}

/// Outcomes and true errors of a subset of one controller's trials.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Subset {
    pub trials: usize,
    pub converged: usize,
    pub silent_failures: usize,
    pub true_e_t_mm: Spread,
    pub true_e_theta_rad: Spread,
}

fn subset(of: &[&Outcome]) -> Subset {
    Subset {
        trials: of.len(),
        converged: of
            .iter()
            .filter(|o| o.result.state == TaskState::Converged)
            .count(),
        silent_failures: of.iter().filter(|o| silent_failure(&o.result)).count(),
        true_e_t_mm: spread(of.iter().map(|o| o.result.true_e_t_mm)),
        true_e_theta_rad: spread(of.iter().map(|o| o.result.true_e_theta_rad)),
    }
}

/// A named subset of one controller's trials.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Group {
    pub group: String,
    #[serde(flatten)]
    pub subset: Subset,
}

/// The groups of `of` by `key`, in the order of `names`; empty ones left out.
fn groups(of: &[&Outcome], names: &[String], key: impl Fn(&SceneInfo) -> String) -> Vec<Group> {
    names
        .iter()
        .map(|name| {
            let of: Vec<&Outcome> = of
                .iter()
                .copied()
                .filter(|o| o.trial.scene.as_ref().is_some_and(|s| key(s) == *name))
                .collect();
            Group {
                group: name.clone(),
                subset: subset(&of),
            }
        })
        .filter(|g| g.subset.trials > 0)
        .collect()
}

/// Whether both cameras see 3 or more LEDs.
fn seen(leds: [usize; 2]) -> &'static str {
    match leds.iter().all(|&n| n >= 3) {
        true => "seen",
        false => "not seen",
    }
}

const VIEWS: [&str; 2] = ["seen", "not seen"];

fn start_group(s: &SceneInfo) -> String {
    format!("{}, gripper {}", s.start.name(), seen(s.leds_at_start))
}

fn target_group(s: &SceneInfo) -> String {
    match s.target_hidden_at_start {
        true => "hidden by the gripper".into(),
        false => "in view".into(),
    }
}

/// One controller over the whole campaign.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CampaignRow {
    pub controller: Controller,
    #[serde(flatten)]
    pub all: Subset,
    pub failed: usize,
    pub timed_out: usize,
    pub cancelled: usize,
    pub silent: Vec<Silent>,
    /// Timed out within 10 % of the start's distance from the goal.
    pub stuck: Vec<String>,
    pub reasons: Vec<Reason>,
    /// Trials with |verge offset| ≤ 0.05 rad.
    pub paper_verge: Subset,
    /// By start kind and whether both cameras see the gripper (3 or more
    /// LEDs) at t = 0.
    pub by_start: Vec<Group>,
    /// By whether both cameras would see the gripper at the goal.
    pub by_goal: Vec<Group>,
    /// By whether the gripper hides a target marker at t = 0.
    pub by_target: Vec<Group>,
    /// By whether the scene is physically possible: every trial's end,
    /// converged or not, on the scenes some controller could finish.
    pub by_possible: Vec<Group>,
}

/// Scenes one controller ended well on (converged, not a silent failure)
/// and another did not.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pair {
    pub better: Controller,
    pub worse: Controller,
    pub scenes: Vec<usize>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CampaignSummary {
    pub campaign_seed: Option<u64>,
    pub scenes: usize,
    pub starts: Vec<(StartKind, usize)>,
    pub target_hidden_at_start: usize,
    /// Scenes whose gripper at the goal fewer than 3 LEDs show to a camera.
    pub goal_unseen: usize,
    pub impossible: Vec<usize>,
    pub controllers: Vec<CampaignRow>,
    pub pairs: Vec<Pair>,
}

fn ended_well(r: &TaskResult) -> bool {
    r.state == TaskState::Converged && !silent_failure(r)
}

pub fn campaign_summary(outcomes: &[Outcome]) -> CampaignSummary {
    let mut controllers: Vec<Controller> = Vec::new();
    let mut scenes: Vec<&SceneInfo> = Vec::new();
    for o in outcomes {
        if !controllers.contains(&o.trial.controller) {
            controllers.push(o.trial.controller);
        }
        if let Some(s) = &o.trial.scene
            && !scenes.iter().any(|x| x.index == s.index)
        {
            scenes.push(s);
        }
    }
    let rows = controllers
        .iter()
        .map(|&c| {
            let of: Vec<&Outcome> = outcomes
                .iter()
                .filter(|o| o.trial.controller == c)
                .collect();
            let count = |s: TaskState| of.iter().filter(|o| o.result.state == s).count();
            let paper: Vec<&Outcome> = of
                .iter()
                .copied()
                .filter(|o| o.trial.scenario.camera_error.verge_offset_rad.abs() <= PAPER_VERGE_RAD)
                .collect();
            let starts: Vec<String> = StartKind::ALL
                .iter()
                .flat_map(|k| VIEWS.map(|v| format!("{}, gripper {v}", k.name())))
                .collect();
            CampaignRow {
                controller: c,
                all: subset(&of),
                failed: count(TaskState::Failed),
                timed_out: count(TaskState::TimedOut),
                cancelled: count(TaskState::Cancelled),
                silent: of
                    .iter()
                    .filter(|o| silent_failure(&o.result))
                    .map(|o| Silent {
                        trial: o.trial.name.clone(),
                        true_e_t_mm: o.result.true_e_t_mm,
                        true_e_theta_rad: o.result.true_e_theta_rad,
                        e_t_mm: o.result.e_t_mm,
                        e_theta_rad: o.result.e_theta_rad,
                        unmeasured_reason: o.result.unmeasured_reason.clone(),
                        k1: o.result.k1,
                        verge_offset_rad: o.trial.scenario.camera_error.verge_offset_rad,
                        baseline_scale: o.trial.scenario.camera_error.baseline_scale,
                        start: o.trial.scene.as_ref().map(|s| s.start),
                    })
                    .collect(),
                stuck: of
                    .iter()
                    .filter(|o| stuck(o))
                    .map(|o| o.trial.name.clone())
                    .collect(),
                reasons: reasons(&of),
                paper_verge: subset(&paper),
                by_start: groups(&of, &starts, start_group),
                by_goal: groups(&of, &VIEWS.map(String::from), |s| {
                    seen(s.leds_at_goal).into()
                }),
                by_target: groups(
                    &of,
                    &["in view".into(), "hidden by the gripper".into()],
                    target_group,
                ),
                by_possible: groups(&of, &["possible".into(), "impossible".into()], |s| match s
                    .impossible
                {
                    None => "possible".into(),
                    Some(_) => "impossible".into(),
                }),
            }
        })
        .collect();
    let result = |c: Controller, scene: usize| {
        outcomes
            .iter()
            .find(|o| {
                o.trial.controller == c && o.trial.scene.as_ref().is_some_and(|s| s.index == scene)
            })
            .map(|o| &o.result)
    };
    let mut pairs = Vec::new();
    for &better in &controllers {
        for &worse in &controllers {
            if better == worse {
                continue;
            }
            let scenes = scenes
                .iter()
                .map(|s| s.index)
                .filter(|&k| {
                    result(better, k).is_some_and(ended_well)
                        && result(worse, k).is_some_and(|r| !ended_well(r))
                })
                .collect();
            pairs.push(Pair {
                better,
                worse,
                scenes,
            });
        }
    }
    CampaignSummary {
        campaign_seed: scenes.first().map(|s| s.campaign_seed),
        scenes: scenes.len(),
        starts: StartKind::ALL
            .into_iter()
            .map(|k| (k, scenes.iter().filter(|s| s.start == k).count()))
            .collect(),
        target_hidden_at_start: scenes.iter().filter(|s| s.target_hidden_at_start).count(),
        goal_unseen: scenes
            .iter()
            .filter(|s| seen(s.leds_at_goal) != "seen")
            .count(),
        impossible: scenes
            .iter()
            .filter(|s| s.impossible.is_some())
            .map(|s| s.index)
            .collect(),
        controllers: rows,
        pairs,
    }
}

fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |v| format!("{v:.digits$}"))
}

/// A subset's cells of a Markdown row: controller, trials, converged,
/// silent failures, true e_T and e_θ median / p95.
fn subset_cells(controller: Controller, p: &Subset) -> String {
    format!(
        "{} | {} | {} | {} | {} | {}",
        controller.name(),
        p.trials,
        p.converged,
        p.silent_failures,
        spread_cell(&p.true_e_t_mm, 2, false),
        spread_cell(&p.true_e_theta_rad, 4, false),
    )
}

fn spread_cell(s: &Spread, digits: usize, with_max: bool) -> String {
    let mut c = format!("{} / {}", num(s.median, digits), num(s.p95, digits));
    if with_max {
        let _ = write!(c, " / {}", num(s.max, digits));
    }
    c
}

fn campaign_markdown(
    summary: &CampaignSummary,
    outcomes: &[Outcome],
    wall_s: f64,
    plot: &str,
) -> String {
    let mut md = String::new();
    let names: Vec<&str> = summary
        .controllers
        .iter()
        .map(|r| r.controller.name())
        .collect();
    let starts: Vec<String> = summary
        .starts
        .iter()
        .map(|(k, n)| format!("{n} {}", k.name()))
        .collect();
    let _ = writeln!(
        md,
        "# vservo experiment campaign\n\n{} scenes of campaign seed {}, each run by {}: {} trials in {wall_s:.1} s (wall). \
         Starts: {}; a target marker hidden by the gripper at t = 0 in {}; fewer than 3 of the gripper's LEDs in view of a camera at the goal in {}; impossible: {}.\n\n\
         Errors are the true ones (the simulator's ground truth) at the end of each task, e_T in mm and e_theta in rad. \
         A **silent failure** converged by its own criterion but is truly more than {SILENT_E_T_MM} mm or {SILENT_E_THETA_RAD} rad off.\n",
        summary.scenes,
        summary.campaign_seed.map_or("–".into(), |s| s.to_string()),
        names.join(" and "),
        outcomes.len(),
        starts.join(", "),
        summary.target_hidden_at_start,
        summary.goal_unseen,
        match summary.impossible.is_empty() {
            true => "none".to_string(),
            false => scene_list(&summary.impossible),
        },
    );
    let _ = writeln!(md, "## Silent failures\n");
    let _ = writeln!(md, "| controller | silent failures | converged | trials |");
    let _ = writeln!(md, "|---|---|---|---|");
    for r in &summary.controllers {
        let _ = writeln!(
            md,
            "| {} | **{}** | {} | {} |",
            r.controller.name(),
            r.silent.len(),
            r.all.converged,
            r.all.trials
        );
    }
    let _ = writeln!(md);
    for r in &summary.controllers {
        for s in &r.silent {
            let _ = writeln!(
                md,
                "- `{}`: true e_T {} mm, e_theta {} rad; measured {}; K1 {}; verge offset {:+.3} rad, baseline x{:.3}, start {}",
                s.trial,
                num(s.true_e_t_mm, 2),
                num(s.true_e_theta_rad, 4),
                match (s.e_t_mm, s.e_theta_rad) {
                    (Some(t), Some(r)) => format!("{t:.2} mm, {r:.4} rad"),
                    _ => format!(
                        "nothing ({})",
                        s.unmeasured_reason.as_deref().unwrap_or("no reason given")
                    ),
                },
                num(s.k1, 3),
                s.verge_offset_rad,
                s.baseline_scale,
                s.start.map_or("–", StartKind::name),
            );
        }
    }
    let _ = writeln!(md, "\n## Outcomes\n");
    let _ = writeln!(
        md,
        "| controller | trials | converged | failed | timed out | cancelled | stuck | true e_T median / p95 / max | true e_theta median / p95 / max | no truth |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|---|---|");
    for r in &summary.controllers {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.controller.name(),
            r.all.trials,
            r.all.converged,
            r.failed,
            r.timed_out,
            r.cancelled,
            r.stuck.len(),
            spread_cell(&r.all.true_e_t_mm, 2, true),
            spread_cell(&r.all.true_e_theta_rad, 4, true),
            r.all
                .true_e_t_mm
                .missing
                .max(r.all.true_e_theta_rad.missing),
        );
    }
    let _ = writeln!(
        md,
        "\nStuck: timed out with the true e_T within {:.0} % of the start's distance from the goal (the arm never got anywhere).",
        STUCK_FRACTION * 100.0
    );
    for r in summary.controllers.iter().filter(|r| !r.stuck.is_empty()) {
        let _ = writeln!(md, "{}: {}.", r.controller.name(), r.stuck.join(", "));
    }
    let _ = writeln!(
        md,
        "\n## Within the paper's verge range (|verge offset| ≤ {PAPER_VERGE_RAD} rad)\n"
    );
    let _ = writeln!(
        md,
        "| controller | trials | converged | silent | true e_T median / p95 | true e_theta median / p95 |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|");
    for r in &summary.controllers {
        let _ = writeln!(md, "| {} |", subset_cells(r.controller, &r.paper_verge));
    }
    let by = |md: &mut String, title: &str, what: &str, rows: &dyn Fn(&CampaignRow) -> &[Group]| {
        let _ = writeln!(md, "\n## {title}\n");
        let _ = writeln!(
            md,
            "| {what} | controller | trials | converged | silent | true e_T median / p95 | true e_theta median / p95 |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|---|");
        let mut names: Vec<&str> = Vec::new();
        for g in summary.controllers.iter().flat_map(rows) {
            if !names.contains(&g.group.as_str()) {
                names.push(&g.group);
            }
        }
        for name in names {
            for r in &summary.controllers {
                if let Some(g) = rows(r).iter().find(|g| g.group == name) {
                    let _ = writeln!(md, "| {name} | {} |", subset_cells(r.controller, &g.subset));
                }
            }
        }
    };
    by(
        &mut md,
        "By start",
        "start (kind, gripper at t = 0)",
        &|r| &r.by_start,
    );
    by(
        &mut md,
        "By what the cameras would see at the goal",
        "gripper at the goal (both cameras ≥ 3 LEDs)",
        &|r| &r.by_goal,
    );
    by(
        &mut md,
        "By the target at t = 0",
        "target markers at t = 0",
        &|r| &r.by_target,
    );
    by(
        &mut md,
        "By whether the scene is possible (every trial's end, converged or not)",
        "scene",
        &|r| &r.by_possible,
    );
    let _ = writeln!(md, "\n## Why trials failed or timed out\n");
    if summary.controllers.iter().all(|r| r.reasons.is_empty()) {
        let _ = writeln!(md, "None did.");
    } else {
        let _ = writeln!(
            md,
            "| controller | state | reason | trials | e.g. | first reason in full |"
        );
        let _ = writeln!(md, "|---|---|---|---|---|---|");
        for r in &summary.controllers {
            for reason in &r.reasons {
                let _ = writeln!(
                    md,
                    "| {} | {} | {} | {} | {} | {} |",
                    r.controller.name(),
                    state_name(reason.state),
                    reason.group.replace('|', "\\|"),
                    reason.count,
                    reason.trials.join(", "),
                    reason.example.as_deref().unwrap_or("–").replace('|', "\\|"),
                );
            }
        }
    }
    if !summary.pairs.is_empty() {
        let _ = writeln!(
            md,
            "\n## Same scene, different ending\n\nScenes where one controller ended well (converged, not a silent failure) and the other did not.\n"
        );
        for p in &summary.pairs {
            let _ = writeln!(
                md,
                "- {} but not {}: {}",
                p.better.name(),
                p.worse.name(),
                match p.scenes.is_empty() {
                    true => "none".to_string(),
                    false => format!("{} ({})", p.scenes.len(), scene_list(&p.scenes)),
                }
            );
        }
    }
    let _ = writeln!(md, "\n![{plot}]({plot})");
    md
}

fn scene_list(scenes: &[usize]) -> String {
    let names: Vec<String> = scenes.iter().map(|k| format!("s{k:04}")).collect();
    names.join(", ")
}

/// Where a CDF's x axis ends; values beyond are drawn at the edge.
const CDF_E_T_MM: (f64, f64) = (0.1, 1000.0);
const CDF_E_THETA_RAD: (f64, f64) = (1e-4, 3.2);

/// The campaign's figure: each controller's empirical CDF of the true e_T
/// and, below, of the true e_theta, over all its trials (a trial without
/// ground truth never reaches the curve, so it tops out below 1).
fn plot_campaign(summary: &CampaignSummary, outcomes: &[Outcome], out: &Path) -> Result<String> {
    let name = "campaign.svg".to_string();
    let path = out.join(&name);
    let root = SVGBackend::new(&path, (900, 760)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let panels = root.split_evenly((2, 1));
    let of = |c: Controller, f: &dyn Fn(&TaskResult) -> Option<f64>| -> Vec<Option<f64>> {
        outcomes
            .iter()
            .filter(|o| o.trial.controller == c)
            .map(|o| f(&o.result))
            .collect()
    };
    let controllers: Vec<Controller> = summary.controllers.iter().map(|r| r.controller).collect();
    cdf_panel(
        &panels[0],
        "true e_T at the end, CDF over trials",
        "true e_T (mm, log scale)",
        CDF_E_T_MM,
        (SILENT_E_T_MM, "mm"),
        &controllers
            .iter()
            .map(|&c| (c, of(c, &|r| r.true_e_t_mm)))
            .collect::<Vec<_>>(),
    )?;
    cdf_panel(
        &panels[1],
        "true e_theta at the end, CDF over trials",
        "true e_theta (rad, log scale)",
        CDF_E_THETA_RAD,
        (SILENT_E_THETA_RAD, "rad"),
        &controllers
            .iter()
            .map(|&c| (c, of(c, &|r| r.true_e_theta_rad)))
            .collect::<Vec<_>>(),
    )?;
    root.present().map_err(plot_err)?;
    Ok(name)
}

/// The step points of an empirical CDF over all `values` (missing ones
/// count in the total, never reached), clamped into `range`.
fn cdf(values: &[Option<f64>], (lo, hi): (f64, f64)) -> Vec<(f64, f64)> {
    let n = values.len().max(1) as f64;
    let mut v: Vec<f64> = values.iter().flatten().map(|x| x.clamp(lo, hi)).collect();
    v.sort_by(f64::total_cmp);
    let mut points = vec![(lo, 0.0)];
    for (k, x) in v.iter().enumerate() {
        points.push((*x, k as f64 / n));
        points.push((*x, (k + 1) as f64 / n));
    }
    if let Some(&(_, y)) = points.last() {
        points.push((hi, y));
    }
    points
}

fn cdf_panel(
    area: &DrawingArea<SVGBackend, plotters::coord::Shift>,
    title: &str,
    x_desc: &str,
    range: (f64, f64),
    (threshold, unit): (f64, &str),
    series: &[(Controller, Vec<Option<f64>>)],
) -> Result<()> {
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 16))
        .margin(10)
        .margin_right(30)
        .x_label_area_size(40)
        .y_label_area_size(48)
        .build_cartesian_2d((range.0..range.1).log_scale(), 0.0..1.02)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("fraction of trials")
        .x_label_formatter(&|x| format!("{x}"))
        .draw()
        .map_err(plot_err)?;
    let grey = RGBColor(90, 90, 90);
    chart
        .draw_series(DashedLineSeries::new(
            [(threshold, 0.0), (threshold, 1.02)],
            6,
            4,
            grey.stroke_width(1),
        ))
        .map_err(plot_err)?
        .label(format!("silent-failure threshold {threshold} {unit}"))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], grey));
    for (c, values) in series {
        let colour = colour(*c);
        let n = values.len();
        let missing = values.iter().filter(|v| v.is_none()).count();
        let label = match missing {
            0 => format!("{} ({n} trials)", c.name()),
            m => format!("{} ({n} trials, {m} without truth)", c.name()),
        };
        chart
            .draw_series(LineSeries::new(cdf(values, range), colour.stroke_width(2)))
            .map_err(plot_err)?
            .label(label)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::Trial;
    use vservo_schemas::Preset;

    fn scene(index: usize, start: StartKind, verge: f64, goal_seen: bool) -> (Scenario, SceneInfo) {
        let mut s = Preset::Table1.scenario();
        s.camera_error.verge_offset_rad = verge;
        s.initial_error.translation_m = [0.1, 0.0, 0.0];
        let info = SceneInfo {
            campaign_seed: 1,
            index,
            task_seed: 10 + index as u64,
            start,
            target_redraws: 0,
            redraws: 0,
            leds_at_start: [6, 6],
            leds_at_goal: if goal_seen { [6, 6] } else { [0, 2] },
            target_hidden_at_start: index == 3,
            ab_yaw_rad: 0.0,
            verge_error_rad: verge.abs(),
            impossible: None,
        };
        (s, info)
    }

    use vservo_schemas::Scenario;

    fn outcome(
        (scenario, info): &(Scenario, SceneInfo),
        controller: Controller,
        state: TaskState,
        true_e: Option<(f64, f64)>,
        error: Option<&str>,
    ) -> Outcome {
        Outcome {
            trial: Trial {
                name: format!("s{:04}-{}", info.index, controller.name()),
                controller,
                seed: info.task_seed,
                x: None,
                scenario: scenario.clone(),
                scene: Some(info.clone()),
            },
            result: TaskResult {
                id: "t".into(),
                controller,
                seed: info.task_seed,
                state,
                sim_time_s: 10.0,
                frames: 250,
                e_t_mm: Some(0.5),
                e_theta_rad: Some(0.001),
                true_e_t_mm: true_e.map(|e| e.0),
                true_e_theta_rad: true_e.map(|e| e.1),
                k1: Some(1.0),
                recording: None,
                error: error.map(String::from),
                measured_by: None,
                unmeasured_reason: None,
            },
            worker: "w".into(),
            attempts: 1,
            recording: None,
            wall_s: 1.0,
            series: Vec::new(),
        }
    }

    #[test]
    fn spreads_interpolate_between_order_statistics_and_count_the_missing() {
        let s = spread((1..=20).rev().map(|x| Some(x as f64)).chain([None, None]));
        assert_eq!((s.n, s.missing), (20, 2));
        assert_eq!(s.median, Some(10.5));
        assert!((s.p95.unwrap() - 19.05).abs() < 1e-12, "{s:?}");
        assert_eq!(s.max, Some(20.0));
        let one = spread([Some(3.0)].into_iter());
        assert_eq!(
            (one.median, one.p95, one.max),
            (Some(3.0), Some(3.0), Some(3.0))
        );
        let none = spread([None].into_iter());
        assert_eq!(
            (none.n, none.missing, none.median, none.max),
            (0, 1, None, None)
        );
    }

    #[test]
    fn a_converged_trial_truly_off_is_a_silent_failure() {
        let sc = scene(0, StartKind::InView, 0.0, true);
        let c = Controller::Hybrid;
        let silent = |state, e| silent_failure(&outcome(&sc, c, state, e, None).result);
        assert!(!silent(TaskState::Converged, Some((4.9, 0.049))));
        assert!(silent(TaskState::Converged, Some((5.1, 0.001))));
        assert!(silent(TaskState::Converged, Some((0.1, 0.051))));
        // Not converged is a failure, but not a silent one; no truth, no verdict.
        assert!(!silent(TaskState::TimedOut, Some((50.0, 0.5))));
        assert!(!silent(TaskState::Converged, None));
    }

    #[test]
    fn reasons_group_by_their_words_with_the_numbers_blanked() {
        assert_eq!(
            reason_group(Some(
                "lost the gripper: no LED or kinematic measurement for 50 frames"
            )),
            "lost the gripper"
        );
        assert_eq!(
            reason_group(Some("stalled at frame 12 for 5s: no estimate")),
            "stalled at frame # for #s"
        );
        assert_eq!(
            reason_group(Some("timed out after 30.00 s without a target to servo to")),
            reason_group(Some("timed out after 29.96 s without a target to servo to")),
        );
        assert_ne!(
            reason_group(Some("timed out after 30.00 s without a target to servo to")),
            reason_group(Some(
                "timed out after 30.00 s with the controller's error still 435.1 mm and 0.001 rad"
            )),
        );
        assert_eq!(reason_group(Some("fusion: singular matrix")), "fusion");
        assert_eq!(reason_group(Some("K1 is 0.5.")), "K# is #.");
        assert_eq!(reason_group(None), "(no reason given)");
    }

    #[test]
    fn the_summary_counts_outcomes_silent_failures_stuck_trials_and_pairs() {
        let (v, h) = (Controller::HybridVerge, Controller::Hybrid);
        let mut s: Vec<_> = (0..5)
            .map(|k| {
                scene(
                    k,
                    StartKind::ALL[k % 3],
                    [0.01, 0.06, -0.02, 0.0, 0.07][k],
                    k != 4,
                )
            })
            .collect();
        s[2].1.impossible = Some("both cameras fully occluded from 0.10 s to the end".into());
        let outcomes = [
            outcome(&s[0], v, TaskState::Converged, Some((1.0, 0.002)), None),
            outcome(&s[0], h, TaskState::Converged, Some((7.0, 0.002)), None),
            outcome(&s[1], v, TaskState::Converged, Some((2.0, 0.004)), None),
            outcome(
                &s[1],
                h,
                TaskState::Failed,
                Some((80.0, 0.2)),
                Some("lost the gripper: no LED for 50 frames (since t = 3.12 s)"),
            ),
            outcome(
                &s[2],
                v,
                TaskState::Failed,
                None,
                Some("lost the gripper: no LED for 50 frames (since t = 9.00 s)"),
            ),
            outcome(
                &s[2],
                h,
                TaskState::Failed,
                Some((3.0, 0.01)),
                Some("vision: no target"),
            ),
            // 100 mm from the goal at the start: 95 mm is stuck, 80 mm is not.
            outcome(&s[3], v, TaskState::TimedOut, Some((95.0, 0.2)), None),
            outcome(&s[3], h, TaskState::TimedOut, Some((80.0, 0.2)), None),
            outcome(&s[4], v, TaskState::Converged, Some((0.5, 0.09)), None),
            outcome(
                &s[4],
                h,
                TaskState::Cancelled,
                Some((60.0, 0.1)),
                Some("cancelled"),
            ),
        ];
        let sum = campaign_summary(&outcomes);
        assert_eq!(
            (sum.scenes, sum.campaign_seed, sum.goal_unseen),
            (5, Some(1), 1)
        );
        let [rv, rh] = [&sum.controllers[0], &sum.controllers[1]];
        assert_eq!((rv.controller, rh.controller), (v, h));
        assert_eq!(
            (rv.all.converged, rv.failed, rv.timed_out, rv.cancelled),
            (3, 1, 1, 0)
        );
        assert_eq!(
            (rh.all.converged, rh.failed, rh.timed_out, rh.cancelled),
            (1, 2, 1, 1)
        );
        let silent = |r: &CampaignRow| r.silent.iter().map(|s| s.trial.clone()).collect::<Vec<_>>();
        assert_eq!(silent(rv), ["s0004-hybrid-verge"]);
        assert_eq!(silent(rh), ["s0000-hybrid"]);
        assert_eq!(rv.stuck, ["s0003-hybrid-verge"]);
        assert!(rh.stuck.is_empty());
        assert_eq!((rv.all.true_e_t_mm.n, rv.all.true_e_t_mm.missing), (4, 1));
        assert_eq!(rv.all.true_e_t_mm.median, Some(1.5));
        assert_eq!(rv.all.true_e_t_mm.max, Some(95.0));
        // Failures and time-outs by reason; the cancelled trial is not one.
        let reasons = |r: &CampaignRow| {
            r.reasons
                .iter()
                .map(|x| {
                    (
                        state_name(x.state),
                        x.group.clone(),
                        x.count,
                        x.trials.clone(),
                    )
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(
            reasons(rh),
            [
                (
                    "failed".into(),
                    "lost the gripper".into(),
                    1,
                    vec!["s0001-hybrid".to_string()]
                ),
                (
                    "failed".into(),
                    "vision".into(),
                    1,
                    vec!["s0002-hybrid".to_string()]
                ),
                (
                    "timed_out".into(),
                    "(no reason given)".into(),
                    1,
                    vec!["s0003-hybrid".to_string()]
                ),
            ]
        );
        // |verge| <= 0.05: scenes 0, 2 and 3.
        assert_eq!(rv.paper_verge.trials, 3);
        assert_eq!(rv.paper_verge.true_e_t_mm.median, Some(48.0));
        let groups = |g: &[Group]| {
            g.iter()
                .map(|g| (g.group.clone(), g.subset.trials, g.subset.silent_failures))
                .collect::<Vec<_>>()
        };
        assert_eq!(
            groups(&rv.by_start),
            [
                ("in_view, gripper seen".into(), 2, 0),
                ("out_of_view, gripper seen".into(), 2, 1),
                ("above_target, gripper seen".into(), 1, 0)
            ]
        );
        assert_eq!(
            groups(&rv.by_goal),
            [("seen".into(), 4, 0), ("not seen".into(), 1, 1)]
        );
        assert_eq!(
            groups(&rv.by_target),
            [
                ("in view".into(), 4, 1),
                ("hidden by the gripper".into(), 1, 0)
            ]
        );
        // Scene 2 impossible: hybrid-verge's trial there has no truth.
        assert_eq!(
            groups(&rv.by_possible),
            [("possible".into(), 4, 1), ("impossible".into(), 1, 0)]
        );
        assert_eq!(rv.by_possible[0].subset.true_e_t_mm.median, Some(1.5));
        // Ended well (converged within the thresholds) for one, not the other.
        let pair = |a, b| {
            sum.pairs
                .iter()
                .find(|p| p.better == a && p.worse == b)
                .unwrap()
                .scenes
                .clone()
        };
        assert_eq!(pair(v, h), [0, 1]);
        assert!(pair(h, v).is_empty());
        let md = campaign_markdown(&sum, &outcomes, 1.0, "campaign.svg");
        assert!(md.contains("| hybrid-verge | **1** | 3 | 5 |"), "{md}");
        assert!(
            md.contains("`s0000-hybrid`: true e_T 7.00 mm, e_theta 0.0020 rad; measured 0.50 mm, 0.0010 rad;"),
            "{md}"
        );
    }

    #[test]
    fn a_cdf_steps_through_every_value_and_tops_out_below_one_with_missing_ones() {
        let points = cdf(&[Some(2.0), None, Some(0.01), Some(5000.0)], (0.1, 1000.0));
        assert_eq!(
            points,
            [
                (0.1, 0.0),
                (0.1, 0.0),
                (0.1, 0.25),
                (2.0, 0.25),
                (2.0, 0.5),
                (1000.0, 0.5),
                (1000.0, 0.75),
                (1000.0, 0.75)
            ]
        );
    }
}
