//! The commands of issue "Foundation": scenario and render, end to end.

#[test]
fn scenario_file_renders_like_the_preset() {
    let dir = crate::scratch("scenario_file");
    let (ok, json, err) = crate::vservo(&["scenario", "table1"]);
    assert!(ok, "{err}");
    let file = dir.join("s.json");
    std::fs::write(&file, &json).unwrap();
    let (a, b) = (dir.join("a"), dir.join("b"));
    let (ok, _, err) = crate::vservo(&[
        "render",
        "--scenario",
        file.to_str().unwrap(),
        "--out",
        a.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (ok, _, err) = crate::vservo(&[
        "render",
        "--scenario",
        "table1",
        "--out",
        b.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    for name in ["left.png", "right.png"] {
        let img = image::open(a.join(name)).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (384, 288));
        assert_eq!(img, image::open(b.join(name)).unwrap().to_rgb8(), "{name}");
    }
}

#[test]
fn bad_scenarios_exit_non_zero_naming_the_field() {
    let dir = crate::scratch("bad_scenarios");
    let out = dir.join("out");
    for (text, field) in [
        (
            r#"{"camera_error": {"baseline_scale": -1}}"#,
            "camera_error.baseline_scale",
        ),
        (r#"{"camera_eror": {}}"#, "camera_eror"),
        (r#"{"noise": {"pixel_sigma": 1}}"#, "pixel_sigma"),
    ] {
        let file = dir.join("bad.json");
        std::fs::write(&file, text).unwrap();
        let (ok, _, err) = crate::vservo(&[
            "render",
            "--scenario",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!ok, "{text} was accepted");
        assert!(err.contains(field), "{text}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
    }
    let (ok, _, err) = crate::vservo(&["scenario", "tabel1"]);
    assert!(!ok && err.contains("tabel1"), "{err}");
    let (ok, _, err) = crate::vservo(&[
        "render",
        "--scenario",
        "/nonexistent/s.json",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("/nonexistent/s.json"), "{err}");
}

#[test]
fn render_json_reports_the_truth() {
    let dir = crate::scratch("render_json");
    let (ok, out, err) = crate::vservo(&[
        "render",
        "--scenario",
        "table1",
        "--seed",
        "3",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    for side in ["left", "right"] {
        let visible = doc[side]["visible"].as_array().unwrap();
        assert_eq!(visible.len(), 6);
        assert!(
            visible.iter().all(|v| v == true),
            "{side}: all six LEDs in view at the start of table1"
        );
        assert!(doc[side]["marker_a"].is_array() && doc[side]["marker_b"].is_array());
    }
}

#[test]
fn detect_finds_the_six_leds_and_associates_them() {
    let dir = crate::scratch("detect_cli");
    let (ok, out, err) = crate::vservo(&[
        "render",
        "--scenario",
        "table1",
        "--out",
        dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let truth: serde_json::Value = serde_json::from_str(&out).unwrap();
    let left = dir.join("left.png");
    let (ok, out, err) = crate::vservo(&["detect", left.to_str().unwrap()]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(doc["candidates"].as_array().unwrap().len(), 6);
    // Predictions 2 px off the truth, as a filter would give them.
    let leds: Vec<serde_json::Value> = (0..6)
        .map(|i| {
            let p = &truth["left"]["leds"][i];
            serde_json::json!({"id": i + 1, "x": p[0].as_f64().unwrap() + 2.0, "y": p[1].as_f64().unwrap() - 1.0})
        })
        .collect();
    let predict = dir.join("predict.json");
    std::fs::write(&predict, serde_json::json!({ "leds": leds }).to_string()).unwrap();
    let (ok, out, err) = crate::vservo(&[
        "detect",
        left.to_str().unwrap(),
        "--predict",
        predict.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    let assoc = doc["associations"].as_array().unwrap();
    assert_eq!(assoc.len(), 6);
    for a in assoc {
        let (led, cand) = (
            a["led"].as_u64().unwrap() as usize,
            a["candidate"].as_u64().unwrap() as usize,
        );
        let c = &doc["candidates"][cand];
        let t = &truth["left"]["leds"][led - 1];
        let d = (c["x"].as_f64().unwrap() - t[0].as_f64().unwrap())
            .hypot(c["y"].as_f64().unwrap() - t[1].as_f64().unwrap());
        assert!(d < 0.3, "LED {led} associated with a candidate {d} px away");
    }
}

#[test]
fn detect_rejects_bad_input_clearly() {
    let dir = crate::scratch("detect_bad");
    let garbage = dir.join("garbage.png");
    std::fs::write(&garbage, b"not a png").unwrap();
    let (ok, _, err) = crate::vservo(&["detect", garbage.to_str().unwrap()]);
    assert!(!ok && err.contains("garbage.png"), "{err}");
    let grey = dir.join("grey.png");
    image::GrayImage::new(8, 8).save(&grey).unwrap();
    let (ok, _, err) = crate::vservo(&["detect", grey.to_str().unwrap()]);
    assert!(!ok && err.contains("8-bit RGB"), "{err}");
    let rgb = dir.join("rgb.png");
    image::RgbImage::new(8, 8).save(&rgb).unwrap();
    let predict = dir.join("p.json");
    std::fs::write(&predict, r#"{"leds": [{"id": 1, "x": 3.0}]}"#).unwrap();
    let (ok, _, err) = crate::vservo(&[
        "detect",
        rgb.to_str().unwrap(),
        "--predict",
        predict.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("missing field `y`"), "{err}");
    std::fs::write(&predict, r#"{"leds": [{"id": 9, "x": 3.0, "y": 1.0}]}"#).unwrap();
    let (ok, _, err) = crate::vservo(&[
        "detect",
        rgb.to_str().unwrap(),
        "--predict",
        predict.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("id must be 1 to 6"), "{err}");
}

#[test]
fn bench_detect_prints_one_json_document() {
    let (ok, out, err) = crate::vservo(&["bench", "detect", "--iters", "20", "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(doc["name"], "detect");
    assert_eq!(doc["iters"], 20);
    let (median, p99) = (
        doc["median_us"].as_f64().unwrap(),
        doc["p99_us"].as_f64().unwrap(),
    );
    assert!(median > 0.0 && p99 >= median);
    assert!(doc["roi_median_us"].as_f64().unwrap() > 0.0);
}

#[test]
fn run_and_up_refuse_bad_arguments_with_one_line_naming_them() {
    for (args, mentions) in [
        (&["run", "--controller", "pid"][..], "pid"),
        (&["run", "--clock", "fast"][..], "fast"),
        (
            &["run", "--scenario", "/nonexistent/s.json"][..],
            "/nonexistent/s.json",
        ),
        (&["up", "--services", "sim,moon"][..], "moon"),
        (
            &["up", "--services", ","][..],
            "a value is required for '--services",
        ),
        (
            &["up", "--zenoh-config", "/nonexistent/z.json5"][..],
            "/nonexistent/z.json5",
        ),
    ] {
        let (ok, out, err) = crate::vservo(args);
        assert!(!ok, "{args:?} succeeded");
        assert!(out.is_empty(), "{args:?} printed {out}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(mentions), "{args:?}: {err}");
    }
}

#[test]
fn bench_loop_prints_one_json_document_with_the_bare_zenoh_figures() {
    let (ok, out, err) = crate::vservo(&["bench", "loop", "--iters", "30", "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(doc["name"], "loop");
    assert_eq!(doc["transport"], "tcp");
    for (d, shm) in [(&doc, false), (&doc["shared_memory"], true)] {
        assert_eq!(d["iters"], 30);
        let (median, p99) = (
            d["median_us"].as_f64().unwrap(),
            d["p99_us"].as_f64().unwrap(),
        );
        assert!(median > 0.0 && p99 >= median);
        let bare = &d["bare_zenoh"];
        // Timings only: which is faster depends on the machine's load (a
        // loaded CI run had the bare TCP ping-pong's median over the loop's),
        // so the benchmark, not this test, compares them.
        let bare_median = bare["median_us"].as_f64().unwrap();
        assert!(bare_median > 0.0, "{doc}");
        let overhead = d["overhead_median_us"].as_f64().unwrap();
        assert!((overhead - (median - bare_median)).abs() < 1e-6, "{doc}");
        // Images cross in shared memory when it is on, and only then.
        let images = bare["images"].as_u64().unwrap();
        let in_shm = bare["images_in_shared_memory"].as_u64().unwrap();
        assert_eq!(in_shm, if shm { images } else { 0 }, "{d}");
    }
}

#[test]
fn bench_record_reports_the_write_rate() {
    let (ok, out, err) = crate::vservo(&["bench", "record", "--iters", "20", "--json"]);
    assert!(ok, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(doc["name"], "record");
    assert_eq!(doc["iters"], 20);
    let input = doc["input_bytes"].as_f64().unwrap();
    // Two 384x288 RGB images a frame, plus headers and five small messages.
    assert!(input > 20.0 * 2.0 * 331_776.0, "{doc}");
    let file = doc["file_bytes"].as_f64().unwrap();
    assert!(
        file > 0.0 && file < input,
        "zstd chunks shrink noisy images: {doc}"
    );
    assert!(doc["input_mb_per_s"].as_f64().unwrap() > 0.0);
}

#[test]
fn completions_cover_the_commands_and_the_named_values() {
    for shell in ["bash", "zsh", "fish"] {
        let (ok, script, err) = crate::vservo(&["completions", shell]);
        assert!(ok, "{shell}: {err}");
        for word in ["experiment", "campaign", "hybrid-verge", "lockstep"] {
            assert!(script.contains(word), "{shell} completions lack {word}");
        }
    }
    let (ok, _, err) = crate::vservo(&["completions", "cmd"]);
    assert!(!ok && err.contains("possible values: bash"), "{err}");
}

#[test]
fn the_controller_and_clock_are_checked_and_listed_by_the_command_line() {
    let (ok, help, _) = crate::vservo(&["run", "--help"]);
    assert!(ok);
    for value in ["hybrid-verge", "ecl", "eol", "lockstep", "realtime"] {
        assert!(help.contains(value), "run --help lacks {value}");
    }
    let (ok, _, err) = crate::vservo(&["run", "--clock", "fast"]);
    assert!(
        !ok && err.contains("possible values: lockstep, realtime"),
        "{err}"
    );
}

#[test]
fn up_reads_its_flags_from_the_environment() {
    // A public address without a token file is refused before anything
    // starts: the refusal names the address the environment gave.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vservo"))
        .args(["up", "--services", "api"])
        .env("VSERVO_HTTP", "0.0.0.0:1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("on 0.0.0.0:1 without --token-file"), "{err}");
}

/// Runs `vservo ARGS` with stderr on a pseudo-terminal (Python's pty);
/// returns everything the terminal showed.
fn on_a_terminal(args: &[&str]) -> String {
    let script = "import os, pty, sys\n\
        pid, fd = pty.fork()\n\
        if pid == 0:\n    os.execv(sys.argv[1], sys.argv[1:])\n\
        out = b''\n\
        while True:\n    try:\n        d = os.read(fd, 4096)\n    except OSError:\n        break\n    if not d:\n        break\n    out += d\n\
        sys.stdout.buffer.write(out)\n";
    let out = std::process::Command::new("python3")
        .args(["-c", script, env!("CARGO_BIN_EXE_vservo")])
        .args(args)
        .output()
        .expect("python3 runs");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn run_shows_a_progress_line_on_a_terminal_and_nowhere_else() {
    let shown = on_a_terminal(&["run", "--seed", "1"]);
    let lines = shown.matches("LEDs 6/6").count();
    assert!(
        lines > 10,
        "the progress line was drawn {lines} times: {shown}"
    );
    assert!(shown.contains("Converged after"), "{shown}");
    // Piped, stderr carries no progress.
    let (ok, out, err) = crate::vservo(&["run", "--seed", "1"]);
    assert!(ok, "{err}");
    assert!(
        out.contains("Converged after") && !err.contains("LEDs"),
        "{err}"
    );
}

/// The calibration `vservo calibration` prints is the one a task believes
/// by default: given back, the task runs bit for bit the same. A document
/// the robot could not be is refused naming its field; one that is wrong
/// makes the robot wrong.
#[test]
fn a_printed_calibration_given_back_runs_the_same_task() {
    let dir = std::env::temp_dir().join(format!("vservo-calibration-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (ok, doc, err) = crate::vservo(&["calibration", "--scenario", "table1"]);
    assert!(ok, "{err}");
    let file = dir.join("cal.json");
    std::fs::write(&file, &doc).unwrap();
    let result = |extra: &[&str]| {
        let mut args = vec!["run", "--seed", "2", "--json"];
        args.extend_from_slice(extra);
        let (ok, out, err) = crate::vservo(&args);
        let mut r: serde_json::Value =
            serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out} {err}"));
        r.as_object_mut().unwrap().remove("id");
        (ok, r)
    };
    let (ok, default) = result(&[]);
    assert!(ok && default["state"] == "converged", "{default}");
    assert_eq!(
        result(&["--calibration", file.to_str().unwrap()]),
        (true, default.clone())
    );

    // Distortion is not modelled: refused, naming the field.
    let mut v: serde_json::Value = serde_json::from_str(&doc).unwrap();
    v["cameras"]["left"]["d"][0] = 0.1.into();
    std::fs::write(&file, v.to_string()).unwrap();
    let (ok, out, err) = crate::vservo(&["run", "--calibration", file.to_str().unwrap()]);
    assert!(!ok && out.is_empty(), "{out}");
    assert!(
        err.contains("cameras.left.d") && err.contains("undistort"),
        "{err}"
    );

    // A verge believed 0.02 rad larger: the task runs on what it was told,
    // and its scale K1 absorbs the depth that wrong verge takes.
    let mut v: serde_json::Value = serde_json::from_str(&doc).unwrap();
    let verge = v["cameras"]["verge_rad"].as_f64().unwrap();
    v["cameras"]["verge_rad"] = (verge + 0.02).into();
    std::fs::write(&file, v.to_string()).unwrap();
    let (_, told) = result(&["--calibration", file.to_str().unwrap()]);
    let k1 = |r: &serde_json::Value| r["k1"].as_f64().unwrap();
    assert!(k1(&told) < k1(&default) - 0.02, "{told} against {default}");
    std::fs::remove_dir_all(&dir).unwrap();
}
