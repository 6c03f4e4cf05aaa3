//! Stack tier: `vservo up` processes that share nothing but Zenoh over TCP on
//! loopback, driven through the HTTP API over real TCP.

mod api;
#[path = "../common/mod.rs"]
mod common;
mod dashboard;
mod foxglove;
mod robot;
mod ros2;

use std::time::Duration;

use common::{Up, free_port, get, http, post_task, run_embedded, wait_task, without_id};
use serde_json::{Value, json};

#[test]
fn a_stack_split_over_two_processes_gives_the_embedded_result() {
    let _cores = crate::common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let _sensing = Up::start(&["--services", "sim,vision", "--listen", &zenoh]);
    let rest = Up::start(&[
        "--services",
        "fusion,control,supervisor,record,api",
        "--connect",
        &zenoh,
        "--http",
        "127.0.0.1:0",
    ]);
    let (status, health) = get(&rest.url("/api/v1/health"));
    assert_eq!(status, 200);
    assert_eq!(health["status"], "ok");
    for (controller, seed) in [("hybrid", 3), ("eol", 4)] {
        let id = post_task(
            &rest,
            &json!({"controller": controller, "scenario": {"preset": "table1"}, "seed": seed}),
        );
        let mut split = wait_task(&rest, &id, Duration::from_secs(120));
        let embedded = run_embedded(&["--controller", controller, "--seed", &seed.to_string()]);
        // EOL settles on its belief while the cameras measure it off.
        let expected = if controller == "eol" {
            "failed"
        } else {
            "converged"
        };
        assert_eq!(split["state"], expected, "{split}");
        // The API records every task, into `vservo up`'s recordings folder.
        let recording = split["recording"].as_str().unwrap().to_string();
        assert!(
            recording.ends_with(&format!("recordings/{id}.mcap")),
            "{recording}"
        );
        split["recording"] = Value::Null;
        assert_eq!(without_id(split), without_id(embedded));
    }
}

