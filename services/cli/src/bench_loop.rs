//! `vservo bench loop`: image pair published to control screw received,
//! between two processes on this host, and in the same run a bare Zenoh
//! ping-pong of the same payloads between two sessions, so the ratio is the
//! pipeline's own cost. Twice: with Zenoh's shared memory, where the images
//! pass through a shared segment, and without, over TCP loopback as between
//! two hosts.
//!
//! This process's session (listening) holds the sim and the clock; a `vservo
//! up` child (connected) holds vision, fusion, control and supervisor.

use std::process::Child;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use vservo_bus::zenoh::qos::CongestionControl;
use vservo_bus::zenoh::{self, Session};
use vservo_bus::{ZenohArgs, open};
use vservo_schemas::codec::{decode, decode_image};
use vservo_schemas::keys::{TaskKeys, new_task_id};
use vservo_schemas::messages::{Clock, ControlScrew, Controller, TaskSpec};
use vservo_schemas::scenario::{IMAGE_HEIGHT, IMAGE_WIDTH};
use vservo_schemas::{CameraSide, Preset, Scenario};

use crate::percentiles;

/// Frame -> when the left image was published, and when its screw came back.
type Marks = Arc<Mutex<Vec<(u64, Instant, Option<Instant>)>>>;

/// How images cross between the two sides.
#[derive(Clone, Copy, PartialEq)]
enum Transport {
    SharedMemory,
    Tcp,
}

fn config(args: ZenohArgs, transport: Transport) -> Result<zenoh::Config> {
    let mut c = args.config()?;
    let shm = transport == Transport::SharedMemory;
    c.insert_json5("transport/shared_memory/enabled", &shm.to_string())
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(c)
}

/// This process's listening session, and the endpoint it listens on.
async fn listening(transport: Transport) -> Result<(Session, String)> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let args = ZenohArgs {
        listen: vec![endpoint.clone()],
        ..Default::default()
    };
    Ok((open(config(args, transport)?).await?, endpoint))
}

async fn connected(endpoint: &str, transport: Transport) -> Result<Session> {
    let args = ZenohArgs {
        connect: vec![endpoint.to_string()],
        ..Default::default()
    };
    open(config(args, transport)?).await
}

/// The other process: vision, fusion, control and supervisor in a `vservo
/// up` of the benchmark's own; killed with its folder when dropped.
struct Rest {
    child: Child,
    dir: std::path::PathBuf,
}

