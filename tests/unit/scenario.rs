//! Scenario parsing, validation, presets and the checked-in JSON Schema.

use vservo_schemas::{Preset, Scenario, ScenarioError};

fn invalid_field(text: &str) -> String {
    match Scenario::from_json(text) {
        Err(ScenarioError::Invalid { field, .. }) => field,
        Err(ScenarioError::Parse { path, message }) => format!("parse:{path}:{message}"),
        other => panic!("expected an error, got {other:?}"),
    }
}

#[test]
fn presets_round_trip_through_json() {
    for preset in Preset::ALL {
        let s = preset.scenario();
        s.validate().unwrap();
        let text = serde_json::to_string(&s).unwrap();
        assert_eq!(Scenario::from_json(&text).unwrap(), s);
    }
}

#[test]
fn missing_fields_take_table1_values_at_the_top_and_neutral_ones_inside() {
    let s = Scenario::from_json(r#"{"camera_error": {"baseline_scale": 1.3}}"#).unwrap();
    assert_eq!(s.camera_error.baseline_scale, 1.3);
    assert_eq!(s.camera_error.verge_offset_rad, 0.0);
    assert_eq!(s.camera_error.focal_scale, 1.0);
    let t = Scenario::from_json("{}").unwrap();
    assert_eq!(t, Preset::Table1.scenario());
    assert_eq!(t.camera_error.baseline_scale, 0.95);
    assert_eq!(s.initial_error, Preset::Table1.scenario().initial_error);
}

#[test]
fn presets_resemble_the_paper() {
    let t = Preset::Table1.scenario();
    let norm = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let (dt, dr) = (
        norm(t.initial_error.translation_m),
        norm(t.initial_error.rotation_rad),
    );
    assert!((0.08..0.12).contains(&dt), "about 100 mm, got {dt}");
    assert!((0.2..0.3).contains(&dr), "about 0.25 rad, got {dr}");
    let a = t.target.a_w_m;
    let range = norm(a);
    assert!(
        (0.5..0.8).contains(&range),
        "target 0.5 to 0.8 m from the cameras, got {range}"
    );
    let o = Preset::Occlusion.scenario();
    assert!(!o.gripper_visible_at_start);
    assert_eq!(o.occlusions[0].from_s, 6.0);
}

#[test]
fn errors_name_the_field() {
    assert_eq!(
        invalid_field(r#"{"camera_error": {"baseline_scale": -1}}"#),
        "camera_error.baseline_scale"
    );
    assert_eq!(
        invalid_field(r#"{"noise": {"pixel_sigma_px": 1e6}}"#),
        "noise.pixel_sigma_px"
    );
    assert_eq!(
        invalid_field(r#"{"initial_error": {"translation_m": [0, 0, 2]}}"#),
        "initial_error.translation_m[2]"
    );
    assert_eq!(
        invalid_field(
            r#"{"occlusions": [{"camera": "left", "from_s": 5, "to_s": 2, "rect_px": [0, 0, 10, 10]}]}"#
        ),
        "occlusions[0].to_s"
    );
    assert_eq!(
        invalid_field(r#"{"target": {"b_minus_a_m": [0, 0.06, 0]}}"#),
        "target.b_minus_a_m"
    );
    // Unknown and mistyped fields are parse errors with the path.
    let typo = invalid_field(r#"{"camera_error": {"baseline_scal": 1.0}}"#);
    assert!(
        typo.starts_with("parse:camera_error") && typo.contains("baseline_scal"),
        "{typo}"
    );
    let wrong_type = invalid_field(r#"{"distractors": "five"}"#);
    assert!(wrong_type.starts_with("parse:distractors"), "{wrong_type}");
    // JSON has no NaN; a number too large for f64 is refused where it stands.
    let huge = invalid_field(r#"{"max_time_s": 1e999}"#);
    assert!(huge.starts_with("parse:max_time_s"), "{huge}");
}

#[test]
fn non_finite_values_are_refused() {
    let mut s = Preset::Table1.scenario();
    s.camera_error.focal_scale = f64::NAN;
    let err = s.validate().unwrap_err().to_string();
    assert!(
        err.contains("camera_error.focal_scale") && err.contains("finite"),
        "{err}"
    );
}

#[test]
fn checked_in_json_schemas_are_current() {
    let dir = crate::repo().join("schemas/json");
    for (name, schema) in vservo_schemas::json_schemas() {
        let path = dir.join(name);
        let text = serde_json::to_string_pretty(&schema).unwrap() + "\n";
        if std::env::var_os("VSERVO_UPDATE_SCHEMAS").is_some() {
            std::fs::write(&path, &text).unwrap();
        }
        let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            on_disk == text,
            "{} is stale: run VSERVO_UPDATE_SCHEMAS=1 cargo test --test unit",
            path.display()
        );
    }
}
