//! What the service, stack and fault tiers share: `vservo` processes on
//! loopback, an HTTP client, and a Zenoh session of the test's own.
#![allow(dead_code)] // each tier uses its own part of this

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant};

use serde_json::Value;

pub const VSERVO: &str = env!("CARGO_BIN_EXE_vservo");

/// Cores by the tests of one binary: see `exclusive` and `shared`.
static CORES: RwLock<()> = RwLock::new(());

/// Held by a test that runs a realtime task, and by one that keeps every
/// core busy, so that the two never run at once.
pub fn exclusive() -> RwLockWriteGuard<'static, ()> {
    CORES.write().unwrap_or_else(|e| e.into_inner())
}

/// Held by a test that loads the cores but may run beside others like it:
/// never beside an `exclusive` one.
pub fn shared() -> RwLockReadGuard<'static, ()> {
    CORES.read().unwrap_or_else(|e| e.into_inner())
}

/// A port nobody listens on right now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A `vservo robot` process (the sim as a ROS 2 robot); killed when dropped.
pub struct Robot(Child);

impl Robot {
    pub fn start(args: &[&str]) -> Robot {
        let child = Command::new(VSERVO)
            .arg("robot")
            .args(args)
            .env("VSERVO_LOG", "error")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("vservo robot starts");
        Robot(child)
    }

    pub fn alive(&mut self) -> bool {
        self.0.try_wait().unwrap().is_none()
    }
}

impl Drop for Robot {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// One `vservo up` process; killed when dropped. Its stderr is kept.
pub struct Up {
    pub child: Child,
    /// Its working folder (recordings land in `recordings/` below it).
    pub dir: std::path::PathBuf,
    pub http: Option<String>,
    pub log: Arc<Mutex<Vec<String>>>,
}

impl Up {
    /// Starts `vservo up` with `args` and waits until it runs.
    pub fn start(args: &[&str]) -> Up {
        // Its own folder, so that `./recordings` lands outside the repository.
        static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("vservo-up-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut child = Command::new(VSERVO)
            .current_dir(&dir)
            .arg("up")
            .args(args)
            .env("VSERVO_LOG", "warn,zenoh=error")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("vservo up starts");
        let log = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let stderr = child.stderr.take().unwrap();
        let sink = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line.clone());
                sink.lock().unwrap().push(line);
            }
        });
        let mut http = None;
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let line = rx
                .recv_timeout(deadline.saturating_duration_since(Instant::now()))
                .unwrap_or_else(|_| panic!("vservo up {args:?} did not start"));
            if let Some(rest) = line.strip_prefix("vservo up: HTTP API on http://") {
                http = Some(format!("http://{}", rest.trim_end_matches("/api/v1")));
            }
            if line.starts_with("vservo up: running") {
                break;
            }
        }
        Up {
            child,
            dir,
            http,
            log,
        }
    }

    /// `vservo up` on loopback ports of its own (Zenoh and HTTP), plus `args`.
    pub fn local(args: &[&str]) -> Up {
        let zenoh = format!("tcp/127.0.0.1:{}", free_port());
        let base = ["--listen", zenoh.as_str(), "--http", "127.0.0.1:0"];
        Up::start(&[&base[..], args].concat())
    }

    pub fn url(&self, path: &str) -> String {
        format!(
            "{}{path}",
            self.http.as_ref().expect("this process serves HTTP")
        )
    }

    pub fn log(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }

    pub fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }
}

impl Drop for Up {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        // Its recordings run to gigabytes over a suite; a failed test keeps
        // them to look at.
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// An HTTP client that hands back 4xx and 5xx answers instead of failing.
pub fn http() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(30)))
        .build()
        .into()
}

/// (status, JSON body) of a GET.
pub fn get(url: &str) -> (u16, Value) {
    let mut r = http().get(url).call().expect("HTTP GET");
    let status = r.status().as_u16();
    (status, r.body_mut().read_json().unwrap_or(Value::Null))
}

/// Starts a task through the API; returns its id.
pub fn post_task(up: &Up, body: &Value) -> String {
    let mut r = http()
        .post(&up.url("/api/v1/tasks"))
        .send_json(body)
        .expect("HTTP POST");
    assert_eq!(r.status().as_u16(), 201);
    let location = r
        .headers()
        .get("location")
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    let v: Value = r.body_mut().read_json().unwrap();
    let id = v["id"].as_str().unwrap().to_string();
    assert_eq!(location, format!("/api/v1/tasks/{id}"));
    assert!(matches!(v["state"].as_str(), Some("queued" | "running")));
    id
}