impl Drop for Rest {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn start_rest(endpoint: &str, transport: Transport) -> Result<Rest> {
    let dir = std::env::temp_dir().join(format!("vservo-loop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let shm = transport == Transport::SharedMemory;
    let cfg = dir.join("zenoh.json5");
    std::fs::write(
        &cfg,
        format!("{{transport: {{shared_memory: {{enabled: {shm}}}}}}}"),
    )?;
    let spawned = crate::bench_soak::spawn_up(
        &dir,
        &[
            "--http".into(),
            "127.0.0.1:0".into(),
            "--connect".into(),
            endpoint.into(),
            "--services".into(),
            "vision,fusion,control,supervisor".into(),
            "--zenoh-config".into(),
            cfg.display().to_string(),
        ],
    );
    let (child, _) = spawned.inspect_err(|_| {
        let _ = std::fs::remove_dir_all(&dir);
    })?;
    Ok(Rest { child, dir })
}

/// Per-frame loop times (µs) of lockstep tasks until `iters` frames are in.
async fn servo_loop(a: &Session, iters: usize) -> Result<(Vec<f64>, usize)> {
    let sim = tokio::spawn(vservo_sim_service::serve(a.clone(), Default::default()));
    let mut times = Vec::with_capacity(iters);
    let mut tasks = 0;
    while times.len() < iters {
        let spec = TaskSpec {
            id: new_task_id(),
            controller: Controller::Hybrid,
            scenario: Scenario {
                max_time_s: 10.0,
                ..Preset::Table1.scenario()
            },
            seed: tasks as u64 + 1,
            clock: Clock::Lockstep,
            services: vservo_supervisor::TASK_SERVICES.to_vec(),
            recording: None,
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
        };
        let keys = TaskKeys::new(&spec.id);
        let marks: Marks = Arc::default();
        let on_image = marks.clone();
        let _images = a
            .declare_subscriber(keys.image(CameraSide::Left).as_str())
            .callback(move |s| {
                let now = Instant::now();
                if let Ok((h, _)) = decode_image(&s.payload().to_bytes()) {
                    on_image.lock().expect("marks").push((h.frame, now, None));
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let on_screw = marks.clone();
        let _screws = a
            .declare_subscriber(keys.screw().as_str())
            .callback(move |s| {
                let now = Instant::now();
                if let Ok(c) = decode::<ControlScrew>(&s.payload().to_bytes()) {
                    let mut m = on_screw.lock().expect("marks");
                    if let Some(slot) = m.iter_mut().find(|(f, _, _)| *f == c.frame) {
                        slot.2.get_or_insert(now);
                    }
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let result = vservo_supervisor::follow(a, &spec, |_| {}).await?;
        ensure!(
            result.error.is_none(),
            "the benchmark task failed: {:?}",
            result.error
        );
        tasks += 1;
        let marks = marks.lock().expect("marks");
        times.extend(
            marks
                .iter()
                .filter_map(|(_, sent, back)| Some(((*back)? - *sent).as_secs_f64() * 1e6)),
        );
    }
    sim.abort();
    times.truncate(iters);
    Ok((times, tasks))
}

/// Round trips of two image-sized puts answered by one screw-sized put, and
/// how many of the images arrived in shared memory.
async fn bare_ping_pong(
    a: &Session,
    b: &Session,
    image_bytes: usize,
    screw_bytes: usize,
    iters: usize,
) -> Result<(Vec<f64>, usize)> {
    let err = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let pong = b
        .declare_publisher("vservo-bench/pong")
        .await
        .map_err(err)?;
    let reply = vec![7u8; screw_bytes];
    let in_shm = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let counted = in_shm.clone();
    // The pair is complete when its second image is in, as in the vision service.
    let _echo = b
        .declare_subscriber("vservo-bench/ping/*")
        .callback(move |s| {
            if s.payload().as_shm().is_some() {
                counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
            if s.key_expr().as_str().ends_with("/right") {
                let _ = zenoh::Wait::wait(pong.put(reply.clone()));
            }
        })
        .await
        .map_err(err)?;
    let back = a
        .declare_subscriber("vservo-bench/pong")
        .await
        .map_err(err)?;
    let (left, right) = (
        a.declare_publisher("vservo-bench/ping/left")
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(err)?,
        a.declare_publisher("vservo-bench/ping/right")
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(err)?,
    );
    let payload = vec![1u8; image_bytes];
    // Until the echo's subscription has reached A, pings go nowhere.
    let deadline = Instant::now() + Duration::from_secs(10);
    while !right.matching_status().await.map_err(err)?.matching() {
        ensure!(
            Instant::now() < deadline,
            "the ping-pong peers never matched"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let mut times = Vec::with_capacity(iters);
    for i in 0..iters + 50 {
        let t0 = Instant::now();
        left.put(payload.clone()).await.map_err(err)?;
        right.put(payload.clone()).await.map_err(err)?;
        tokio::time::timeout(Duration::from_secs(5), back.recv_async())
            .await
            .context("no pong within 5 s")?
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if i >= 50 {
            times.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    Ok((times, in_shm.load(std::sync::atomic::Ordering::Relaxed)))
}

/// The loop and the bare ping-pong over one transport.
fn measure(transport: Transport, iters: usize) -> Result<serde_json::Value> {
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let (a, endpoint) = runtime.block_on(listening(transport))?;
    let _rest = start_rest(&endpoint, transport)?;
    let (loop_us, tasks, bare_us, in_shm, image_bytes) = runtime.block_on(async {
        let (loop_us, tasks) = servo_loop(&a, iters).await?;
        let b = connected(&endpoint, transport).await?;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let image_bytes = (IMAGE_WIDTH * IMAGE_HEIGHT * 3) as usize + 200;
        let (bare_us, in_shm) = bare_ping_pong(&a, &b, image_bytes, 300, iters).await?;
        anyhow::Ok((loop_us, tasks, bare_us, in_shm, image_bytes))
    })?;
    let n = loop_us.len();
    let (median, p99) = percentiles(loop_us);
    let (bare_median, bare_p99) = percentiles(bare_us);
    Ok(serde_json::json!({
        "iters": n, "median_us": median, "p99_us": p99,
        "tasks": tasks,
        "bare_zenoh": {
            "median_us": bare_median, "p99_us": bare_p99,
            "payload_bytes": [image_bytes, image_bytes], "reply_bytes": 300,
            "images_in_shared_memory": in_shm, "images": 2 * (iters + 50),
        },
        "overhead_median_us": median - bare_median,
        "overhead_p99_us": p99 - bare_p99,
    }))
}

pub fn run(iters: usize, json: bool) -> Result<()> {
    ensure!(iters > 0, "--iters must be at least 1");
    let shm = measure(Transport::SharedMemory, iters)?;
    let mut doc = measure(Transport::Tcp, iters)?;
    doc["name"] = "loop".into();
    doc["transport"] = "tcp".into();
    doc["shared_memory"] = shm;
    if json {
        println!("{doc}");
    } else {
        for (what, d) in [
            ("shared memory", &doc["shared_memory"]),
            ("TCP loopback", &doc),
        ] {
            eprintln!(
                "image pair -> screw between two processes, {what} ({} frames of {} tasks): median {:.0} us, p99 {:.0} us; bare Zenoh of the same payloads: median {:.0} us, p99 {:.0} us",
                d["iters"],
                d["tasks"],
                d["median_us"].as_f64().unwrap_or(0.0),
                d["p99_us"].as_f64().unwrap_or(0.0),
                d["bare_zenoh"]["median_us"].as_f64().unwrap_or(0.0),
                d["bare_zenoh"]["p99_us"].as_f64().unwrap_or(0.0),
            );
        }
    }
    Ok(())
}

/// `vservo bench loop`'s arguments.
#[derive(clap::Args)]
pub(crate) struct LoopArgs {
    #[arg(long, default_value_t = 500)]
    pub(crate) iters: usize,
    #[arg(long)]
    pub(crate) json: bool,
}

pub(crate) fn command(a: LoopArgs) -> Result<()> {
    run(a.iters, a.json)
}
