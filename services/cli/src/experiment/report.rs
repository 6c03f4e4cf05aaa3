//! What an experiment leaves in --out: `results.json` (every trial, and the
//! summary), `results.md` (the table), `series/<trial>.csv` (each control
//! cycle) and SVG plots after the paper's figures.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use plotters::prelude::*;
use serde::Serialize;
use vservo_schemas::messages::{Controller, TaskResult, TaskState};

use super::{Experiment, Outcome};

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
    summary: &'a [Row],
    trials: &'a [Outcome],
}

pub fn write(experiment: Experiment, outcomes: &[Outcome], wall_s: f64, out: &Path) -> Result<()> {
    let summary = rows(outcomes);
    let mut workers: Vec<&str> = outcomes.iter().map(|o| o.worker.as_str()).collect();
    workers.sort();
    workers.dedup();
    let doc = Document {
        experiment,
        wall_s,
        workers,
        summary: &summary,
        trials: outcomes,
    };
    let json = out.join("results.json");
    std::fs::write(&json, serde_json::to_string_pretty(&doc)? + "\n")
        .with_context(|| format!("writing {}", json.display()))?;
    write_series(out, outcomes)?;
    let plots = plot(experiment, outcomes, &summary, out)?;
    let md = markdown(experiment, &summary, outcomes, wall_s, &plots);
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
