//! `vservo analyze`: a recording's e_T and e_θ recomputed from its messages
//! alone by the supervisor's own code, its time series as CSV and plots.

use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;
use serde_json::{Value, json};
use vservo_schemas::messages::{Status, TaskState};

pub fn run(file: &Path, json_out: bool, csv: Option<&Path>, plot: Option<&Path>) -> Result<()> {
    let mut read = vservo_recorder::open(file)?;
    let spec = read.spec.clone();
    let mut messages = 0usize;
    let statuses = vservo_supervisor::statuses_of(&spec, read.by_ref().inspect(|_| messages += 1))
        .context("the recording's task cannot be recomputed")?;
    let truncated = read.truncated().map(String::from);
    if let Some(w) = &truncated {
        eprintln!("vservo analyze: warning: {}: {w}", file.display());
    }
    let result = read.result();
    let last = statuses.last();
    let n = statuses.len().max(1) as f64;
    let share = |f: &dyn Fn(&Status) -> bool| statuses.iter().filter(|s| f(s)).count() as f64 / n;
    let recomputed = json!({
        "e_t_mm": last.and_then(|s| s.e_t_mm),
        "e_theta_rad": last.and_then(|s| s.e_theta_rad),
        "true_e_t_mm": last.and_then(|s| s.true_e_t_mm),
        "true_e_theta_rad": last.and_then(|s| s.true_e_theta_rad),
    });
    let live = result.map(|r| {
        json!({
            "state": r.state, "e_t_mm": r.e_t_mm, "e_theta_rad": r.e_theta_rad,
            "true_e_t_mm": r.true_e_t_mm, "true_e_theta_rad": r.true_e_theta_rad,
        })
    });
    let matches_live = live.as_ref().map(|l| {
        ["e_t_mm", "e_theta_rad", "true_e_t_mm", "true_e_theta_rad"]
            .iter()
            .all(|k| l[k] == recomputed[k])
    });
    let converged_at = last
        .filter(|s| s.state == TaskState::Converged)
        .map(|s| s.t);
    let mut task = json!({
        "id": spec.id,
        "controller": spec.controller,
        "seed": spec.seed,
        "state": result.map(|r| r.state),
        "frames": statuses.len(),
        "sim_time_s": last.map(|s| s.t),
        "convergence_time_s": converged_at,
        "k1": last.and_then(|s| s.k1),
        "visibility": {
            "left_ge3": share(&|s| s.visible[0] >= 3),
            "right_ge3": share(&|s| s.visible[1] >= 3),
            "both_ge3": share(&|s| s.visible[0] >= 3 && s.visible[1] >= 3),
            "none": share(&|s| s.visible == [0, 0]),
        },
        "live": live,
        "matches_live": matches_live,
        "messages": messages,
        "warning": truncated,
    });
    for (k, v) in recomputed.as_object().expect("object") {
        task[k] = v.clone();
    }
    if let Some(dir) = csv {
        write_csv(dir, &spec.id, &statuses)?;
    }
    if let Some(dir) = plot {
        write_plots(dir, &spec.id, &statuses)?;
    }
    if json_out {
        println!("{}", json!({ "tasks": [task] }));
    } else {
        print_summary(&task);
    }
    Ok(())
}

fn print_summary(t: &Value) {
    let f = |v: &Value, d: usize| v.as_f64().map_or("-".into(), |x| format!("{x:.d$}"));
    eprintln!(
        "{} ({} seed {}): {} frames; e_T {} mm, e_theta {} rad (true {} mm, {} rad); K1 {}; converged at {} s; both cameras >= 3 LEDs in {:.0}% of frames{}",
        t["id"].as_str().unwrap_or("?"),
        t["controller"].as_str().unwrap_or("?"),
        t["seed"],
        t["frames"],
        f(&t["e_t_mm"], 2),
        f(&t["e_theta_rad"], 4),
        f(&t["true_e_t_mm"], 2),
        f(&t["true_e_theta_rad"], 4),
        f(&t["k1"], 4),
        f(&t["convergence_time_s"], 2),
        t["visibility"]["both_ge3"].as_f64().unwrap_or(0.0) * 100.0,
        match t["matches_live"].as_bool() {
            Some(true) => "; equal to the live result",
            Some(false) => "; DIFFERS from the live result",
            None => "; no live result recorded",
        }
    );
}

