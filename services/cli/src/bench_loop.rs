//! `vservo bench loop`: image pair published to control screw received, over
//! Zenoh on TCP loopback, and in the same run a bare Zenoh ping-pong of the
//! same payloads over the same two sessions, so the ratio is the pipeline's
//! own cost.
//!
//! Session A (listening) holds the sim and the clock; session B (connected)
//! holds vision, fusion, control and supervisor.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, ensure};
use vservo_bus::zenoh::qos::CongestionControl;
use vservo_bus::zenoh::{self, Session};
use vservo_bus::{ZenohArgs, open};
use vservo_schemas::codec::{decode, decode_image};
use vservo_schemas::keys::{TaskKeys, new_task_id};
use vservo_schemas::messages::{Clock, ControlScrew, Controller, Service, TaskSpec};
use vservo_schemas::scenario::{IMAGE_HEIGHT, IMAGE_WIDTH};
use vservo_schemas::{CameraSide, Preset, Scenario};

use crate::percentiles;

/// Frame -> when the left image was published, and when its screw came back.
type Marks = Arc<Mutex<Vec<(u64, Instant, Option<Instant>)>>>;

async fn sessions() -> Result<(Session, Session)> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let a = open(
        ZenohArgs {
            listen: vec![endpoint.clone()],
            ..Default::default()
        }
        .config()?,
    )
    .await?;
    let b = open(
        ZenohArgs {
            connect: vec![endpoint],
            ..Default::default()
        }
        .config()?,
    )
    .await?;
    Ok((a, b))
}

/// Per-frame loop times (µs) of lockstep tasks until `iters` frames are in.
async fn servo_loop(a: &Session, b: &Session, iters: usize) -> Result<(Vec<f64>, usize)> {
    let _sim = tokio::spawn(vservo_sim_service::serve(a.clone(), Default::default()));
    let _rest = crate::stack::spawn(
        b,
        &[
            Service::Vision,
            Service::Fusion,
            Service::Control,
            Service::Supervisor,
        ],
        std::path::Path::new("."),
        &Default::default(),
        &Default::default(),
    );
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
        };
        let keys = TaskKeys::new(&spec.id);
        let marks: Marks = Arc::default();
        let on_image = marks.clone();
        let _images = a
            .declare_subscriber(keys.image(CameraSide::Left))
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
            .declare_subscriber(keys.screw())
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
    times.truncate(iters);
    Ok((times, tasks))
}

/// Round trips of two image-sized puts answered by one screw-sized put.
async fn bare_ping_pong(
    a: &Session,
    b: &Session,
    image_bytes: usize,
    screw_bytes: usize,
    iters: usize,
) -> Result<Vec<f64>> {
    let err = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let pong = b
        .declare_publisher("vservo-bench/pong")
        .await
        .map_err(err)?;
    let reply = vec![7u8; screw_bytes];
    // The pair is complete when its second image is in, as in the vision service.
    let _echo = b
        .declare_subscriber("vservo-bench/ping/*")
        .callback(move |s| {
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
    Ok(times)
}

pub fn run(iters: usize, json: bool) -> Result<()> {
    ensure!(iters > 0, "--iters must be at least 1");
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let (loop_us, tasks, bare_us, image_bytes) = runtime.block_on(async {
        let (a, b) = sessions().await?;
        // Give the two sessions a moment to find each other.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let (loop_us, tasks) = servo_loop(&a, &b, iters).await?;
        let image_bytes = (IMAGE_WIDTH * IMAGE_HEIGHT * 3) as usize + 200;
        let bare_us = bare_ping_pong(&a, &b, image_bytes, 300, iters).await?;
        anyhow::Ok((loop_us, tasks, bare_us, image_bytes))
    })?;
    let n = loop_us.len();
    let (median, p99) = percentiles(loop_us);
    let (bare_median, bare_p99) = percentiles(bare_us);
    let doc = serde_json::json!({
        "name": "loop", "iters": n, "median_us": median, "p99_us": p99,
        "tasks": tasks,
        "bare_zenoh": {
            "median_us": bare_median, "p99_us": bare_p99,
            "payload_bytes": [image_bytes, image_bytes], "reply_bytes": 300,
        },
        "overhead_median_us": median - bare_median,
        "overhead_p99_us": p99 - bare_p99,
    });
    if json {
        println!("{doc}");
    } else {
        eprintln!(
            "image pair -> screw over TCP loopback ({n} frames of {tasks} tasks): median {median:.0} us, p99 {p99:.0} us; bare Zenoh of the same payloads: median {bare_median:.0} us, p99 {bare_p99:.0} us"
        );
    }
    Ok(())
}
