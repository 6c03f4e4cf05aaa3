//! Fault tier: a service killed mid-task, garbage on every key of a running
//! task, and forgeries over mutual TLS. Nothing hangs, nothing crashes, the result says why.

#[path = "../common/mod.rs"]
mod common;
mod proxy;
mod robot;
mod trust;

use std::time::{Duration, Instant};

use common::{Up, free_port, post_task, run_embedded, wait_task, without_id, zenoh_to};
use serde_json::json;
use vservo_bus::Inbox;
use vservo_bus::zenoh::Wait;
use vservo_schemas::CameraSide;
use vservo_schemas::codec::decode;
use vservo_schemas::keys::{TaskKeys, task_of};
use vservo_schemas::messages::{Estimate, GroundTruth, Service, Status};

#[test]
fn killing_fusion_stops_the_arm_within_the_watchdog_and_fails_the_task() {
    let _alone = common::exclusive();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let up = Up::start(&[
        "--services",
        "sim,vision,control,supervisor,record,api",
        "--listen",
        &zenoh,
        "--http",
        "127.0.0.1:0",
    ]);
    let mut fusion = Up::start(&["--services", "fusion", "--connect", &zenoh]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let session = rt.block_on(zenoh_to(&zenoh));
    let mut inbox = rt
        .block_on(Inbox::subscribe(
            &session,
            &["vservo/*/sim/truth", "vservo/*/fusion/estimate"],
        ))
        .unwrap();
    let id = post_task(&up, &json!({"clock": "realtime", "seed": 2}));
    let (mut last_estimate_t, mut killed_at) = (0.0_f64, None);
    let mut truths_after = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline {
        let Some(msg) = rt.block_on(inbox.next(Duration::from_millis(500))) else {
            if killed_at.is_some() {
                break; // the sim has stopped publishing: the task ended
            }
            continue;
        };
        if task_of(&msg.key) != Some(id.as_str()) {
            continue;
        }
        if msg.key.ends_with("/fusion/estimate") {
            let e: Estimate = msg.decode().unwrap();
            last_estimate_t = last_estimate_t.max(e.t);
            if e.frame >= 40 && killed_at.is_none() {
                fusion.child.kill().unwrap();
                fusion.child.wait().unwrap();
                killed_at = Some(e.t);
            }
        } else if killed_at.is_some() {
            truths_after.push(msg.decode::<GroundTruth>().unwrap());
        }
    }
    assert!(killed_at.is_some(), "the task never reached frame 40");
    // The last screw from a real estimate was for `last_estimate_t`. The sim
    // checks the watchdog (100 ms) at each 40 ms tick, and the screw itself
    // arrives up to a frame late: by then plus two frames the arm holds.
    let limit = last_estimate_t + 0.1 + 0.08 + 1e-9;
    let late: Vec<_> = truths_after.iter().filter(|t| t.t > limit).collect();
    assert!(
        late.len() >= 3,
        "the sim ran on after the kill: {}",
        late.len()
    );
    for t in &late {
        assert!(
            t.arm_stopped,
            "arm moving at t = {} (last estimate {last_estimate_t})",
            t.t
        );
    }
    for t in late.iter().skip(1) {
        assert_eq!(t.max_joint_speed, 0.0, "t = {}", t.t);
    }
    let r = wait_task(&up, &id, Duration::from_secs(15));
    let first_stop = truths_after.iter().find(|t| t.arm_stopped).map(|t| t.t);
    eprintln!(
        "last estimate t = {last_estimate_t:.2} s, arm stopped from t = {first_stop:?}, {} frames after; {r}",
        late.len()
    );
    assert_eq!(r["state"], "failed", "{r}");
    let why = r["error"].as_str().unwrap();
    assert!(why.contains("fusion") && why.contains("stopped"), "{why}");
    // Realtime: sim time runs with the wall clock. Fusion's liveliness token
    // goes with its process, and the task ends within 2 s of the kill.
    let ended = r["sim_time_s"].as_f64().unwrap() - killed_at.unwrap();
    assert!(ended < 2.0, "the task ended {ended:.2} s after the kill");
}

/// A hostile peer's put: any bytes on any key, as Zenoh lets anyone send.
async fn raw_put(session: &vservo_bus::zenoh::Session, key: &str, bytes: Vec<u8>) {
    session
        .put(key, bytes)
        .encoding(vservo_bus::zenoh::bytes::Encoding::APPLICATION_JSON)
        .await
        .expect("a put");
}

#[test]
fn garbage_on_every_key_is_dropped_and_the_task_ends_as_without_it() {
    // A flood on every key loads the cores: never beside the TLS test,
    // whose links drop under load (a CI run: eight tries of eight).
    let _cores = common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let mut up = Up::start(&["--listen", &zenoh, "--http", "127.0.0.1:0"]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let session = rt.block_on(zenoh_to(&zenoh));
    let mut statuses = rt
        .block_on(Inbox::subscribe(&session, &["vservo/*/status"]))
        .unwrap();
    let id = post_task(&up, &json!({"seed": 5}));
    let k = TaskKeys::new(&id);
    let keys: Vec<String> = vec![
        k.task().into(),
        k.ready(Service::Sim).into(),
        k.start().into(),
        k.image(CameraSide::Left).into(),
        k.image(CameraSide::Right).into(),
        k.kinematics().into(),
        k.truth().into(),
        k.init().into(),
        k.leds(CameraSide::Left).into(),
        k.leds(CameraSide::Right).into(),
        k.object().into(),
        k.estimate().into(),
        k.screw().into(),
        k.head().into(),
        k.status().into(),
        k.result().into(),
        k.cancel().into(),
        k.fault().into(),
        "vservo/x/task".to_string(),
    ];
    // An image header whose size product overflows, and a frame at u64::MAX.
    let huge = br#"{"frame":18446744073709551615,"t":0,"side":"left","width":1432163965,"height":4293443238,"gaze":[0,0],"lit":[true,true,true,true,true,true]}"#;
    let mut huge_image = (huge.len() as u32).to_le_bytes().to_vec();
    huge_image.extend_from_slice(huge);
    let garbage: [&[u8]; 7] = [
        b"\x00\xff\x13garbage",
        b"{}",
        b"null",
        br#"{"frame": "seven", "t": 1e999}"#,
        b"\x10\x00\x00\x00{\"frame\":",
        br#"{"service": 3}"#,
        &huge_image,
    ];
    // Well-formed task announcements a hostile peer might send: one that
    // aborted a whole `vservo up` (4e9 distractors), one that names a file
    // outside the recordings folder.
    std::fs::create_dir_all(up.dir.join("outside")).unwrap();
    let outside = up.dir.join("outside").join("evil.mcap");
    let mut spec = serde_json::to_value(vservo_schemas::messages::TaskSpec {
        id: "hostile1".into(),
        controller: vservo_schemas::messages::Controller::Hybrid,
        scenario: vservo_schemas::Preset::Table1.scenario(),
        seed: 1,
        clock: vservo_schemas::messages::Clock::Lockstep,
        services: [&vservo_supervisor::TASK_SERVICES[..], &[Service::Record]].concat(),
        recording: None,
        worker: None,
        control: Default::default(),
        filter: Default::default(),
        calibration: None,
    })
    .unwrap();
    spec["scenario"]["distractors"] = 4_000_000_000u64.into();
    let mut escape = spec.clone();
    escape["id"] = "hostile2".into();
    escape["scenario"]["distractors"] = 0.into();
    escape["services"] = json!(["record"]);
    escape["recording"] = outside.display().to_string().into();
    for (key, spec) in [
        ("vservo/hostile1/task", &spec),
        ("vservo/hostile2/task", &escape),
    ] {
        rt.block_on(raw_put(&session, key, serde_json::to_vec(spec).unwrap()));
    }
    let mut injections = 0;
    let deadline = Instant::now() + Duration::from_secs(120);
    while injections < 3 && Instant::now() < deadline {
        let Some(msg) = rt.block_on(statuses.next(Duration::from_secs(1))) else {
            continue;
        };
        let Ok(s) = decode::<Status>(&msg.bytes()) else {
            continue;
        };
        if task_of(&msg.key) != Some(id.as_str()) || s.frame % 30 != 1 {
            continue;
        }
        for key in &keys {
            for g in garbage {
                rt.block_on(raw_put(&session, key, g.to_vec()));
            }
        }
        // The estimate queryable answers a garbage query with the latest estimate.
        let replies = session
            .get(k.estimate().as_str())
            .payload(b"\xffnot a query".to_vec())
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        let reply = replies.recv().expect("a reply from fusion");
        let e: Estimate = decode(&reply.result().unwrap().payload().to_bytes()).unwrap();
        assert_eq!(e.covariance.len(), 21 * 21);
        assert!(
            e.frame + 1 >= s.frame,
            "estimate {} at status {}",
            e.frame,
            s.frame
        );
        injections += 1;
    }
    assert_eq!(
        injections, 3,
        "the task ended before the garbage was all sent"
    );
    let mut r = wait_task(&up, &id, Duration::from_secs(120));
    assert!(up.alive(), "vservo up died: {}", up.log());
    assert!(
        !outside.exists(),
        "a peer's spec wrote outside the recordings folder"
    );
    r["recording"] = serde_json::Value::Null;
    assert!(
        up.log().contains("dropped a malformed message"),
        "{}",
        up.log()
    );
    let clean = run_embedded(&["--seed", "5"]);
    assert_eq!(without_id(r), without_id(clean));
}

#[test]
fn sigterm_finishes_the_recording_of_a_running_task() {
    let _alone = common::exclusive();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let mut up = Up::start(&["--listen", &zenoh, "--http", "127.0.0.1:0"]);
    let id = post_task(&up, &json!({"clock": "realtime"}));
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let (_, v) = common::get(&up.url(&format!("/api/v1/tasks/{id}")));
        if v["frames"].as_u64().unwrap_or(0) >= 20 {
            break;
        }
        assert!(Instant::now() < deadline, "{v}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let (_, v) = common::get(&up.url(&format!("/api/v1/tasks/{id}")));
    let path = up.dir.join(v["recording"].as_str().unwrap());
    let status = std::process::Command::new("kill")
        .args(["-TERM", &up.child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let t0 = Instant::now();
    let exit = loop {
        if let Some(s) = up.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "vservo up ignored SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(exit.success(), "{exit:?}: {}", up.log());
    // A finished file: the summary is there, and it analyses without a warning.
    let (ok, out, err) = common::vservo(&["analyze", path.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    assert!(!err.contains("warning"), "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(doc["tasks"][0]["frames"].as_u64().unwrap() >= 15, "{doc}");
    let summary = crate::common::python()
        .args([
            "-c",
            "import sys; from mcap.reader import make_reader; \
             s = make_reader(open(sys.argv[1], 'rb')).get_summary(); \
             print(s is not None and s.statistics.message_count)",
            path.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let count = String::from_utf8_lossy(&summary.stdout).trim().to_string();
    assert!(
        count.parse::<u64>().is_ok_and(|n| n > 100),
        "summary: {count}"
    );
}

/// The trials of an experiment's results.json, by name, without what
/// depends on where and when they ran.
/// A lockstep task that runs its whole 30 s (ECL creeps on table1 to the time
/// limit, 750 frames, some 4 s of wall time), so a kill at frame 20 always
/// lands mid-task: a hybrid task is over in 0.6 s.
static LONG_TASK: std::sync::LazyLock<serde_json::Value> =
    std::sync::LazyLock::new(|| json!({"seed": 1, "controller": "ecl"}));

#[test]
fn killing_the_supervisor_fails_the_task_within_2_s_and_frees_its_slot() {
    let _alone = common::exclusive();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let up = Up::start(&[
        "--services",
        "sim,vision,fusion,control,record,api",
        "--max-running",
        "1",
        "--listen",
        &zenoh,
        "--http",
        "127.0.0.1:0",
    ]);
    let mut supervisor = Up::start(&["--services", "supervisor", "--connect", &zenoh]);
    let id = post_task(&up, &LONG_TASK);
    common::reach(&up, &id, 20);
    supervisor.child.kill().unwrap();
    supervisor.child.wait().unwrap();
    let killed = Instant::now();
    let r = wait_task(&up, &id, Duration::from_secs(10));
    let took = killed.elapsed();
    eprintln!("ended {took:?} after the kill: {r}");
    assert_eq!(r["state"], "failed", "{r}");
    let why = r["error"].as_str().unwrap();
    assert!(
        why.contains("supervisor") && why.contains("stopped"),
        "{why}"
    );
    assert!(took < Duration::from_secs(2), "{took:?}");
    // With the supervisor back, the next task takes the one run slot.
    let _back = Up::start(&["--services", "supervisor", "--connect", &zenoh]);
    let next = post_task(&up, &json!({"seed": 3}));
    let r = wait_task(&up, &next, Duration::from_secs(120));
    assert_eq!(r["state"], "converged", "{r}");
}

fn trial_results(dir: &std::path::Path) -> std::collections::BTreeMap<String, serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("results.json")).expect("results.json");
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    doc["trials"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            let mut r = without_id(t["result"].clone());
            r.as_object_mut().unwrap().remove("recording");
            (t["name"].as_str().unwrap().to_string(), r)
        })
        .collect()
}

#[test]
fn a_sweep_over_two_workers_survives_killing_one_and_matches_the_local_run() {
    let _alone = common::exclusive();
    use std::io::{BufRead, BufReader};
    let tmp = std::env::temp_dir().join(format!("vservo-sweep-{}", std::process::id()));
    let (z1, z2) = (
        format!("tcp/127.0.0.1:{}", free_port()),
        format!("tcp/127.0.0.1:{}", free_port()),
    );
    let pipeline = "sim,vision,fusion,control,supervisor";
    let mut w1 = Up::start(&["--services", pipeline, "--listen", &z1, "--worker", "w1"]);
    let w2 = Up::start(&["--services", pipeline, "--listen", &z2, "--worker", "w2"]);
    let at = ["0.7", "0.9", "1.1", "1.3", "1.5"]
        .map(|x| ["--at", x])
        .concat();
    let sweep = |out: &std::path::Path, extra: &[&str]| {
        let mut args = vec!["experiment", "baseline", "--controller", "hybrid"];
        args.extend(at.iter().copied());
        args.extend(["--out", out.to_str().unwrap()]);
        args.extend(extra);
        std::process::Command::new(common::VSERVO)
            .args(&args)
            .env("VSERVO_LOG", "warn,zenoh=error")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("vservo experiment starts")
    };

    // Spread over the two workers; w1 is killed once it has finished a
    // trial and is one second into its next.
    let spread = tmp.join("spread");
    let mut coordinator = sweep(
        &spread,
        &["--local", "0", "--connect", &z1, "--connect", &z2],
    );
    let lines = BufReader::new(coordinator.stderr.take().unwrap()).lines();
    let (mut log, mut w1_finished, mut killed) = (Vec::new(), false, None);
    for line in lines.map_while(Result::ok) {
        if line.starts_with("finished") && line.contains(" on worker w1:") {
            w1_finished = true;
        }
        if w1_finished
            && killed.is_none()
            && line.starts_with("started")
            && line.ends_with("worker w1")
        {
            std::thread::sleep(Duration::from_secs(1));
            w1.child.kill().unwrap();
            w1.child.wait().unwrap();
            killed = Some(line.clone());
        }
        log.push(line);
    }
    let status = coordinator.wait().unwrap();
    let log = log.join("\n");
    assert!(status.success(), "the sweep failed:\n{log}");
    let killed = killed.unwrap_or_else(|| panic!("w1 never took a second trial:\n{log}"));
    assert!(log.contains("worker w1 left during"), "{log}");
    let trial = killed.split_whitespace().nth(1).unwrap();

    let text = std::fs::read_to_string(spread.join("results.json")).unwrap();
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    let trials = doc["trials"].as_array().unwrap();
    assert_eq!(trials.len(), 5);
    for t in trials {
        let worker = t["worker"].as_str().unwrap();
        assert!(worker == "w1" || worker == "w2", "{t}");
        let recording = spread.join(t["recording"].as_str().unwrap());
        assert!(recording.is_file(), "{}", recording.display());
        if t["name"] == trial {
            assert_eq!(t["worker"], "w2", "the killed worker's trial moved to w2");
            assert_eq!(t["attempts"], 2);
        }
    }
    assert!(trials.iter().any(|t| t["worker"] == "w1"), "w1 ran a trial");
    // The killed attempt's partial recording is gone.
    let files: Vec<_> = std::fs::read_dir(spread.join("recordings"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(files.len(), 5, "{files:?}");

    // The same sweep in this machine's own workers: every trial equal.
    let local = tmp.join("local");
    let out = sweep(&local, &["--local", "2"]).wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (a, b) = (trial_results(&spread), trial_results(&local));
    assert_eq!(a.len(), 5);
    assert_eq!(a, b, "spread and local results differ");
    drop(w2);
    let _ = std::fs::remove_dir_all(&tmp);
}

/// A small tmpfs of the test's own, unmounted when dropped.
struct SmallDisk(std::path::PathBuf);

impl SmallDisk {
    fn mount(mib: u32) -> SmallDisk {
        let dir = std::env::temp_dir().join(format!("vservo-full-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mib}m"), "tmpfs"])
            .arg(&dir)
            .output()
            .expect("mount runs");
        assert!(
            out.status.success(),
            "this test mounts a {mib} MiB tmpfs (as root): {}",
            String::from_utf8_lossy(&out.stderr)
        );
        SmallDisk(dir)
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
        let _ = std::fs::remove_dir(&self.0);
    }
}

#[test]
fn a_full_disk_stops_the_recording_not_the_task_and_the_file_stays_readable() {
    let _cores = common::shared();
    // A table1 task records some 70 MB: 12 MiB fill up within its first second.
    let disk = SmallDisk::mount(12);
    let file = disk.0.join("task.mcap");
    let out = std::process::Command::new(common::VSERVO)
        .args(["run", "--seed", "1", "--json", "--record"])
        .arg(&file)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    let mut result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        err.contains("stopped short") && err.contains("No space left on device"),
        "{err}"
    );
    result["recording"] = serde_json::Value::Null;
    assert_eq!(
        without_id(result),
        without_id(run_embedded(&["--seed", "1"])),
        "the task went on as without a recording"
    );
    let (ok, json, err) = common::vservo(&["analyze", file.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&json).unwrap();
    let task = &doc["tasks"][0];
    assert!(task["frames"].as_u64().unwrap() > 5, "{task}");
    assert!(
        task["warning"].as_str().unwrap().contains("ends early"),
        "{task}"
    );
}

#[test]
fn killing_each_service_in_turn_fails_its_task_within_2_s_naming_it_and_the_next_runs() {
    let _alone = common::exclusive();
    for (alone, rest) in [
        ("sim", "vision,fusion,control,supervisor,record,api"),
        ("vision", "sim,fusion,control,supervisor,record,api"),
        ("control", "sim,vision,fusion,supervisor,record,api"),
        ("record", "sim,vision,fusion,control,supervisor,api"),
    ] {
        let zenoh = format!("tcp/127.0.0.1:{}", free_port());
        let up = Up::start(&[
            "--services",
            rest,
            "--max-running",
            "1",
            "--listen",
            &zenoh,
            "--http",
            "127.0.0.1:0",
        ]);
        let mut victim = Up::start(&["--services", alone, "--connect", &zenoh]);
        let id = post_task(&up, &LONG_TASK);
        common::reach(&up, &id, 20);
        victim.child.kill().unwrap();
        victim.child.wait().unwrap();
        let killed = Instant::now();
        let r = wait_task(&up, &id, Duration::from_secs(10));
        let took = killed.elapsed();
        eprintln!(
            "{alone} killed: the task ended {took:?} later: {}",
            r["error"]
        );
        assert_eq!(r["state"], "failed", "{alone}: {r}");
        let why = r["error"].as_str().unwrap();
        assert!(
            why.contains(alone) && why.contains("stopped"),
            "{alone}: {why}"
        );
        assert!(took < Duration::from_secs(2), "{alone}: {took:?}");
        // With the service back, the next task takes the one run slot.
        let _back = Up::start(&["--services", alone, "--connect", &zenoh]);
        let next = post_task(&up, &json!({"seed": 3}));
        let r = wait_task(&up, &next, Duration::from_secs(120));
        assert_eq!(r["state"], "converged", "{alone}, then back: {r}");
    }
}

#[test]
fn an_outside_python_peer_replaying_screws_gaze_and_statuses_changes_nothing() {
    let _cores = common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let up = Up::start(&["--listen", &zenoh, "--http", "127.0.0.1:0"]);
    // Without an access list: the replays reach the sim, which must see
    // that they answer frames already past.
    let id = post_task(&up, &json!({"seed": 3}));
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/faults/replay.py");
    let replay = common::python()
        .args([script, &zenoh, &id, "10"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut result = wait_task(&up, &id, Duration::from_secs(180));
    let out = replay.wait_with_output().unwrap();
    assert!(out.status.success(), "the replaying peer failed");
    let put: u64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert!(put > 1000, "only {put} replays were put");
    // They reached the sim, which saw them for what they were.
    assert!(
        up.log().contains("ignored a command for frame"),
        "no replay reached the sim: {}",
        up.log()
    );
    result["recording"] = serde_json::Value::Null;
    assert_eq!(
        without_id(result),
        without_id(run_embedded(&["--seed", "3"])),
        "{put} replays changed the task"
    );
}
