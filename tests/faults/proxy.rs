//! The network between `vservo up` processes: a TCP proxy that delays,
//! cuts and partitions their Zenoh link, and a router restarted mid-task. A
//! task fails with a reason or goes on; it never hangs.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::json;

use crate::common::{Up, free_port, post_task, reach, run_embedded, wait_task, without_id};

/// Forwards 127.0.0.1:`port` to `upstream`, both ways.
struct Proxy {
    port: u16,
    delay_ms: Arc<AtomicU64>,
    partitioned: Arc<AtomicBool>,
    links: Arc<Mutex<Vec<TcpStream>>>,
}

impl Proxy {
    fn start(upstream: u16) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let proxy = Proxy {
            port,
            delay_ms: Arc::default(),
            partitioned: Arc::default(),
            links: Arc::default(),
        };
        let (delay, held, links) = (
            proxy.delay_ms.clone(),
            proxy.partitioned.clone(),
            proxy.links.clone(),
        );
        std::thread::spawn(move || {
            for client in listener.incoming().flatten() {
                let Ok(server) = TcpStream::connect(("127.0.0.1", upstream)) else {
                    continue;
                };
                for s in [&client, &server] {
                    s.set_nodelay(true).unwrap();
                    links.lock().unwrap().push(s.try_clone().unwrap());
                }
                for (from, to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client.try_clone().unwrap()),
                ] {
                    let (delay, held) = (delay.clone(), held.clone());
                    std::thread::spawn(move || pump(from, to, &delay, &held));
                }
            }
        });
        proxy
    }

    fn endpoint(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.port)
    }

    /// Resets every link open now; new ones pass again.
    fn cut(&self) {
        for s in self.links.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

/// Copies `from` to `to`, each chunk after the delay, holding it while the
/// link is partitioned (the sockets stay open: nothing tells either side).
fn pump(mut from: TcpStream, mut to: TcpStream, delay: &AtomicU64, held: &AtomicBool) {
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        while held.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(delay.load(Ordering::Relaxed)));
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
    }
    let _ = to.shutdown(Shutdown::Write);
}

#[test]
fn a_delayed_cut_or_partitioned_link_never_hangs_a_task() {
    let _cores = crate::common::shared();
    let port = free_port();
    let _sensing = Up::start(&[
        "--services",
        "sim,vision",
        "--listen",
        &format!("tcp/127.0.0.1:{port}"),
    ]);
    let proxy = Proxy::start(port);
    let rest = Up::start(&[
        "--services",
        "fusion,control,supervisor,record,api",
        "--connect",
        &proxy.endpoint(),
        "--http",
        "127.0.0.1:0",
    ]);

    // 3 ms on every chunk both ways: lockstep does not care.
    proxy.delay_ms.store(3, Ordering::Relaxed);
    let id = post_task(&rest, &json!({"seed": 3}));
    let mut slow = wait_task(&rest, &id, Duration::from_secs(180));
    slow["recording"] = serde_json::Value::Null;
    assert_eq!(
        without_id(slow),
        without_id(run_embedded(&["--seed", "3"])),
        "a slow link changed the result"
    );
    proxy.delay_ms.store(0, Ordering::Relaxed);

    // Partitioned mid-task: no byte passes, no socket closes.
    let id = post_task(&rest, &json!({"seed": 4}));
    reach(&rest, &id, 20);
    proxy.partitioned.store(true, Ordering::Relaxed);
    let held = Instant::now();
    let r = wait_task(&rest, &id, Duration::from_secs(30));
    eprintln!(
        "partitioned: the task ended {:?} later: {}",
        held.elapsed(),
        r["error"]
    );
    assert_eq!(r["state"], "failed", "{r}");
    assert!(!r["error"].as_str().unwrap().is_empty(), "{r}");
    // Healed: the links are made again and the next task runs.
    proxy.partitioned.store(false, Ordering::Relaxed);
    proxy.cut();
    let id = post_task(&rest, &json!({"seed": 3}));
    let r = wait_task(&rest, &id, Duration::from_secs(120));
    assert_eq!(r["state"], "converged", "after the partition: {r}");

    // Cut mid-task: both sides see the link close.
    let id = post_task(&rest, &json!({"seed": 4}));
    reach(&rest, &id, 20);
    proxy.cut();
    let cut = Instant::now();
    let r = wait_task(&rest, &id, Duration::from_secs(30));
    eprintln!(
        "cut: the task ended {:?} later: {}",
        cut.elapsed(),
        r["error"]
    );
    assert!(
        r["state"] == "converged" || !r["error"].as_str().unwrap_or("").is_empty(),
        "{r}"
    );
}

/// `vservo router` on `endpoint`, once it routes; killed when dropped.
struct Router(std::process::Child);

impl Router {
    fn start(endpoint: &str) -> Router {
        use std::io::BufRead;
        let mut child = std::process::Command::new(crate::common::VSERVO)
            .args(["router", "--listen", endpoint])
            .env("VSERVO_LOG", "error")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        let mut lines = std::io::BufReader::new(stderr).lines();
        let first = lines.next().unwrap().unwrap();
        assert!(first.starts_with("vservo router: routing on"), "{first}");
        std::thread::spawn(move || for _ in lines {});
        Router(child)
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn a_router_restarted_mid_task_never_hangs_it_and_the_next_task_runs() {
    let _alone = crate::common::exclusive();
    let hub = format!("tcp/127.0.0.1:{}", free_port());
    let router = Router::start(&hub);
    // Both meet at the router; Zenoh's peers may then link directly too.
    let _sensing = Up::start(&["--services", "sim,vision", "--connect", &hub]);
    let rest = Up::start(&[
        "--services",
        "fusion,control,supervisor,record,api",
        "--connect",
        &hub,
        "--http",
        "127.0.0.1:0",
    ]);
    let id = post_task(&rest, &json!({"seed": 3}));
    reach(&rest, &id, 20);
    drop(router);
    let down = Instant::now();
    let r = wait_task(&rest, &id, Duration::from_secs(30));
    eprintln!(
        "router down at frame 20: the task ended {:?} later, {}: {}",
        down.elapsed(),
        r["state"],
        r["error"]
    );
    assert!(
        r["state"] == "converged" || !r["error"].as_str().unwrap_or("").is_empty(),
        "{r}"
    );
    // Back on the same endpoint, the next task runs as the embedded one.
    let _router = Router::start(&hub);
    let id = post_task(&rest, &json!({"seed": 3}));
    let mut again = wait_task(&rest, &id, Duration::from_secs(120));
    again["recording"] = serde_json::Value::Null;
    assert_eq!(
        without_id(again),
        without_id(run_embedded(&["--seed", "3"])),
        "after the restart"
    );
}
