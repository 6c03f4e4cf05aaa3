//! Service tier: whole servo tasks on the embedded stack (every service in
//! one `vservo run` process, talking over Zenoh), judged by their results.

#[path = "../common/mod.rs"]
mod common;
mod experiment;

use std::time::{Duration, Instant};

use common::{Up, VSERVO, free_port, post_task, run_embedded, wait_task, without_id, zenoh_to};
use serde_json::Value;
use vservo_bus::Inbox;
use vservo_schemas::keys::task_of;
use vservo_schemas::messages::{Gating, Status};

fn f(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} in {v}"))
}

#[test]
fn table1_hybrid_beats_the_paper_and_both_baselines() {
    let hybrid = run_embedded(&[
        "--controller",
        "hybrid",
        "--scenario",
        "table1",
        "--seed",
        "1",
    ]);
    let ecl = run_embedded(&["--controller", "ecl", "--scenario", "table1", "--seed", "1"]);
    let eol = run_embedded(&["--controller", "eol", "--scenario", "table1", "--seed", "1"]);
    eprintln!("hybrid {hybrid}\necl {ecl}\neol {eol}");
    assert_eq!(hybrid["state"], "converged", "{hybrid}");
    assert_eq!(hybrid["measured_by"], "stereo", "{hybrid}");
    assert!(f(&hybrid, "sim_time_s") < 15.0, "{hybrid}");
    // EOL settles on its own belief, 25 mm off; the cameras measure that, so
    // it does not get to say converged.
    assert_eq!(eol["state"], "failed", "{eol}");
    assert!(
        eol["error"]
            .as_str()
            .unwrap()
            .contains("the cameras measure"),
        "{eol}"
    );
    // ECL's rigid model explains no image of the mis-calibrated rig: it
    // settles at eq. 14's bias and its innovations doubt it (README, Table
    // I). Whatever it does, it is not converged without a reason.
    assert!(
        ecl["state"] == "converged" && f(&ecl, "true_e_t_mm") < 5.0
            || ecl["state"] != "converged" && ecl["error"].is_string(),
        "{ecl}"
    );
    // Table I: the paper's hybrid reached 5.4 mm and 0.11 rad.
    assert!(f(&hybrid, "true_e_t_mm") < 5.4, "{hybrid}");
    assert!(f(&hybrid, "true_e_theta_rad") < 0.11, "{hybrid}");
    assert!(f(&hybrid, "e_t_mm") < 5.4, "{hybrid}");
    // table1's cameras are calibrated with a 5 % short baseline and a verge
    // offset: K1 must absorb them, ECL and EOL carry the error.
    let k1 = f(&hybrid, "k1");
    assert!((0.8..0.97).contains(&k1), "K1 {k1}");
    assert!(ecl["k1"].is_null() && eol["k1"].is_null());
    for base in [&ecl, &eol] {
        assert!(
            f(base, "true_e_t_mm") > 5.0 * f(&hybrid, "true_e_t_mm"),
            "hybrid {hybrid} against {base}"
        );
    }
    // EOL's error is measured by the cameras, not taken from its own belief.
    assert!(f(&eol, "e_t_mm") > 10.0, "{eol}");
}

#[test]
fn occlusion_hybrid_servos_on_kinematics_until_the_gripper_is_seen() {
    let r = run_embedded(&["--scenario", "occlusion", "--seed", "1"]);
    eprintln!("{r}");
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 5.4, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.11, "{r}");
    // It started out of view, so it found the gripper by moving on kinematics.
    assert!(f(&r, "sim_time_s") > 2.0, "{r}");
    // ECL cannot start without the gripper in view, and says so.
    let ecl = run_embedded(&["--scenario", "occlusion", "--controller", "ecl"]);
    assert_eq!(ecl["state"], "failed", "{ecl}");
    assert!(ecl["error"].as_str().unwrap().contains("in view"), "{ecl}");
}

#[test]
fn the_same_seed_gives_bit_identical_results() {
    let args = ["--controller", "hybrid", "--seed", "7"];
    let a = without_id(run_embedded(&args));
    let b = without_id(run_embedded(&args));
    assert_eq!(a, b);
    // Another seed changes the noise, so the figures differ.
    let c = without_id(run_embedded(&["--controller", "hybrid", "--seed", "8"]));
    assert_ne!(a["e_t_mm"], c["e_t_mm"]);
}

