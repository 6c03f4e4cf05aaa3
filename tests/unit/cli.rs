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
