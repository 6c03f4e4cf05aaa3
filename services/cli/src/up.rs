//! `vservo up`: a long-running stack, or a part of one, with the HTTP API.

use std::path::PathBuf;

use anyhow::{Context, Result};
use vservo_schemas::messages::Service;

use crate::stack;

/// The HTTP API's settings (when `api` is among the services).
#[derive(clap::Args, Debug)]
pub(crate) struct HttpArgs {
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

pub(crate) fn run(a: UpArgs) -> Result<()> {
    let UpArgs {
        http,
        services,
        recordings,
        worker,
        foxglove,
        ros2,
        ros_domain,
        robot,
        robot_namespace,
        mut zenoh,
    } = a;
    let (recordings, foxglove) = (recordings.as_path(), foxglove.as_deref());
    let ros2 = ros2.then_some(ros_domain);
    let robot = match robot {
        Backend::Sim => None,
        Backend::Ros2 => Some(vservo_robot::Robot {
            domain: ros_domain,
            topics: vservo_schemas::ros2::robot::RobotTopics::new(&robot_namespace)
                .map_err(|e| anyhow::anyhow!("--robot-namespace: {e}"))?,
        }),
    };
    anyhow::ensure!(
        zenoh.acl.is_none() || (robot.is_none() && ros2.is_none()),
        "--acl holds vservo's keys alone, and refuses the ROS 2 keys that --ros2 and --robot ros2 \
         take: run those on a stack without --acl, on a network of their own"
    );
    let names = stack::distinct(&services);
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
        let recorders = vservo_recorder::Recorders::default();
        let mut running = stack::spawn(
            &session,
            &names,
            recordings,
            &placement,
            &vservo_bus::Placement::Shared,
            &recorders,
            robot.as_ref(),
        );
        if let Some(addr) = foxglove {
            let port = vservo_recorder::live::serve(session.clone(), addr).await?;
            let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
            eprintln!("vservo up: Foxglove live view on ws://{host}:{port}");
        }
        if let Some(domain) = ros2 {
            vservo_recorder::ros2_live::serve(session.clone(), domain).await?;
            eprintln!(
                "vservo up: ROS 2 topics (rmw_zenoh) in domain {domain} under /vservo/<task>"
            );
        }
        if let Some(r) = &robot
            && names.contains(&Service::Sim)
        {
            eprintln!(
                "vservo up: the robot is the ROS 2 robot on {} in domain {} (not the sim)",
                r.topics.namespace(),
                r.domain
            );
        }
        if names.contains(&Service::Api) {
            // One robot takes one task at a time; the others wait in the
            // queue rather than for the robot, past the supervisor's patience.
            let at_once = match &robot {
                Some(_) => 1,
                None => http.max_running.into(),
            };
            if robot.is_some() && http.max_running > 1 {
                eprintln!(
                    "vservo up: one task runs at a time on the ROS 2 robot (--max-running 1)"
                );
            }
            let limits = vservo_api::Limits {
                running: at_once,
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
        let open = tokio::task::spawn_blocking(move || {
            recorders.finish_all(std::time::Duration::from_secs(10))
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
pub(crate) async fn shutdown() -> Result<()> {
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

/// `vservo up`'s arguments.
#[derive(clap::Args)]
pub(crate) struct UpArgs {
    #[command(flatten)]
    pub(crate) http: HttpArgs,
    /// Services to run here, comma-separated.
    #[arg(
        long,
        env = "VSERVO_SERVICES",
        value_enum,
        value_delimiter = ',',
        default_value = "sim,vision,fusion,control,supervisor,record,api"
    )]
    pub(crate) services: Vec<vservo_schemas::messages::Service>,
    /// Where task recordings go.
    #[arg(long, env = "VSERVO_RECORDINGS", default_value = "recordings")]
    pub(crate) recordings: std::path::PathBuf,
    /// The name this stack announces as a worker (when --services holds
    /// the whole pipeline); default: <host>-<pid>.
    #[arg(long, env = "VSERVO_WORKER")]
    pub(crate) worker: Option<String>,
    /// Serve every task's messages live to Foxglove over its WebSocket
    /// protocol at this host:port (e.g. 127.0.0.1:8765; port 0 picks one).
    #[arg(long, env = "VSERVO_FOXGLOVE")]
    pub(crate) foxglove: Option<String>,
    /// Publish every task's messages as ROS 2 topics, in rmw_zenoh's keys
    /// and liveliness tokens, under /vservo/<task>/ (images, camera_info,
    /// tf, estimate, screw, joint_states).
    #[arg(long, env = "VSERVO_ROS2")]
    pub(crate) ros2: bool,
    /// The ROS 2 domain of --ros2 (ROS_DOMAIN_ID).
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=232))]
    pub(crate) ros_domain: u32,
    /// Who plays the robot (the `sim` service's part): the sim in this
    /// stack, or a robot on ROS 2 (`vservo robot`, or a real one) that
    /// publishes images and joint states and takes twists, in --ros-domain.
    #[arg(long, env = "VSERVO_ROBOT", value_enum, default_value_t = Backend::Sim)]
    pub(crate) robot: Backend,
    /// The ROS 2 namespace of --robot ros2's topics.
    #[arg(long, env = "VSERVO_ROBOT_NAMESPACE", default_value = "/robot")]
    pub(crate) robot_namespace: String,
    #[command(flatten)]
    pub(crate) zenoh: vservo_bus::ZenohArgs,
}

/// The robot a stack drives.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Backend {
    /// The simulated torso, in this process.
    Sim,
    /// A robot behind ROS 2 topics.
    Ros2,
}

pub(crate) fn command(a: UpArgs) -> anyhow::Result<()> {
    run(a)
}
