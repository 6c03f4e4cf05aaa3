//! The HTTP API over real TCP: concurrency, live events, recordings, the
//! queue, the token, and schemathesis against the generated OpenAPI.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::time::Duration;

use serde_json::{Value, json};

use crate::common::{Up, get, http, post_task, run_embedded, wait_task, without_id};

/// A client for long answers (event streams, recordings).
fn patient() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(600)))
        .build()
        .into()
}

/// Reads a task's event stream to its end: (event name, data) in order.
fn events(up: &Up, id: &str) -> Vec<(String, Value)> {
    let mut r = patient()
        .get(&up.url(&format!("/api/v1/tasks/{id}/events")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let kind = r.headers().get("content-type").unwrap().to_str().unwrap();
    assert!(kind.starts_with("text/event-stream"), "{kind}");
    let (mut out, mut name) = (Vec::new(), String::new());
    for line in BufReader::new(r.body_mut().as_reader()).lines() {
        let line = line.unwrap();
        if let Some(n) = line.strip_prefix("event: ") {
            name = n.to_string();
        } else if let Some(data) = line.strip_prefix("data: ") {
            out.push((name.clone(), serde_json::from_str(data).unwrap()));
        }
    }
    out
}

/// The Python `mcap` reader's summary of a file: messages and the task id.
fn read_mcap(path: &std::path::Path) -> Value {
    let script = r#"
import json, sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
print(json.dumps({"messages": summary.statistics.message_count,
                  "task_id": meta["vservo.task"]["task_id"]}))
"#;
    crate::common::python_json(script, &[path.to_str().unwrap()])
}

#[test]
fn ten_concurrent_tasks_each_get_their_own_result_with_live_events_and_a_recording() {
    let _cores = crate::common::shared();
    let up = Up::local(&["--max-running", "10"]);
    // Five runs, each started twice, all at once: a mix-up between tasks
    // would show as a pair that differs, or differs from the embedded run.
    let runs = [
        ("hybrid", 1),
        ("eol", 2),
        ("ecl", 3),
        ("hybrid", 4),
        ("eol", 5),
    ];
    let ids: Vec<(usize, String)> = (0..10)
        .map(|i| {
            let (controller, seed) = runs[i % runs.len()];
            let body = json!({"controller": controller, "seed": seed});
            (i % runs.len(), post_task(&up, &body))
        })
        .collect();
    let (_, health) = get(&up.url("/api/v1/health"));
    assert_eq!(health["active"], 10, "{health}");
    // The first task's events, read while all ten run.
    let watched = ids[0].1.clone();
    let stream = std::thread::scope(|s| {
        let reader = s.spawn(|| events(&up, &watched));
        let (_, v) = get(&up.url(&format!("/api/v1/tasks/{watched}")));
        assert!(
            matches!(v["state"].as_str(), Some("queued" | "running")),
            "{v}"
        );
        reader.join().unwrap()
    });
    let results: Vec<(usize, Value)> = ids
        .iter()
        .map(|(run, id)| (*run, wait_task(&up, id, Duration::from_secs(600))))
        .collect();
    let mut by_run: HashMap<usize, Vec<Value>> = HashMap::new();
    for (run, mut r) in results {
        r["recording"] = Value::Null;
        by_run.entry(run).or_default().push(without_id(r));
    }
    for (run, (controller, seed)) in runs.iter().enumerate() {
        let mut embedded = without_id(run_embedded(&[
            "--controller",
            controller,
            "--seed",
            &seed.to_string(),
        ]));
        embedded["recording"] = Value::Null;
        for r in &by_run[&run] {
            assert_eq!(r, &embedded, "{controller} seed {seed}");
        }
        if *controller == "hybrid" {
            assert_eq!(embedded["state"], "converged", "{embedded}");
        }
    }

    // One `status` per control cycle in sim-time order, then the result.
    let (last, statuses) = stream.split_last().unwrap();
    assert_eq!(last.0, "result");
    assert_eq!(last.1["id"], watched.as_str());
    assert_eq!(last.1["state"], "converged");
    assert!(statuses.iter().all(|(name, _)| name == "status"));
    let frames: Vec<u64> = statuses
        .iter()
        .map(|(_, s)| s["frame"].as_u64().unwrap())
        .collect();
    assert!(frames.windows(2).all(|w| w[1] == w[0] + 1), "{frames:?}");
    assert_eq!(*frames.last().unwrap(), last.1["frames"].as_u64().unwrap());
    assert!(frames.len() > 100, "{} events", frames.len());
    for key in ["t", "e_t_mm", "e_theta_rad", "k1", "visible"] {
        assert!(!statuses[50].1[key].is_null(), "{key}: {}", statuses[50].1);
    }
    // A late subscriber gets the whole task again.
    assert_eq!(events(&up, &watched), stream);

    // The recording, downloaded, opens in the Python reader.
    let mut r = patient()
        .get(&up.url(&format!("/api/v1/tasks/{watched}/recording")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        r.headers().get("content-type").unwrap(),
        "application/octet-stream"
    );
    let bytes = r
        .body_mut()
        .with_config()
        .limit(1 << 30)
        .read_to_vec()
        .unwrap();
    let file = up.dir.join("downloaded.mcap");
    std::fs::write(&file, &bytes).unwrap();
    let summary = read_mcap(&file);
    assert_eq!(summary["task_id"], watched.as_str());
    assert!(summary["messages"].as_u64().unwrap() > 1000, "{summary}");
}

#[test]
fn the_queue_answers_429_when_full_and_mutations_need_the_token() {
    let token = "s3cret-token-of-this-test";
    let dir = std::env::temp_dir().join(format!("vservo-token-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let token_file = dir.join("token");
    std::fs::write(&token_file, format!("{token}\n")).unwrap();
    let up = Up::local(&[
        "--max-running",
        "1",
        "--queue",
        "1",
        "--token-file",
        token_file.to_str().unwrap(),
    ]);
    let agent = http();
    let post = |body: Value, bearer: Option<&str>| {
        let mut req = agent.post(&up.url("/api/v1/tasks"));
        if let Some(b) = bearer {
            req = req.header("authorization", &format!("Bearer {b}"));
        }
        let mut r = req.send_json(body).unwrap();
        let retry = r
            .headers()
            .get("retry-after")
            .map(|v| v.to_str().unwrap().to_string());
        (
            r.status().as_u16(),
            r.body_mut().read_json::<Value>().unwrap(),
            retry,
        )
    };
    for bearer in [None, Some("wrong-token-wrong-token")] {
        let (status, v, _) = post(json!({}), bearer);
        assert_eq!(status, 401, "{v}");
        assert_eq!(v["error"]["code"], "unauthorized");
        assert!(v["error"]["message"].as_str().unwrap().contains("Bearer"));
    }
    // Reading needs no token.
    assert_eq!(get(&up.url("/api/v1/tasks")).0, 200);
    let (s1, running, _) = post(json!({"clock": "realtime"}), Some(token));
    let (s2, waiting, _) = post(json!({"seed": 2}), Some(token));
    let (s3, full, retry) = post(json!({"seed": 3}), Some(token));
    assert_eq!((s1, s2, s3), (201, 201, 429), "{full}");
    assert_eq!(full["error"]["code"], "queue_full");
    assert_eq!(retry.as_deref(), Some("5"));
    let (running, waiting) = (
        running["id"].as_str().unwrap(),
        waiting["id"].as_str().unwrap(),
    );
    let (_, w) = get(&up.url(&format!("/api/v1/tasks/{waiting}")));
    assert_eq!(w["state"], "queued", "one runs at a time: {w}");
    // A running task's recording is not ready yet.
    let (status, v) = get(&up.url(&format!("/api/v1/tasks/{running}/recording")));
    assert_eq!(status, 409, "{v}");
    // The queued one is cancelled before it starts; then the running one.
    let delete = |id: &str, bearer: Option<&str>| {
        let mut req = agent.delete(&up.url(&format!("/api/v1/tasks/{id}")));
        if let Some(b) = bearer {
            req = req.header("authorization", &format!("Bearer {b}"));
        }
        req.call().unwrap().status().as_u16()
    };
    assert_eq!(delete(waiting, None), 401);
    assert_eq!(delete(waiting, Some(token)), 202);
    assert_eq!(
        get(&up.url(&format!("/api/v1/tasks/{waiting}"))).1["state"],
        "cancelled"
    );
    // Its event stream ends at once, with the result alone.
    let stream = events(&up, waiting);
    assert_eq!(stream.len(), 1, "{stream:?}");
    assert_eq!(stream[0].0, "result");
    assert_eq!(stream[0].1["state"], "cancelled");
    assert_eq!(delete(running, Some(token)), 202);
    assert_eq!(
        wait_task(&up, running, Duration::from_secs(30))["state"],
        "cancelled"
    );
    // Room again.
    let (status, _, _) = post(json!({"seed": 4}), Some(token));
    assert_eq!(status, 201);

    // No path reaches outside the recordings folder.
    for path in [
        "/api/v1/tasks/..%2F..%2Fetc%2Fpasswd/recording",
        "/api/v1/tasks/%2e%2e/recording",
        "/api/v1/tasks/a.mcap/recording",
    ] {
        let (status, v) = get(&up.url(path));
        assert_eq!(status, 400, "{path}: {v}");
    }
    assert_eq!(get(&up.url("/api/v1/tasks/..%2f/images/left")).0, 400);
    assert_eq!(
        get(&up.url(&format!("/api/v1/tasks/{running}/images/middle"))).0,
        400
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_api_refuses_to_serve_beyond_loopback_without_a_token() {
    let (ok, _, err) = crate::common::vservo(&["up", "--services", "api", "--http", "0.0.0.0:0"]);
    assert!(!ok);
    assert!(err.contains("--token-file"), "{err}");
}

#[test]
fn schemathesis_finds_no_server_error_and_no_answer_off_the_openapi_schema() {
    let _cores = crate::common::shared();
    let up = Up::local(&["--max-running", "2", "--queue", "2"]);
    let (status, doc) = get(&up.url("/api/v1/openapi.json"));
    assert_eq!(status, 200);
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    for path in [
        "/api/v1/health",
        "/api/v1/tasks",
        "/api/v1/tasks/{id}",
        "/api/v1/tasks/{id}/events",
        "/api/v1/tasks/{id}/recording",
        "/api/v1/openapi.json",
    ] {
        assert!(doc["paths"][path].is_object(), "{path} is not described");
    }
    let out = std::process::Command::new("schemathesis")
        .current_dir(&up.dir)
        .args([
            "run",
            &up.url("/api/v1/openapi.json"),
            "--checks",
            "not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance",
            "--max-examples",
            "12",
            "--generation-deterministic",
            "--request-timeout",
            "120",
        ])
        .env("NO_COLOR", "1")
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "schemathesis does not run ({e}): {} (or pip install schemathesis==4.32.5 into a venv on PATH)",
                crate::common::SETUP
            )
        });
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "schemathesis failed:\n{report}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(report.contains("passed"), "{report}");
}

#[test]
fn the_readme_python_client_runs_against_a_live_server() {
    let readme = include_str!("../../README.md");
    let section = readme.split("### A client in plain Python").nth(1).unwrap();
    let code = section
        .split("```python\n")
        .nth(1)
        .unwrap()
        .split("```")
        .next()
        .unwrap();
    let up = Up::local(&[]);
    let code = code.replace("http://127.0.0.1:8080", &up.url(""));
    let out = crate::common::python()
        .current_dir(&up.dir)
        .args(["-c", &code])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert!(lines.len() > 100, "one line per status: {stdout}");
    assert!(lines.last().unwrap().starts_with("converged "), "{stdout}");
    let (_, tasks) = get(&up.url("/api/v1/tasks"));
    let id = tasks[0]["id"].as_str().unwrap();
    assert_eq!(read_mcap(&up.dir.join(format!("{id}.mcap")))["task_id"], id);
}

#[test]
fn a_client_too_slow_with_its_headers_is_cut_off_and_one_too_slow_with_its_body_gets_408() {
    use std::io::{Read, Write};
    let up = Up::local(&["--header-timeout-s", "1", "--body-timeout-s", "1"]);
    let addr = up.url("").trim_start_matches("http://").to_string();
    // Headers begun and never finished.
    let mut slow = std::net::TcpStream::connect(&addr).unwrap();
    slow.write_all(b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        .unwrap();
    slow.set_read_timeout(Some(Duration::from_secs(8))).unwrap();
    let t0 = std::time::Instant::now();
    let mut answer = Vec::new();
    let _ = slow.read_to_end(&mut answer);
    let waited = t0.elapsed();
    assert!(
        waited >= Duration::from_millis(900) && waited < Duration::from_secs(5),
        "the connection lasted {waited:?}: {}",
        String::from_utf8_lossy(&answer)
    );
    // A body promised and not sent.
    let mut late = std::net::TcpStream::connect(&addr).unwrap();
    late.write_all(
        format!(
            "POST /api/v1/tasks HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n\
             Content-Length: 100\r\n\r\n{{\"seed\""
        )
        .as_bytes(),
    )
    .unwrap();
    late.set_read_timeout(Some(Duration::from_secs(8))).unwrap();
    let mut answer = [0u8; 512];
    let n = late.read(&mut answer).unwrap_or(0);
    let answer = String::from_utf8_lossy(&answer[..n]);
    assert!(answer.starts_with("HTTP/1.1 408"), "{answer}");
    assert!(answer.contains("body_timeout"), "{answer}");
    // The server still answers everyone else, and no task started.
    let (status, tasks) = crate::common::get(&up.url("/api/v1/tasks"));
    assert_eq!(status, 200);
    assert_eq!(tasks.as_array().map(Vec::len), Some(0), "{tasks}");
}

#[test]
fn past_the_connection_limit_a_client_waits_for_a_slot_and_is_then_served() {
    let up = Up::local(&["--max-connections", "2", "--header-timeout-s", "1"]);
    let addr = up.url("").trim_start_matches("http://").to_string();
    // Two clients that connect and say nothing hold both slots until the
    // header timeout cuts them off.
    let idle: Vec<_> = (0..2)
        .map(|_| std::net::TcpStream::connect(&addr).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    let t0 = std::time::Instant::now();
    let (status, _) = crate::common::get(&up.url("/api/v1/health"));
    let waited = t0.elapsed();
    assert_eq!(status, 200);
    assert!(
        waited >= Duration::from_millis(500) && waited < Duration::from_secs(5),
        "served after {waited:?}"
    );
    drop(idle);
}

#[test]
fn results_outlive_a_restart_are_retained_by_count_and_listed_in_pages() {
    let _cores = crate::common::shared();
    let dir = std::env::temp_dir().join(format!("vservo-kept-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let rec = dir.to_str().unwrap();
    let agent = http();
    let first = Up::local(&["--recordings", rec, "--max-running", "1"]);
    let a = post_task(&first, &json!({"seed": 1}));
    let b = post_task(&first, &json!({"seed": 2}));
    // b waits behind a, and is cancelled there.
    let r = agent
        .delete(&first.url(&format!("/api/v1/tasks/{b}")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    let a_result = wait_task(&first, &a, Duration::from_secs(180));
    assert_eq!(a_result["state"], "converged", "{a_result}");
    let (status, v) = get(&first.url(&format!("/api/v1/tasks/{a}/recording")));
    assert_eq!(status, 200, "{v}");
    // d runs when the process is killed.
    let d = post_task(&first, &json!({"seed": 3}));
    let started = std::time::Instant::now();
    while get(&first.url(&format!("/api/v1/tasks/{d}"))).1["state"] != "running" {
        assert!(started.elapsed() < Duration::from_secs(60), "d never ran");
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(first);
    // Files that are not results of this API are left alone.
    std::fs::write(dir.join("notes.json"), "hello").unwrap();
    let lying = get_json_file(&dir.join(format!("{a}.json")));
    std::fs::write(dir.join("tother.json"), lying.to_string()).unwrap();

    let second = Up::local(&["--recordings", rec, "--retain-tasks", "2"]);
    let (status, list) = get(&second.url("/api/v1/tasks"));
    assert_eq!(status, 200);
    let ids: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].as_str().unwrap())
        .collect();
    // Three were kept; the oldest to end (b, cancelled first) is retired.
    assert_eq!(ids, [d.as_str(), a.as_str()], "{list}");
    assert!(!dir.join(format!("{b}.json")).exists());
    assert!(dir.join("notes.json").exists() && dir.join("tother.json").exists());
    assert_eq!(
        list[1], a_result,
        "a's result, as it was before the restart"
    );
    assert_eq!(list[0]["state"], "failed");
    assert!(
        list[0]["error"]
            .as_str()
            .unwrap()
            .contains("stopped while the task was running"),
        "{}",
        list[0]
    );
    // Its recording is served after the restart.
    let mut r = patient()
        .get(&second.url(&format!("/api/v1/tasks/{a}/recording")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let bytes = r
        .body_mut()
        .with_config()
        .limit(1 << 30)
        .read_to_vec()
        .unwrap();
    assert!(bytes.starts_with(b"\x89MCAP0\r\n"));

    // Pages, newest first, each naming the next.
    let page = |q: &str| {
        let mut r = patient()
            .get(&second.url(&format!("/api/v1/tasks{q}")))
            .call()
            .unwrap();
        let link = r
            .headers()
            .get("link")
            .map(|v| v.to_str().unwrap().to_string());
        (
            r.status().as_u16(),
            r.body_mut().read_json::<Value>().unwrap(),
            link,
        )
    };
    let (s, one, link) = page("?limit=1");
    assert_eq!((s, one[0]["id"].as_str()), (200, Some(d.as_str())));
    let link = link.expect("a next page");
    assert_eq!(
        link,
        format!("</api/v1/tasks?limit=1&before={d}>; rel=\"next\"")
    );
    let (s, two, link) = page(&format!("?limit=1&before={d}"));
    assert_eq!(
        (s, two[0]["id"].as_str(), link),
        (200, Some(a.as_str()), None)
    );
    for (q, code) in [
        ("?limit=0", 400),
        ("?limit=1001", 400),
        ("?limit=x", 400),
        ("?before=../x", 400),
        ("?before=tnone", 404),
        ("?sort=up", 400),
    ] {
        let (s, v, _) = page(q);
        assert_eq!(s, code, "{q}: {v}");
        assert!(v["error"]["message"].is_string(), "{q}: {v}");
    }
    drop(second);
    let _ = std::fs::remove_dir_all(&dir);
}

fn get_json_file(path: &std::path::Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}