fn write_csv(dir: &Path, id: &str, statuses: &[Status]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(format!("{id}.csv"));
    let o = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
    let mut text = String::from(
        "frame,t_s,e_t_mm,e_theta_rad,true_e_t_mm,true_e_theta_rad,k1,visible_left,visible_right,gating,state\n",
    );
    for s in statuses {
        text += &format!(
            "{},{},{},{},{},{},{},{},{},{},{}\n",
            s.frame,
            s.t,
            o(s.e_t_mm),
            o(s.e_theta_rad),
            o(s.true_e_t_mm),
            o(s.true_e_theta_rad),
            o(s.k1),
            s.visible[0],
            s.visible[1],
            s.gating,
            serde_json::to_value(s.state)?.as_str().unwrap_or("")
        );
    }
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
}

/// Four stacked panels in the style of the paper's Fig. 8: e_T, e_θ, K1 and
/// the LEDs each camera saw, over sim time.
fn write_plots(dir: &Path, id: &str, statuses: &[Status]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(format!("{id}.svg"));
    let root = SVGBackend::new(&path, (900, 1000)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let panels = root.split_evenly((4, 1));
    let t_max = statuses.last().map_or(1.0, |s| s.t).max(0.04);
    type Series<'a> = Vec<(&'a str, RGBColor, Vec<(f64, f64)>)>;
    let pick = |f: &dyn Fn(&Status) -> Option<f64>| -> Vec<(f64, f64)> {
        statuses.iter().filter_map(|s| Some((s.t, f(s)?))).collect()
    };
    let panels_data: [(&str, Series); 4] = [
        (
            "e_T (mm)",
            vec![
                ("measured", BLUE, pick(&|s| s.e_t_mm)),
                ("true", RED, pick(&|s| s.true_e_t_mm)),
            ],
        ),
        (
            "e_theta (rad)",
            vec![
                ("measured", BLUE, pick(&|s| s.e_theta_rad)),
                ("true", RED, pick(&|s| s.true_e_theta_rad)),
            ],
        ),
        ("K1", vec![("K1", BLACK, pick(&|s| s.k1))]),
        (
            "LEDs seen",
            vec![
                ("left", GREEN, pick(&|s| Some(s.visible[0] as f64))),
                ("right", MAGENTA, pick(&|s| Some(s.visible[1] as f64))),
            ],
        ),
    ];
    for (area, (title, series)) in panels.iter().zip(panels_data) {
        let (lo, hi) = series
            .iter()
            .flat_map(|(_, _, p)| p.iter().map(|(_, y)| *y))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
                (a.min(y), b.max(y))
            });
        let (lo, hi) = if lo.is_finite() {
            (lo.min(0.0), hi.max(lo + 1e-6) * 1.05)
        } else {
            (0.0, 1.0)
        };
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{title} — {id}"), ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..t_max, lo..hi)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc("sim time (s)")
            .draw()
            .map_err(plot_err)?;
        for (name, colour, points) in series {
            chart
                .draw_series(LineSeries::new(points, colour.stroke_width(2)))
                .map_err(plot_err)?
                .label(name)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

fn plot_err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing the plot: {e}")
}

/// `vservo analyze`'s arguments.
#[derive(clap::Args)]
pub(crate) struct AnalyzeArgs {
    /// A recording (.mcap) written by vservo.
    pub(crate) file: std::path::PathBuf,
    #[arg(long)]
    pub(crate) json: bool,
    /// Write the per-frame time series as <DIR>/<task>.csv.
    #[arg(long)]
    pub(crate) csv: Option<std::path::PathBuf>,
    /// Plot e_T, e_theta, K1 and the LEDs seen as <DIR>/<task>.svg.
    #[arg(long)]
    pub(crate) plot: Option<std::path::PathBuf>,
}

pub(crate) fn command(a: AnalyzeArgs) -> anyhow::Result<()> {
    run(&a.file, a.json, a.csv.as_deref(), a.plot.as_deref())
}