#[test]
fn settings_files_reach_the_controller_and_the_filter() {
    let dir = std::env::temp_dir().join(format!("vservo-settings-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = |name: &str, text: &str| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path.display().to_string()
    };
    let (empty, loose, one_step, bad) = (
        file("empty.json", "{}"),
        file("loose.json", r#"{"done_m": 0.004, "settle_frames": 3}"#),
        file("one-step.json", r#"{"max_iterations": 1}"#),
        file("bad.json", r#"{"k_rotation": -1}"#),
    );
    let base = ["--seed", "1"];
    let plain = without_id(run_embedded(&base));
    // Defaults written out are the defaults: bit-identical.
    let with = |flag: &str, path: &str| {
        let mut args = base.to_vec();
        args.extend([flag, path]);
        without_id(run_embedded(&args))
    };
    assert_eq!(with("--control", &empty), plain);
    assert_eq!(with("--filter", &empty), plain);
    // A looser termination ends the task sooner; one Gauss-Newton step
    // changes the estimates.
    let sooner = with("--control", &loose);
    assert_eq!(sooner["state"], "converged", "{sooner}");
    assert!(
        sooner["frames"].as_u64() < plain["frames"].as_u64(),
        "{sooner} against {plain}"
    );
    let stepped = with("--filter", &one_step);
    assert_ne!(stepped["k1"], plain["k1"], "{stepped}");
    // A bad value is refused by name before anything runs.
    let out = std::process::Command::new(VSERVO)
        .args(["run", "--control", &bad])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("k_rotation"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn occlusion_frames_on_kinematics_alone_close_the_gap_and_freeze_k1() {
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let up = Up::start(&["--listen", &zenoh, "--http", "127.0.0.1:0"]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    let session = rt.block_on(zenoh_to(&zenoh));
    let mut inbox = rt
        .block_on(Inbox::subscribe(&session, &["vservo/*/status"]))
        .unwrap();
    let id = post_task(
        &up,
        &serde_json::json!({"scenario": {"preset": "occlusion"}}),
    );
    let mut statuses: Vec<Status> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        let Some(msg) = rt.block_on(inbox.next(Duration::from_millis(500))) else {
            continue;
        };
        if task_of(&msg.key) != Some(id.as_str()) {
            continue;
        }
        let s: Status = msg.decode().unwrap();
        let end = s.state.is_final();
        statuses.push(s);
        if end {
            break;
        }
    }
    let r = wait_task(&up, &id, Duration::from_secs(10));
    assert_eq!(r["state"], "converged", "{r}");
    // While no camera sees the gripper the filter runs on the kinematics,
    // and the controller keeps closing the gap.
    let blind: Vec<&Status> = statuses
        .iter()
        .filter(|s| s.gating == Gating::Kinematic)
        .collect();
    assert!(
        blind.len() >= 15,
        "{} frames on kinematics alone",
        blind.len()
    );
    let (first, last) = (blind[0], blind[blind.len() - 1]);
    let closed = first.true_e_t_mm.unwrap() - last.true_e_t_mm.unwrap();
    eprintln!(
        "{} frames on kinematics ({:.2} to {:.2} s), true e_T {:.1} -> {:.1} mm",
        blind.len(),
        first.t,
        last.t,
        first.true_e_t_mm.unwrap(),
        last.true_e_t_mm.unwrap()
    );
    assert!(closed > 50.0, "moved only {closed:.1} mm on kinematics");
    // From 6 s the left image is occluded: one camera at most, K1 frozen.
    let after: Vec<&Status> = statuses.iter().filter(|s| s.t > 6.2).collect();
    assert!(
        after.iter().all(|s| s.gating != Gating::Stereo),
        "stereo after 6 s"
    );
    let k1: Vec<f64> = after.iter().filter_map(|s| s.k1).collect();
    assert!(
        k1.len() > 10 && k1.iter().all(|k| *k == k1[0]),
        "K1 moved: {k1:?}"
    );
}

/// The Python `mcap` package's view of a recording: the summary's channels
/// with schema and count, the metadata, whether every message decodes as
/// JSON of its schema's name, and the top-level fields of each protobuf
/// channel's first message (decoded by hand: number -> int, or the length of
/// bytes, or a short string).
const READ_BACK: &str = r#"
import json, struct, sys
from mcap.reader import make_reader

def varint(b, i):
    v = s = 0
    while True:
        v |= (b[i] & 0x7F) << s
        s += 7
        i += 1
        if b[i - 1] < 0x80:
            return v, i

def fields(b):
    out, i = {}, 0
    while i < len(b):
        key, i = varint(b, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = varint(b, i)
        elif wire == 5:
            v, i = struct.unpack_from("<I", b, i)[0], i + 4
        elif wire == 1:
            v, i = struct.unpack_from("<d", b, i)[0], i + 8
        elif wire == 2:
            n, i = varint(b, i)
            raw, i = bytes(b[i:i + n]), i + n
            v = raw.decode() if n < 32 and raw.isascii() else n
        else:
            raise ValueError("wire type %d" % wire)
        out.setdefault(str(num), v)
    return out
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    channels = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        key = ch.topic.split("/", 2)[2] if ch.topic.startswith("vservo/") else ch.topic
        channels[key] = {
            "encoding": ch.message_encoding,
            "schema": schema.name if schema else None,
            "schema_encoding": schema.encoding if schema else None,
            "count": summary.statistics.channel_message_counts.get(cid, 0),
        }
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    counted, last_seq, ordered, first = 0, {}, True, {}
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        counted += 1
        if channel.message_encoding == "protobuf" and channel.topic not in first:
            first[channel.topic] = fields(message.data)
        if message.sequence <= last_seq.get(channel.id, -1):
            ordered = False
        last_seq[channel.id] = message.sequence
        if channel.message_encoding == "json":
            json.loads(message.data)
print(json.dumps({"channels": channels, "metadata": metadata, "first": first,
                  "messages": summary.statistics.message_count, "counted": counted,
                  "chunks": summary.statistics.chunk_count, "sequences_ordered": ordered}))
"#;

#[test]
fn a_recording_holds_every_message_and_the_python_mcap_reader_agrees() {
    let dir = std::env::temp_dir().join(format!("vservo-rec-{}", std::process::id()));
    let path = dir.join("table1.mcap");
    let r = run_embedded(&["--seed", "2", "--record", path.to_str().unwrap()]);
    assert_eq!(r["recording"], path.to_str().unwrap());
    let out = crate::common::python()
        .args(["-c", READ_BACK, path.to_str().unwrap()])
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "the mcap reader failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let ch = &v["channels"];
    assert_eq!(
        v["messages"], v["counted"],
        "the summary's count is the file's"
    );
    assert_eq!(v["sequences_ordered"], true);
    assert!(v["chunks"].as_u64().unwrap() >= 2, "{v}");
    // One of each per frame, from the first frame after the initialisation to the last.
    let frames = r["frames"].as_u64().unwrap();
    let init_frames = ch["vision/init"]["count"].as_u64().unwrap();
    assert_eq!(init_frames, 1);
    let per_frame = ch["sim/truth"]["count"].as_u64().unwrap();
    assert!(
        per_frame > 100 && per_frame <= frames,
        "{per_frame} of {frames}"
    );
    for key in [
        "sim/image/left",
        "sim/image/right",
        "sim/kinematics",
        "vision/leds/left",
        "vision/leds/right",
        "vision/object",
        "fusion/estimate",
        "control/screw",
        "control/head",
        "status",
    ] {
        assert_eq!(ch[key]["count"].as_u64(), Some(per_frame), "{key}: {v}");
    }
    for (key, schema) in [
        ("task", "vservo.TaskSpec"),
        ("fusion/estimate", "vservo.Estimate"),
        ("status", "vservo.Status"),
        ("result", "vservo.TaskResult"),
    ] {
        assert_eq!(ch[key]["schema"], schema, "{key}");
        assert_eq!(ch[key]["schema_encoding"], "jsonschema", "{key}");
        assert_eq!(ch[key]["encoding"], "json", "{key}");
    }
    assert_eq!(ch["result"]["count"], 1);
    // Foxglove's 3D panel: true frames from ground truth, C/L/R from each left
    // image's gaze, the estimated E and B from each estimate.
    assert_eq!(ch["/tf"]["schema"], "foxglove.FrameTransforms");
    assert_eq!(ch["/tf"]["encoding"], "protobuf");
    assert_eq!(ch["/tf"]["count"].as_u64(), Some(3 * per_frame));
    // And what it draws beside them: the gripper's LEDs and body on the true
    // E and the markers, from ground truth; the LEDs on the estimated E.
    assert_eq!(ch["/scene"]["schema"], "foxglove.SceneUpdate");
    assert_eq!(ch["/scene"]["count"].as_u64(), Some(2 * per_frame));
    assert_eq!(ch["sim/image/left"]["encoding"], "vservo.image");
    // Foxglove's Image panel: each camera's pixels, its detected LEDs and its
    // calibration, once per frame, as the well-known protobuf schemas.
    for side in ["left", "right"] {
        for (what, schema) in [
            ("image", "foxglove.RawImage"),
            ("leds", "foxglove.ImageAnnotations"),
            ("calibration", "foxglove.CameraCalibration"),
        ] {
            let c = &ch[format!("/camera/{side}/{what}")];
            assert_eq!(c["schema"], schema, "{side} {what}: {v}");
            assert_eq!(c["schema_encoding"], "protobuf");
            assert_eq!(c["encoding"], "protobuf");
            assert_eq!(c["count"].as_u64(), Some(per_frame), "{side} {what}");
        }
        // RawImage: 2 width, 3 height (fixed32), 4 encoding, 5 step, 6 data, 7 frame.
        let image = &v["first"][format!("/camera/{side}/image")];
        assert_eq!(image["2"], 384);
        assert_eq!(image["3"], 288);
        assert_eq!(image["4"], "rgb8");
        assert_eq!(image["5"], 3 * 384);
        assert_eq!(image["6"], 3 * 384 * 288);
        assert_eq!(image["7"], if side == "left" { "L" } else { "R" });
        // The first frame after the initialisation sees LEDs: circles (field 1).
        let leds = &v["first"][format!("/camera/{side}/leds")];
        assert!(leds["1"].as_u64().unwrap() > 0, "{leds}");
    }
    assert_eq!(ch["/status"]["count"], ch["status"]["count"]);
    layout_shows_only_what_a_recording_holds(ch);
    let meta = &v["metadata"]["vservo.task"];
    assert_eq!(meta["task_id"], r["id"]);
    assert_eq!(meta["seed"], "2");
    assert_eq!(meta["controller"], "hybrid");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every topic the Foxglove layout in `dashboards/` opens is a channel of a
/// recording, of a schema its panel draws, and every plotted field is in
/// that schema.
fn layout_shows_only_what_a_recording_holds(channels: &Value) {
    let root = env!("CARGO_MANIFEST_DIR");
    let layout: Value = serde_json::from_str(
        &std::fs::read_to_string(format!("{root}/dashboards/vservo.foxglove.json")).unwrap(),
    )
    .unwrap();
    let schema_of = |topic: &str| channels[topic]["schema"].as_str().map(str::to_string);
    let mut plotted = 0;
    for (id, panel) in layout["configById"].as_object().unwrap() {
        let mode = &panel["imageMode"];
        if let Some(topic) = mode["imageTopic"].as_str() {
            assert_eq!(
                schema_of(topic).as_deref(),
                Some("foxglove.RawImage"),
                "{id}"
            );
            let calibration = mode["calibrationTopic"].as_str().unwrap();
            assert_eq!(
                schema_of(calibration).as_deref(),
                Some("foxglove.CameraCalibration"),
                "{id}"
            );
            for topic in mode["annotations"].as_object().unwrap().keys() {
                assert_eq!(
                    schema_of(topic).as_deref(),
                    Some("foxglove.ImageAnnotations"),
                    "{id}"
                );
            }
        }
        for path in panel["paths"].as_array().into_iter().flatten() {
            let path = path["value"].as_str().unwrap();
            let (topic, field) = path.split_once('.').unwrap();
            let field = field.split('[').next().unwrap();
            let schema = schema_of(topic).unwrap_or_else(|| panic!("{id}: no channel {topic}"));
            let doc: Value = serde_json::from_str(
                &std::fs::read_to_string(format!("{root}/schemas/json/{schema}.schema.json"))
                    .unwrap(),
            )
            .unwrap();
            assert!(
                doc["properties"].get(field).is_some(),
                "{id}: {schema} has no {field}"
            );
            plotted += 1;
        }
        for topic in panel["topics"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|t| t.0)
        {
            assert!(schema_of(topic).is_some(), "{id}: no channel {topic}");
        }
    }
    assert_eq!(
        plotted, 7,
        "e_T, e_θ (true and measured), K1, LEDs left and right"
    );
}

fn analyze(args: &[&str]) -> (bool, String, String) {
    common::vservo(&[&["analyze"], args].concat())
}

#[test]
fn analyze_recomputes_the_live_result_and_reads_what_a_cut_file_kept() {
    let dir = std::env::temp_dir().join(format!("vservo-analyze-{}", std::process::id()));
    let path = dir.join("eol.mcap");
    let live = run_embedded(&[
        "--controller",
        "eol",
        "--seed",
        "3",
        "--record",
        path.to_str().unwrap(),
    ]);
    let (csv, plots) = (dir.join("csv"), dir.join("plots"));
    let (ok, out, err) = analyze(&[
        path.to_str().unwrap(),
        "--json",
        "--csv",
        csv.to_str().unwrap(),
        "--plot",
        plots.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let doc: Value = serde_json::from_str(&out).unwrap();
    let task = &doc["tasks"][0];
    for key in ["e_t_mm", "e_theta_rad", "true_e_t_mm", "true_e_theta_rad"] {
        assert_eq!(task[key], live[key], "{key}: {task}");
    }
    assert_eq!(task["matches_live"], true);
    // EOL settles 20 mm off and the cameras say so: the task failed, so it
    // has no convergence time.
    assert_eq!(task["state"], live["state"]);
    let converged = live["state"] == "converged";
    assert_eq!(
        task["convergence_time_s"],
        if converged {
            live["sim_time_s"].clone()
        } else {
            Value::Null
        },
        "{task}"
    );
    assert!(
        task["visibility"]["both_ge3"].as_f64().unwrap() > 0.5,
        "{task}"
    );
    let id = live["id"].as_str().unwrap();
    let series = std::fs::read_to_string(csv.join(format!("{id}.csv"))).unwrap();
    assert_eq!(
        series.lines().count() as u64,
        task["frames"].as_u64().unwrap() + 1
    );
    let svg = std::fs::read_to_string(plots.join(format!("{id}.svg"))).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("polyline"),
        "not a plot"
    );

    // Cut at an arbitrary byte: the complete chunks still analyse, with a warning.
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 5 + 17]).unwrap();
    let (ok, out, err) = analyze(&[cut.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    assert!(
        err.contains("warning") && err.contains("ends early"),
        "{err}"
    );
    let part: Value = serde_json::from_str(&out).unwrap();
    let kept = part["tasks"][0]["frames"].as_u64().unwrap();
    assert!(
        kept > 10 && kept < task["frames"].as_u64().unwrap(),
        "{kept} frames"
    );
    assert!(
        part["tasks"][0]["matches_live"].is_null(),
        "the result was cut off"
    );

    // Not MCAP at all: one clear line, non-zero exit.
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"this is not a recording").unwrap();
    let (ok, _, err) = analyze(&[junk.to_str().unwrap()]);
    assert!(!ok && err.contains("not an MCAP file"), "{err}");
    // A chunk that claims a terabyte, in 81 bytes: refused in one line, and
    // nothing is allocated for it (an allocation that size would abort).
    let crafted = dir.join("crafted.mcap");
    let mut bytes = b"\x89MCAP0\r\n".to_vec();
    bytes.push(0x06);
    bytes.extend_from_slice(&(1u64 << 40).to_le_bytes());
    bytes.extend_from_slice(&[0u8; 64]);
    std::fs::write(&crafted, &bytes).unwrap();
    let (ok, _, err) = analyze(&[crafted.to_str().unwrap()]);
    assert!(!ok && err.contains("holds no vservo task"), "{err}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_reproduces_the_recorded_estimates_bit_for_bit_and_can_play_ecl() {
    let dir = std::env::temp_dir().join(format!("vservo-replay-{}", std::process::id()));
    let path = dir.join("hybrid.mcap");
    run_embedded(&["--seed", "4", "--record", path.to_str().unwrap()]);
    let replay = |args: &[&str]| -> Value {
        let (ok, out, err) =
            common::vservo(&[&["replay", path.to_str().unwrap()], args, &["--json"]].concat());
        assert!(ok, "{err}");
        serde_json::from_str(&out).unwrap()
    };
    let same = replay(&[]);
    assert_eq!(same["identical"], true, "{same}");
    assert_eq!(same["first_difference_frame"], Value::Null);
    assert!(same["estimates"].as_u64().unwrap() > 100);
    assert_eq!(same["estimates"], same["recorded_estimates"]);
    assert!(same["final"]["k1"].as_f64().is_some());

    let out = dir.join("ecl.mcap");
    let ecl = replay(&["--controller", "ecl", "--out", out.to_str().unwrap()]);
    assert_eq!(ecl["controller"], "ecl");
    assert_eq!(ecl["recorded_controller"], "hybrid");
    assert_eq!(ecl["identical"], Value::Null);
    assert_eq!(ecl["final"]["k1"], Value::Null, "ECL has no scale");
    assert_eq!(ecl["estimates"], same["estimates"]);
    // ECL, fitting a rigid model to a mis-calibrated rig, ends elsewhere.
    let p = |v: &Value, k: &str| v["final"]["w_h_e"]["position"][k].as_f64().unwrap();
    let apart = ["x", "y", "z"]
        .iter()
        .map(|k| (p(&ecl, k) - p(&same, k)).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(
        apart > 0.005,
        "ECL's final pose only {apart} m from the hybrid's"
    );
    let bytes = std::fs::read(&out).unwrap();
    assert!(bytes.starts_with(b"\x89MCAP0\r\n"), "--out is an MCAP file");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A task from a scene of the robustness campaign, checked in under
/// `tests/service/scenes`, with its task seed.
fn campaign_scene(file: &str, seed: u64) -> Value {
    campaign_scene_as(file, seed, "hybrid-verge")
}

fn campaign_scene_as(file: &str, seed: u64, controller: &str) -> Value {
    let path = format!("{}/tests/service/scenes/{file}", env!("CARGO_MANIFEST_DIR"));
    let r = run_embedded(&[
        "--controller",
        controller,
        "--scenario",
        &path,
        "--seed",
        &seed.to_string(),
    ]);
    eprintln!("{file}: {r}");
    r
}

/// Converged, confirmed by stereo, and truly within `e_t_mm` and `e_theta_rad`.
fn converged_within(r: &Value, e_t_mm: f64, e_theta_rad: f64) {
    honest(r);
    assert_eq!(r["state"], "converged", "{r}");
    assert_eq!(r["measured_by"], "stereo", "{r}");
    assert!(f(r, "true_e_t_mm") < e_t_mm, "{r}");
    assert!(f(r, "true_e_theta_rad") < e_theta_rad, "{r}");
}

/// Converged and truly there, or not converged and saying why: never a
/// converged claim that is truly off.
fn honest(r: &Value) {
    if r["state"] == "converged" {
        assert!(f(r, "true_e_t_mm") < 5.0, "silently off: {r}");
        assert!(f(r, "true_e_theta_rad") < 0.05, "silently off: {r}");
    } else {
        assert!(r["error"].is_string(), "no reason: {r}");
    }
}

#[test]
fn a_target_triangulated_beyond_reach_fails_early_saying_the_arm_made_no_progress() {
    // Seed 99's scene 67: the gripper out of view, the left camera covered
    // whole from 1.02 s, before it ever saw the gripper. Through the
    // uncorrected cameras (verge 0.063 rad off, baseline ×1.34) the target
    // was triangulated 1.19 m away for a true 0.55 m; the arm was servoed
    // towards it to the edge of its reach and held there, commanded, until
    // the 30 s time-out: a stuck task.
    failed_saying(
        &campaign_scene("target-beyond-reach.json", 1202530023),
        &["no progress", "the left camera sees 0 LEDs"],
        20.0,
    );
}

/// Failed before `before_s` of sim time, its error saying each of `says`.
fn failed_saying(r: &Value, says: &[&str], before_s: f64) {
    honest(r);
    assert_eq!(r["state"], "failed", "{r}");
    let error = r["error"].as_str().unwrap();
    assert!(says.iter().all(|s| error.contains(s)), "{r}");
    assert!(f(r, "sim_time_s") < before_s, "{r}");
}

#[test]
fn a_task_stalled_on_one_camera_is_doubted_reinitialised_and_converges() {
    // Seed 20261215's scene 118: the gripper out of view, both cameras
    // partly covered for a while; on the right camera and the uncalibrated
    // hand-eye prior the arm was servoed to joint 5's limit and stalled
    // there 82 mm from the goal it believed. The left camera saw the LEDs
    // but matched none to that prediction. The stall's doubt re-runs the
    // initialisation, which identifies them, and the task converges.
    converged_within(
        &campaign_scene("stalled-at-a-joint-limit.json", 3109622496),
        1.5,
        0.02,
    );
}

#[test]
fn an_led_the_frame_cuts_is_not_measured_and_the_task_converges_true() {
    // Seed 314's scene 0: LED 1 a pixel below the top of the left image for
    // 5 s, its centre pulled inwards; δf walked from -0.007 to +0.045 to
    // explain it, and the task converged 4.26 mm truly off while the
    // cameras measured 0.15 mm.
    converged_within(
        &campaign_scene("led-cut-by-the-frame.json", 2702765970),
        1.0,
        0.02,
    );
}

#[test]
fn a_marker_cut_by_the_other_marker_is_no_view_and_the_task_fails_loudly() {
    // Seed 8675309's scene 134: B behind A in the right image of the first
    // view, taken for whole, turned the target 0.087 rad; the task converged
    // 4.7 mm truly off while the cameras measured 0.8 mm through that view.
    let r = campaign_scene("markers-overlap.json", 2371847402);
    honest(&r);
    assert_eq!(r["state"], "failed", "{r}");
    assert!(r["error"].as_str().unwrap().contains("not found"), "{r}");
}

#[test]
fn a_marker_under_the_grippers_glow_from_the_start_is_found_true() {
    // Seed 8675309's scene 38: A under the gripper from the start. Against
    // red as a rival the LEDs' glow ate A's rim in every view: the task
    // converged 8.2 mm and 0.12 rad truly off, measured 0.7 mm; the rule
    // that refuses views smaller than the twin's then failed it loudly.
    // Green over blue alone sees A whole and true.
    let r = campaign_scene("glow-over-marker.json", 2439761648);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.01, "{r}");
}

#[test]
fn markers_a_distractors_glow_overlaps_keep_their_centres_and_the_task_converges() {
    // Seed 8675309's scene 78: distractors overlap A in the left image and B
    // in both, in every view. Against red as a rival their glow ate one
    // side of each marker, moved the disparities, turned A-B by 0.12 rad,
    // and the task converged on one camera 5.6 mm and 0.119 rad truly off
    // while the stereo frames had measured 0.005 rad.
    let r = campaign_scene("distractors-over-markers.json", 723143946);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.02, "{r}");
}

#[test]
fn an_led_a_distractor_touches_leaves_the_set_and_the_task_converges() {
    // Seed 1's scene 14: near the goal a distractor grows into G5's blob in
    // the left image and pulls its centre 1 px; the filter settled 2.5 mm
    // off and the cameras, through the same blob, measured 0.050 rad, so
    // the task failed. Without that LED both are right.
    let r = campaign_scene("distractor-touches-led.json", 694885329);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "e_theta_rad") < 0.02, "{r}");
}

#[test]
fn a_focal_correction_that_strayed_and_came_back_is_sought_afresh_and_the_task_converges() {
    // Seed 777's scene 40: δf ran to +0.080 (truly +0.002) and came back to
    // +0.040; the task converged 4.21 mm and 0.072 rad truly off while the
    // cameras measured 0.30 mm and 0.008 rad through the same corrections.
    // The stray then doubted the claim, and the task failed loudly, truly
    // 4.2 mm off. Then the doubt re-initialised, and the fresh filter
    // converged 0.23 mm off. Since 2026-12-21 the gripper, which the start's
    // initialisation missed, is identified by lighting as it enters both
    // images, and the filter starts there: δf goes to −0.05 and no stray
    // doubts it, and the task converges 2.56 mm and 0.038 rad truly off
    // (5.4 mm, a silent failure, when that start kept the corrections
    // learnt through the prior). Within the campaign's bounds, not better.
    converged_within(
        &campaign_scene("focal-came-back.json", 128472246),
        3.0,
        0.045,
    );
}

#[test]
fn two_leds_merged_in_one_image_leave_the_other_three_to_track_and_the_task_converges() {
    // Seed 5551212's scene 21: the left camera sees the gripper nearly
    // edge-on, G3 and G6 as one blob. Two sets of four explained the blob,
    // one with each LED, and global matching refused both: the left camera
    // associated nothing for 13 s, and the task failed 0.13 rad truly off.
    // The pairs both sets share (G2, G4, G5) now track it. Since 2026-12-25
    // the right camera carries the end (the left, edge on, is no lost gripper).
    let r = campaign_scene("merged-leds-edge-on.json", 2981118936);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.01, "{r}");
}

#[test]
fn a_gripper_that_enters_from_out_of_view_is_identified_by_lighting_and_the_task_converges() {
    // Seed 271828's scene 29: the start's scan finds no gripper, and it
    // enters both images at 1.28 s, 3 LEDs in each, matched to where the
    // kinematics put them through the uncalibrated hand-eye prior. The first
    // stereo update's NIS was 378 for 18 degrees of freedom, the next took
    // K1 through 0, and the task failed 290 mm off. Now the LEDs are first
    // identified by lighting them one by one, as at the start.
    converged_within(
        &campaign_scene("first-sight-out-of-view.json", 688787660),
        1.5,
        0.01,
    );
}

#[test]
fn a_start_fitted_far_too_deep_keeps_its_scale_positive_and_the_task_converges() {
    // Seed 20261216's scene 25: under a verge error of −0.065 rad and the
    // baseline ×1.35, the start's fit put the gripper 2.5 m away. Its first
    // stereo update took K1 to −0.034 and the task failed on an estimate
    // out of range; no step of the update may now take K1 to 0.
    converged_within(
        &campaign_scene("fitted-through-zero.json", 3043764988),
        1.5,
        0.03,
    );
}

#[test]
fn a_start_fitted_through_uncorrected_cameras_leaves_the_verge_free_to_be_found() {
    // Seed 4242's scene 155: the start's fit, made through cameras whose
    // verge is 0.043 rad off, held to 5 mm, pinned δν at 0.025 in the
    // first stereo frames; the filter walked on so slowly that the task
    // converged with δν 29 σ short, 3.77 mm and 0.046 rad truly off.
    // Hybrid-verge now holds such a fit to 5 cm and K1 to 0.3.
    converged_within(
        &campaign_scene("verge-pinned-short.json", 826218471),
        2.0,
        0.015,
    );
}

#[test]
fn a_focal_correction_that_strayed_at_first_sight_is_sought_afresh_and_the_task_converges() {
    // Seed 1's scene 134: the gripper enters from out of view, and in its
    // first stereo frames δf runs to +0.065 (3.2 σ of its prior) and walks
    // back to −0.007. The doubt that raised never reached vision, whose
    // inbox dropped the task's statuses, so nothing sought the gripper
    // afresh: the task failed at 11.1 s, truly 0.43 mm off. Now a claim
    // doubted for ten statuses re-runs the initialisation, which restarts
    // the filter, and the new filter's claim is judged on its own.
    converged_within(
        &campaign_scene("focal-strayed-at-first-sight.json", 4069441257),
        2.0,
        0.02,
    );
}

#[test]
fn a_focal_correction_run_beyond_its_prior_doubts_the_claim() {
    // Seed 20261215's scene 30: the A-B line along the line of sight, the
    // right camera covered from 6.8 s; δf ran to +0.068 (truly +0.013) and
    // the task converged 0.060 rad truly off on one camera.
    let r = campaign_scene("focal-valley.json", 2203526576);
    honest(&r);
    assert_eq!(r["state"], "failed", "{r}");
    assert!(
        r["error"]
            .as_str()
            .unwrap()
            .contains("focal-length correction"),
        "{r}"
    );
}

#[test]
fn an_occluder_over_the_grasp_in_one_camera_is_dodged_by_turning_the_head() {
    // Seed 1's scene 106: something fixed in the left image covers the
    // grasp from 0.26 s on. With the head held the task settled 2.2 mm off
    // and failed, the left camera seeing 0 LEDs; turning the head by one
    // of the near ring's offsets shows the gripper to both cameras again.
    let r = campaign_scene("occluder-over-grasp.json", 2436687303);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert_eq!(r["measured_by"], "stereo", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.01, "{r}");
}

#[test]
fn an_occluder_over_half_the_image_is_dodged_by_a_far_turn_of_the_head() {
    // Seed 8128's scene 154: from 0.93 s to the end something fixed covers
    // the left half of the right image, where the grasp is. The near ring's
    // turns (0.14 rad of pan) leave the gripper behind it, and the task
    // failed 0.08 mm truly off, unconfirmed ("the right camera sees 0
    // LEDs"). A far turn, 0.28 rad of pan, shows it to both cameras; the
    // claim waits for that round.
    converged_within(
        &campaign_scene("occluder-over-half-the-image.json", 1955865000),
        1.0,
        0.01,
    );
}

#[test]
fn a_gripper_lost_under_an_occluder_is_found_again_through_the_cameras_learnt() {
    // Seed 1's scene 196: a band across the right image hides the gripper
    // near the goal. The re-initialisation that followed threw away the
    // verge and focal corrections the filter had learnt (K1 0.86 to 0.63),
    // and the task timed out 12 mm truly off. Kept, it converges.
    let r = campaign_scene("lost-under-occluder.json", 3122829909);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.01, "{r}");
}

#[test]
fn a_goal_whose_leds_face_away_from_a_camera_is_reached_on_the_other_calibrated_first() {
    // Seed 4242's scene 153: the gripper starts out of view, and at the
    // goal its LEDs face away from the left camera. Servoed straight there
    // on the uncalibrated hand-eye prior, it was never seen in stereo, and
    // the task failed 168 mm truly off (the target triangulated through a
    // baseline 0.73 times the believed). The grasp first waits, turned
    // about the vertical, where both cameras see it, until the filter has
    // settled (K1 to the baseline's 0.735), then goes on to the goal. There
    // the left camera loses the LEDs, and vision's search finds them where
    // the settled estimate has them: the filter carries on (restarted, it
    // could not vouch on one camera, and the task failed 1.26 mm off), and
    // the right camera carries the grasp to the goal, unmeasured.
    // Since the gaze rule's 0.2 rad (2026-12-25) the right camera's carry is
    // no longer confirmed here and the task times out at the goal, loudly:
    // the grasp must still be there, and the end must say what is missing.
    let r = campaign_scene("leds-turned-from-a-camera.json", 3944659167);
    honest(&r);
    assert_ne!(r["state"], "failed", "{r}");
    assert_eq!(r["unmeasured_reason"], "the left camera sees 0 LEDs", "{r}");
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.02, "{r}");
    assert!((f(&r, "k1") - 0.735).abs() < 0.01, "{r}");
}

#[test]
fn a_camera_covered_to_the_end_fails_naming_it_without_waiting_out_the_clock() {
    // Seed 1's scene 64: the right camera covered whole from 3.1 s on. No
    // turn of the head helps; after one round of them the task fails,
    // before its 30 s, saying which camera cannot confirm the grasp, and
    // why the other could not carry it alone.
    failed_saying(
        &campaign_scene("camera-covered-to-the-end.json", 2693611737),
        &[
            "the right camera sees 0 LEDs",
            "one camera carries an estimate on only after 3.0 s of consistent stereo",
        ],
        25.0,
    );
}

#[test]
fn a_target_first_seen_from_a_far_gaze_no_longer_costs_the_grasp() {
    // Seed 31415's scene 8: the target seen whole only while the head first
    // turned to it, then hidden by an occluder and the gripper; 0.49 rad
    // from those views the task converged 9.5 mm truly off while the
    // cameras measured 0.4 mm, the target carrying the depth error of
    // another gaze; then the gaze rule failed it loudly. Since 2026-12-21
    // the gripper, which the start's initialisation missed, is identified
    // by lighting as it enters both images, and the task converges truly
    // (0.53 mm and 0.0065 rad, measured 0.65 mm).
    converged_within(
        &campaign_scene("target-seen-from-afar.json", 735080271),
        1.5,
        0.02,
    );
}

#[test]
fn a_target_seen_only_before_the_head_turned_away_is_looked_at_again_from_above() {
    // Seed 4242's scene 17: the markers were seen whole as the task began;
    // then the head's dodge found both cameras a view of the gripper 0.26 rad
    // of pan away and held it, and the gripper shaded the markers from
    // there. Both cameras saw the grasp, but the gaze rule refused a target
    // seen 0.33 rad away, and the task failed unconfirmed 3.22 mm truly off.
    // The grasp now rises above the target for fresh views from the gaze
    // held, and comes down on them.
    converged_within(
        &campaign_scene("target-seen-before-a-dodge.json", 618156534),
        1.5,
        0.02,
    );
}

#[test]
fn a_marker_seen_only_before_the_head_turned_far_confirms_no_grasp() {
    // Fresh seed 2026122502's scene 48: marker A seen whole only before the
    // head turned 0.29 rad, a focal length 3 % off that δf left at −0.006.
    // Under the gaze rule's first bound of 0.3 rad the task converged 6.8 mm
    // truly off while the cameras measured 0.75 mm; at 0.2 rad the grasp
    // looks again and converges on fresh views.
    let r = campaign_scene("marker-seen-before-the-head-turned.json", 3587234933);
    converged_within(&r, 2.0, 0.04);
    assert!((f(&r, "e_t_mm") - f(&r, "true_e_t_mm")).abs() < 1.0, "{r}");
}

#[test]
fn the_targets_direction_comes_from_frames_that_saw_both_markers() {
    // Fresh seed 2026122502's scene 176: B last seen whole in the first
    // frames, A since from a gaze 0.12 rad away, a verge 0.063 rad and a
    // focal length 4 % off. A-B from views of the two gazes turned 0.05 rad,
    // and the grasp converged 0.053 rad truly off while the cameras measured
    // 0.010.
    let r = campaign_scene("markers-seen-whole-apart.json", 3182729642);
    converged_within(&r, 1.5, 0.03);
    assert!(
        (f(&r, "e_theta_rad") - f(&r, "true_e_theta_rad")).abs() < 0.01,
        "{r}"
    );
}

#[test]
fn leds_seen_edge_on_at_the_goal_are_no_lost_gripper() {
    // Seed 99's scene 122: at the goal the left camera sees the LED pattern
    // edge on, four LEDs in two blobs. Taken for a lost gripper, each seek
    // restarted the filter, one camera could never carry it, and the task
    // timed out 0.7 mm truly off. The right camera carries it now.
    let r = campaign_scene("leds-edge-on-at-the-goal.json", 1164214815);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 2.0, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.02, "{r}");
}

#[test]
fn ecl_on_a_baseline_far_too_long_never_claims_its_biased_grasp() {
    // Seed 99's scene 69: ECL, a baseline calibrated 1.47 times too long.
    // Associated against its own mis-scaled prediction, both cameras kept
    // G1, G3 and G4 alone, 1 cm off one line; fitted to them the LED model
    // turned freely about that line, and the task converged 7.2 mm and
    // 0.17 rad truly off while the cameras measured 0.8 mm and 0.02 rad
    // through the same fit (the lever rule, unit-tested in the supervisor,
    // then refused it). Tracked from frame to frame, the cameras keep the
    // other LEDs and measure the bias; the rigid model's misfit shows in
    // its innovations.
    let r = campaign_scene_as("leds-nearly-on-a-line.json", 2033364516, "ecl");
    honest(&r);
    assert_eq!(r["state"], "failed", "{r}");
    assert_eq!(r["measured_by"], "stereo", "{r}");
    assert!(f(&r, "true_e_t_mm") > 5.0, "{r}");
    assert!((f(&r, "e_t_mm") - f(&r, "true_e_t_mm")).abs() < 2.0, "{r}");
    assert!(
        r["error"].as_str().unwrap().contains("innovations left"),
        "{r}"
    );
}

#[test]
fn a_claim_on_a_calibration_still_settling_is_not_confirmed() {
    // Seed 99's scene 36: the left camera covered until 8.6 s, the verge
    // 0.067 rad off. Overconfident after the monocular stretch, the filter
    // walked K1 from 1.67 to 1.11 at σ 0.004 through the last 20 s; claimed
    // at 29.9 s, the cameras, looking through a δν still walking, measured
    // e_θ 0.040 rad while the grasp was 0.072 rad truly off; the settling
    // rule refused it. Since the head's far dodge turns it while the left
    // camera is covered, the task claims at 21.9 s, 0.086 rad truly off,
    // and the cameras measure 0.053: refused on their measurement.
    let r = campaign_scene("calibration-still-settling.json", 3574154822);
    honest(&r);
    assert_ne!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_theta_rad") > 0.05, "{r}");
    let error = r["error"].as_str().unwrap();
    assert!(error.contains("the cameras measure"), "{r}");
}

#[test]
fn a_gripper_found_again_keeps_what_its_cameras_were_known_to() {
    // Seed 5150's scene 159: pixel noise 4.2 px, the left image partly
    // covered from 4.6 to 10.1 s. The gripper, lost and found again through
    // the corrected cameras, had δf's σ reset from 0.0034 to the prior's
    // 0.02 at the first stereo frame; δf walked 2.8 σ wrong, and the task
    // converged 4.5 mm and 0.054 rad truly off, the cameras measuring 1.0 mm.
    let r = campaign_scene("lost-and-found-keeping-the-sigma.json", 2016054806);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 2.0, "{r}");
}

#[test]
fn a_gripper_that_hides_a_marker_at_the_start_rises_clear_and_converges() {
    // Campaign scene 13: the start hides a target marker from a camera; the
    // gripper rises on its estimate until both markers are seen whole.
    let r = campaign_scene("hidden-marker.json", 4212101914);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 2.0, "{r}");
}

#[test]
fn a_gripper_entering_among_clutter_then_occluded_is_found_and_converges() {
    // Campaign scene 32: out of view, 4 red distractors near the target, the
    // right image occluded from 8 to 13 s. The initialisation runs again
    // once the gripper is in view (LEDs lit one by one ignore the clutter).
    let r = campaign_scene("enters-among-clutter.json", 928302113);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 2.0, "{r}");
}