#[test]
fn task_life_cycle_through_the_api() {
    let up = Up::local(&[]);
    let first = post_task(&up, &json!({}));
    // A full scenario object; its missing fields take the table1 values.
    let second = post_task(
        &up,
        &json!({"controller": "ecl", "seed": 2, "scenario": {"camera_error": {"baseline_scale": 1.0}}}),
    );
    let (status, list) = get(&up.url("/api/v1/tasks"));
    assert_eq!(status, 200);
    let ids: Vec<&str> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, [second.as_str(), first.as_str()], "newest first");
    let a = wait_task(&up, &first, Duration::from_secs(120));
    let b = wait_task(&up, &second, Duration::from_secs(120));
    assert_eq!(a["state"], "converged", "{a}");
    assert_eq!(a["controller"], "hybrid");
    assert!(a["true_e_t_mm"].as_f64().unwrap() < 5.4, "{a}");
    assert_eq!(b["state"], "converged", "{b}");
    // With calibrated cameras ECL has no bias left to show.
    assert!(b["true_e_t_mm"].as_f64().unwrap() < 5.4, "{b}");

    // A realtime task runs on the wall clock: it is live while it runs, and
    // a cancel stops it.
    let rt = post_task(&up, &json!({"clock": "realtime"}));
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    loop {
        let (_, v) = get(&up.url(&format!("/api/v1/tasks/{rt}")));
        if v["state"] == "running" && v["frames"].as_u64().unwrap() >= 10 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "{v}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut r = http()
        .delete(&up.url(&format!("/api/v1/tasks/{rt}")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 202);
    let _: Value = r.body_mut().read_json().unwrap();
    let end = wait_task(&up, &rt, Duration::from_secs(10));
    assert_eq!(end["state"], "cancelled", "{end}");
    // Cancelling what has ended is a conflict, not a crash.
    let r = http()
        .delete(&up.url(&format!("/api/v1/tasks/{rt}")))
        .call()
        .unwrap();
    assert_eq!(r.status().as_u16(), 409);
}

#[test]
fn malformed_requests_get_the_right_4xx_and_a_readable_error() {
    let up = Up::local(&["--services", "api"]);
    let agent = http();
    let post = |body: &str, content_type: &str| {
        let mut r = agent
            .post(&up.url("/api/v1/tasks"))
            .header("content-type", content_type)
            .send(body)
            .unwrap();
        let status = r.status().as_u16();
        (status, r.body_mut().read_json::<Value>().unwrap())
    };
    let json_type = "application/json";
    let big = format!("{{\"seed\": 1, \"pad\": \"{}\"}}", "x".repeat(300 * 1024));
    let cases: Vec<(&str, &str, u16, &str)> = vec![
        ("{", json_type, 400, "not valid JSON"),
        ("[1, 2]", json_type, 400, "JSON object"),
        (r#"{"controller": "pid"}"#, json_type, 400, "controller"),
        (r#"{"seed": -3}"#, json_type, 400, "seed"),
        (r#"{"seed": 1.5}"#, json_type, 400, "seed"),
        (r#"{"clock": "fast"}"#, json_type, 400, "clock"),
        (r#"{"colour": "red"}"#, json_type, 400, "colour"),
        (r#"{"scenario": "table1"}"#, json_type, 400, "scenario"),
        (
            r#"{"scenario": {"preset": "moon"}}"#,
            json_type,
            400,
            "moon",
        ),
        (
            r#"{"scenario": {"preset": "table1", "seed": 2}}"#,
            json_type,
            400,
            "preset",
        ),
        (
            r#"{"scenario": {"camera_error": {"baseline_scale": 0}}}"#,
            json_type,
            422,
            "camera_error.baseline_scale",
        ),
        (
            r#"{"scenario": {"max_time_s": 1e9}}"#,
            json_type,
            422,
            "max_time_s",
        ),
        (r#"{"scenario": {"wind": 3}}"#, json_type, 422, "wind"),
        (
            r#"{"control": {"max_speed_m_s": 5}}"#,
            json_type,
            422,
            "control.max_speed_m_s",
        ),
        (
            r#"{"filter": {"initial_sigma": [1, 1, 1, 1, 1, 1, -1]}}"#,
            json_type,
            422,
            "filter.initial_sigma[6]",
        ),
        (r#"{"control": {"gain": 2}}"#, json_type, 400, "gain"),
        (r#"{"filter": []}"#, json_type, 400, "filter"),
        (r#"{"calibration": {}}"#, json_type, 400, "calibration"),
        (
            r#"{"calibration": {"cameras": 1}}"#,
            json_type,
            400,
            "calibration.cameras",
        ),
        (r#"{"seed": 1}"#, "text/plain", 415, "JSON"),
        (&big, json_type, 413, "bytes"),
    ];
    // A whole calibration with one value no head has: 422 naming it.
    let printed = std::process::Command::new(env!("CARGO_BIN_EXE_vservo"))
        .arg("calibration")
        .output()
        .unwrap();
    let mut calibration: Value = serde_json::from_slice(&printed.stdout).unwrap();
    calibration["cameras"]["half_baseline_m"] = 5.0.into();
    let wrong = serde_json::json!({ "calibration": calibration }).to_string();
    let mut cases = cases;
    cases.push((
        &wrong,
        json_type,
        422,
        "calibration.cameras.half_baseline_m",
    ));
    for (body, ct, want, mentions) in &cases {
        let (status, v) = post(body, ct);
        let short = &body[..body.len().min(60)];
        assert_eq!(status, *want, "{short}: {v}");
        let message = v["error"]["message"].as_str().unwrap_or_default();
        assert!(v["error"]["code"].is_string(), "{short}: {v}");
        assert!(message.contains(mentions), "{short}: {message}");
    }
    for (method, path, want) in [
        ("GET", "/api/v1/tasks/nosuchtask", 404),
        ("GET", "/api/v1/tasks/bad%20id", 400),
        ("DELETE", "/api/v1/tasks/nosuchtask", 404),
        ("PUT", "/api/v1/tasks", 405),
        ("GET", "/api/v2/everything", 404),
    ] {
        let req = ureq::http::Request::builder()
            .method(method)
            .uri(up.url(path))
            .body(())
            .unwrap();
        let mut r = agent.run(req).unwrap();
        assert_eq!(r.status().as_u16(), want, "{method} {path}");
        let v: Value = r.body_mut().read_json().unwrap();
        assert!(v["error"]["message"].is_string(), "{method} {path}: {v}");
    }
    // What a hostile page can send: a cross-site POST (with and without a
    // JSON type; `fetch` with a Blob body sends none) and a DNS-rebound Host.
    let authority = up.url("").trim_start_matches("http://").to_string();
    for (request, want, code) in [
        (
            format!(
                "POST /api/v1/tasks HTTP/1.1\r\nHost: {authority}\r\nOrigin: http://evil.example\r\nContent-Type: application/json\r\nContent-Length: 2\r\nConnection: close\r\n\r\n{{}}"
            ),
            403,
            "forbidden_origin",
        ),
        (
            format!(
                "POST /api/v1/tasks HTTP/1.1\r\nHost: {authority}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
            ),
            415,
            "unsupported_media_type",
        ),
        (
            format!(
                "DELETE /api/v1/tasks/x HTTP/1.1\r\nHost: {authority}\r\nOrigin: null\r\nConnection: close\r\n\r\n"
            ),
            403,
            "forbidden_origin",
        ),
        (
            "GET /api/v1/tasks HTTP/1.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n"
                .to_string(),
            403,
            "forbidden_host",
        ),
    ] {
        use std::io::{Read, Write};
        let mut tcp = std::net::TcpStream::connect(&authority).unwrap();
        tcp.write_all(request.as_bytes()).unwrap();
        let mut answer = String::new();
        tcp.read_to_string(&mut answer).unwrap();
        let status: u16 = answer.split(' ').nth(1).unwrap().parse().unwrap();
        assert_eq!(status, want, "{request}\n{answer}");
        assert!(answer.contains(code), "{answer}");
    }
    // Nothing was started, and the server is still up.
    let (status, list) = get(&up.url("/api/v1/tasks"));
    assert_eq!((status, list), (200, json!([])));
}

#[test]
fn a_realtime_task_at_25_hz_is_recorded_without_a_lost_frame() {
    let _cores = crate::common::exclusive();
    let up = Up::local(&[]);
    let id = post_task(&up, &json!({"clock": "realtime", "seed": 6}));
    let r = wait_task(&up, &id, Duration::from_secs(60));
    assert_eq!(r["state"], "converged", "{r}");
    let path = up.dir.join(r["recording"].as_str().unwrap());
    // The recorder finishes its file just after the result.
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let script = r#"
import json, sys
from mcap.reader import make_reader
frames = {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    if reader.get_summary() is None:
        sys.exit("not finished yet")
    for schema, channel, message in reader.iter_messages():
        key = channel.topic.split("/", 2)[-1]
        if key.startswith("sim/image/"):
            frame = int.from_bytes(message.data[:4], "little")
            frame = json.loads(message.data[4:4 + frame])["frame"]
        elif channel.message_encoding == "json" and key in ("sim/truth", "fusion/estimate", "control/screw"):
            frame = json.loads(message.data)["frame"]
        else:
            continue
        frames.setdefault(key, []).append(frame)
print(json.dumps(frames))
"#;
    let frames: Value = loop {
        let out = crate::common::python()
            .args(["-c", script, path.to_str().unwrap()])
            .output()
            .unwrap();
        if out.status.success() {
            break serde_json::from_slice(&out.stdout).unwrap();
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    let truth: Vec<u64> = serde_json::from_value(frames["sim/truth"].clone()).unwrap();
    let (first, last) = (truth[0], *truth.last().unwrap());
    // The sim ticks on until the final status reaches it.
    let frames_done = r["frames"].as_u64().unwrap();
    assert!(
        (frames_done..frames_done + 5).contains(&last),
        "{last} after {frames_done}"
    );
    let every: Vec<u64> = (first..=last).collect();
    assert_eq!(truth, every, "ground truth of every tick, in order");
    for key in ["sim/image/left", "sim/image/right"] {
        let got: Vec<u64> = serde_json::from_value(frames[key].clone()).unwrap();
        assert_eq!(
            got, every,
            "{key}: both full-resolution images of every tick"
        );
    }
    // Each frame's estimate and screw reached the recorder too.
    for key in ["fusion/estimate", "control/screw"] {
        let got = frames[key].as_array().unwrap().len() as u64;
        assert!(
            got + 2 >= every.len() as u64,
            "{key}: {got} of {}",
            every.len()
        );
    }
}