/// Polls a task until it ends; panics after `timeout`.
pub fn wait_task(up: &Up, id: &str, timeout: Duration) -> Value {
    let deadline = Instant::now() + timeout;
    loop {
        let (status, v) = get(&up.url(&format!("/api/v1/tasks/{id}")));
        assert_eq!(status, 200, "{v}");
        if !matches!(v["state"].as_str(), Some("queued" | "running")) {
            return v;
        }
        assert!(
            Instant::now() < deadline,
            "task {id} still {v} after {timeout:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// How to get what the tests need, for the one line a missing tool prints.
pub const SETUP: &str = "run the tests as the README says, tests/setup cargo test --workspace --locked, which installs them into a venv of its own";

/// A `python3` that has the independent readers the tests check with (mcap,
/// mcap-ros2-support, rosbags, Zenoh's); a missing one fails in one line.
pub fn python() -> Command {
    static READY: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    let ready = READY.get_or_init(|| {
        let out = Command::new("python3")
            .args(["-c", "import mcap, mcap_ros2, rosbags, zenoh"])
            .output()
            .map_err(|e| format!("python3 does not run ({e})"))?;
        out.status.success().then_some(()).ok_or_else(|| {
            let why = String::from_utf8_lossy(&out.stderr);
            format!(
                "python3 lacks a package ({})",
                why.trim().lines().last().unwrap_or("")
            )
        })
    });
    if let Err(why) = ready {
        panic!(
            "{why}: {SETUP} (or pip install mcap==1.6.0 mcap-ros2-support==0.6.0 rosbags==0.11.9 eclipse-zenoh==1.10.2 into a venv on PATH)"
        );
    }
    Command::new("python3")
}

/// Runs a Python `script` (`python3 -c`) with `args`; its stdout as JSON.
pub fn python_json<T: serde::de::DeserializeOwned>(script: &str, args: &[&str]) -> T {
    let out = python()
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the script's JSON")
}

/// Runs `vservo ARGS`; returns (success, stdout, stderr).
pub fn vservo(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(VSERVO)
        .args(args)
        .output()
        .expect("vservo runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `vservo run ... --json`: the embedded stack's result.
pub fn run_embedded(args: &[&str]) -> Value {
    let out = Command::new(VSERVO)
        .arg("run")
        .args(args)
        .arg("--json")
        .output()
        .expect("vservo run");
    let code = out.status.code();
    assert!(
        matches!(code, Some(0 | 3)),
        "vservo run {args:?}: {code:?} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let result: Value = serde_json::from_slice(&out.stdout).expect("one JSON document");
    // Exit 0 exactly when the task converged, 3 when it ended otherwise.
    assert_eq!(
        code == Some(0),
        result["state"] == "converged",
        "vservo run {args:?} exited {code:?} with {result}"
    );
    result
}

/// Waits until task `id` has reached `frames`; it may be queued for the
/// moment the dispatcher takes to give it its place.
pub fn reach(up: &Up, id: &str, frames: u64) {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (_, v) = get(&up.url(&format!("/api/v1/tasks/{id}")));
        if v["frames"].as_u64().unwrap_or(0) >= frames {
            return;
        }
        assert!(v["state"] == "queued" || v["state"] == "running", "{v}");
        assert!(Instant::now() < deadline, "never reached frame {frames}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A JSON array of strings, as strings.
pub fn strings(v: &Value) -> Vec<&str> {
    let items = v.as_array().unwrap_or_else(|| panic!("an array: {v}"));
    items.iter().map(|t| t.as_str().unwrap()).collect()
}

/// A result without its task id, for comparing runs.
pub fn without_id(mut v: Value) -> Value {
    v.as_object_mut().unwrap().remove("id");
    v
}

/// A Zenoh session of the test's own, connected to `endpoint`.
pub async fn zenoh_to(endpoint: &str) -> vservo_bus::zenoh::Session {
    let args = vservo_bus::ZenohArgs {
        connect: vec![endpoint.to_string()],
        ..Default::default()
    };
    vservo_bus::open(args.config().unwrap()).await.unwrap()
}