#[test]
fn a_target_turned_towards_the_head_is_reached_in_position_and_angle() {
    // Campaign scene 8: the AB line turned 1.15 rad from across the view,
    // baseline x0.95, verge +0.060 rad, focal x1.018.
    let r = campaign_scene("turned-target.json", 3712188178);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.03, "{r}");
}

#[test]
fn a_focal_length_error_that_k1_cannot_absorb_is_estimated_and_the_grasp_is_true() {
    // Campaign scene 22: focal x1.020, baseline x1.20, verge +0.054 rad,
    // the left image occluded from 3 to 8 s. A focal error stretches depth
    // alone, so K1 could not absorb it: the plain δν filter converged
    // 2.90 mm and 0.019 rad truly off while the cameras measured 0.76 mm.
    // Since the gaze rule's 0.2 rad (2026-12-25) its target's views, 0.41
    // rad from the head's at the end, confirm no claim: it fails saying so,
    // with the grasp where the estimate put it.
    let r = campaign_scene("focal-error.json", 2137866651);
    honest(&r);
    if r["state"] != "converged" {
        let error = r["error"].as_str().unwrap();
        assert!(error.contains("seen whole from gazes"), "{r}");
    }
    assert!(f(&r, "true_e_t_mm") < 1.5, "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.01, "{r}");
}

#[test]
fn a_marker_the_gripper_shades_from_the_first_view_on_is_not_taken_as_whole() {
    // Campaign scene 106 of seed 20261215: no distractor, no occlusion,
    // small camera errors, yet marker B sits just behind a finger in the
    // start view, its only view; the largest blob so far was that cut one,
    // and the task converged 0.049 rad truly off while the cameras measured
    // 0.002. The gripper, where the estimate puts it, now shades the view.
    let r = campaign_scene("shaded-from-the-start.json", 2677968749);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_theta_rad") < 0.015, "{r}");
}

#[test]
fn an_led_that_alone_misfits_does_not_bend_the_scale_for_a_one_camera_end() {
    // Campaign scene 140 of seed 20261215: 5 distractors, the left camera
    // partly occluded from 5.9 s to the end. One LED held the filter's NIS
    // near 70 for 50 frames, K1 went from 1.21 to 1.17, and one camera
    // converged 6.3 mm truly off. That LED is now left out; and a one-camera
    // end needs 3 s of stereo whose innovations kept to their band.
    let r = campaign_scene("misfit-led.json", 2846686623);
    honest(&r);
    assert_eq!(r["state"], "converged", "{r}");
    assert!(f(&r, "true_e_t_mm") < 3.5, "{r}");
    // K1 follows the baseline error (x1.2215): it was 0.047 off.
    assert!((f(&r, "k1") - 1.2215).abs() < 0.02, "{r}");
}

#[test]
fn the_fuzzer_finds_no_panic_in_any_decoder_with_overflow_checks_on() {
    // The tests build without optimisation, so arithmetic overflow panics
    // here where a release build would wrap.
    let (ok, out, err) = common::vservo(&["bench", "fuzz", "--inputs", "12000", "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(doc["panics"], 0, "{doc}");
    assert_eq!(doc["inputs"], 12000);
    for t in doc["targets"].as_array().unwrap() {
        assert_eq!(t["inputs"], 3000, "{t}");
        // Mutations keep some inputs valid, so the decoders are reached past
        // their first check, and refuse most.
        let accepted = t["accepted"].as_u64().unwrap();
        assert!((1..3000).contains(&accepted), "{t}");
    }
}

#[test]
fn bench_trial_times_a_whole_run_and_its_stages() {
    let (ok, out, err) = common::vservo(&["bench", "trial", "--seed", "2", "--record", "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    let t = &doc["trials"][0];
    assert_eq!(t["state"], "converged", "{doc}");
    let frames = t["frames"].as_u64().unwrap();
    assert!(frames > 100, "{doc}");
    assert!(
        (t["sim_s"].as_f64().unwrap() - frames as f64 * 0.04).abs() < 0.05,
        "{doc}"
    );
    let wall = t["task_wall_s"].as_f64().unwrap();
    let mut counted = 0.0;
    for s in t["stages"].as_array().unwrap() {
        let (name, secs) = (s["stage"].as_str().unwrap(), s["seconds"].as_f64().unwrap());
        // Each stage ran on most frames (fusion and control from the end of
        // the initialisation on).
        if name != "transport and the rest" {
            assert!(4 * s["calls"].as_u64().unwrap() >= 3 * frames, "{s}");
            assert!(secs > 0.0, "{s}");
            counted += secs;
        }
    }
    // Stages run on two cores at most, each timed once.
    assert!(counted < 2.0 * wall, "{counted} s of stages in {wall} s");
    assert!(doc["realtime_factor"].as_f64().unwrap() > 0.0, "{doc}");
}
