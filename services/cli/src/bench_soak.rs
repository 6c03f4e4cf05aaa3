//! `vservo bench soak`: many short tasks through the HTTP API of a real
//! `vservo up` process, with its resident memory and open file descriptors
//! sampled as they go. A leak shows as a line that keeps rising.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde_json::{Value, json};

/// A `vservo up` of the soak's own; killed with its folder when dropped.
struct Up {
    child: Child,
    dir: std::path::PathBuf,
    url: String,
}

impl Drop for Up {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn start(concurrency: usize, retain: usize) -> Result<Up> {
    let dir = std::env::temp_dir().join(format!("vservo-soak-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let (child, url) = spawn_up(
        &dir,
        &[
            "--http".into(),
            "127.0.0.1:0".into(),
            "--listen".into(),
            format!("tcp/127.0.0.1:{port}"),
            "--max-running".into(),
            concurrency.to_string(),
            "--queue".into(),
            (2 * concurrency).to_string(),
            "--retain-tasks".into(),
            retain.to_string(),
        ],
    )?;
    let up = Up {
        child,
        dir,
        url: url.unwrap_or_default(),
    };
    anyhow::ensure!(
        !up.url.is_empty(),
        "vservo up did not say where its HTTP API is"
    );
    Ok(up)
}

/// Starts `vservo up ARGS` of this executable in `dir`, quiet but for its
/// errors, and returns once it runs, with its HTTP API's URL if it said one.
pub(crate) fn spawn_up(dir: &std::path::Path, args: &[String]) -> Result<(Child, Option<String>)> {
    let mut child = Command::new(std::env::current_exe()?)
        .current_dir(dir)
        .arg("up")
        .args(args)
        .env("VSERVO_LOG", "error")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting vservo up")?;
    let stderr = child.stderr.take().context("vservo up's stderr")?;
    let mut lines = BufReader::new(stderr).lines();
    let (mut url, mut running) = (None, false);
    for line in lines.by_ref() {
        let line = line?;
        if let Some(rest) = line.strip_prefix("vservo up: HTTP API on ") {
            url = Some(rest.trim().to_string());
        }
        if line.starts_with("vservo up: running") {
            running = true;
            break;
        }
    }
    // Keep draining its stderr so that it never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    if !running {
        let _ = child.kill();
        let _ = child.wait();
        anyhow::bail!("vservo up stopped before it ran");
    }
    Ok((child, url))
}

/// The process's resident memory (KiB) and open file descriptors.
fn usage(pid: u32) -> Result<(u64, usize)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .context("reading /proc (the soak measures on Linux)")?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .context("VmRSS in /proc/<pid>/status")?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd"))?.count();
    Ok((rss, fds))
}

pub fn run(tasks: usize, concurrency: usize, sim_s: f64, json_out: bool) -> Result<()> {
    anyhow::ensure!(tasks >= 10, "--tasks must be at least 10");
    anyhow::ensure!((1..=16).contains(&concurrency), "--concurrency is 1 to 16");
    let up = start(concurrency, 50)?;
    let pid = up.child.id();
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into();
    let body = json!({"seed": 1, "scenario": {"max_time_s": sim_s}});
    let bar = indicatif::ProgressBar::new(tasks as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "soak [{bar:40}] {pos}/{len} tasks, {per_sec}, eta {eta} {msg}",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    let every = (tasks / 20).max(1);
    let mut samples = vec![json!({"tasks": 0, "rss_kib": usage(pid)?.0, "fds": usage(pid)?.1})];
    let (mut started, mut done) = (0usize, 0usize);
    let mut running: Vec<String> = Vec::new();
    let mut states = std::collections::BTreeMap::<String, usize>::new();
    let t0 = Instant::now();
    while done < tasks {
        while running.len() < concurrency && started < tasks {
            let mut r = agent
                .post(&format!("{}/tasks", up.url))
                .send_json(&body)
                .context("POST /tasks")?;
            let v: Value = r.body_mut().read_json()?;
            anyhow::ensure!(r.status().as_u16() == 201, "POST /tasks answered {v}");
            running.push(v["id"].as_str().context("a task id")?.to_string());
            started += 1;
        }
        std::thread::sleep(Duration::from_millis(20));
        let mut still = Vec::new();
        for id in running.drain(..) {
            let v: Value = agent
                .get(&format!("{}/tasks/{id}", up.url))
                .call()?
                .body_mut()
                .read_json()?;
            let state = v["state"].as_str().unwrap_or("?").to_string();
            if matches!(state.as_str(), "queued" | "running") {
                still.push(id);
                continue;
            }
            *states.entry(state).or_default() += 1;
            done += 1;
            bar.inc(1);
            if done.is_multiple_of(every) {
                let (rss, fds) = usage(pid)?;
                bar.set_message(format!("{} MiB, {fds} fds", rss >> 10));
                samples.push(json!({"tasks": done, "rss_kib": rss, "fds": fds}));
            }
        }
        running = still;
    }
    bar.finish_and_clear();
    let seconds = t0.elapsed().as_secs_f64();
    // Flat: the second half's growth against the first half's level.
    let rss: Vec<f64> = samples
        .iter()
        .map(|s| s["rss_kib"].as_f64().unwrap_or(0.0))
        .collect();
    let fds: Vec<f64> = samples
        .iter()
        .map(|s| s["fds"].as_f64().unwrap_or(0.0))
        .collect();
    let half = rss.len() / 2;
    let growth = |v: &[f64]| v.last().copied().unwrap_or(0.0) - v[half];
    let doc = json!({
        "tasks": tasks,
        "concurrency": concurrency,
        "sim_s_per_task": sim_s,
        "seconds": seconds,
        "tasks_per_s": tasks as f64 / seconds,
        "states": states,
        "rss_mib": {
            "start": rss[0] / 1024.0, "half": rss[half] / 1024.0,
            "end": rss.last().copied().unwrap_or(0.0) / 1024.0,
            "max": rss.iter().copied().fold(0.0, f64::max) / 1024.0,
            "second_half_growth": growth(&rss) / 1024.0,
        },
        "fds": {
            "start": fds[0], "half": fds[half], "end": fds.last(),
            "max": fds.iter().copied().fold(0.0, f64::max),
            "second_half_growth": growth(&fds),
        },
        "samples": samples,
    });
    if json_out {
        println!("{doc}");
    } else {
        eprintln!(
            "{tasks} tasks in {seconds:.0} s ({:.1}/s), {states:?}; RSS {:.0} → {:.0} → {:.0} MiB (max {:.0}); fds {} → {} → {}",
            tasks as f64 / seconds,
            doc["rss_mib"]["start"].as_f64().unwrap_or(0.0),
            doc["rss_mib"]["half"].as_f64().unwrap_or(0.0),
            doc["rss_mib"]["end"].as_f64().unwrap_or(0.0),
            doc["rss_mib"]["max"].as_f64().unwrap_or(0.0),
            doc["fds"]["start"],
            doc["fds"]["half"],
            doc["fds"]["end"],
        );
    }
    Ok(())
}

/// `vservo bench soak`'s arguments.
#[derive(clap::Args)]
pub(crate) struct SoakArgs {
    #[arg(long, default_value_t = 2000)]
    pub(crate) tasks: usize,
    /// Tasks at once (the server's --max-running).
    #[arg(long, default_value_t = 2)]
    pub(crate) concurrency: usize,
    /// Simulated seconds per task (its scenario's max_time_s).
    #[arg(long, default_value_t = 0.4)]
    pub(crate) sim_s: f64,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: SoakArgs) -> Result<()> {
    run(a.tasks, a.concurrency, a.sim_s, a.json)
}
