//! vservo's data types: what users write (scenarios) and, as the services grow,
//! every message on the Zenoh key space. Each type derives its JSON Schema;
//! the checked-in copies under `schemas/json/` are kept current by a test.

pub mod calibration;
pub mod check;
pub mod codec;
pub mod config;
pub mod keys;
pub mod messages;
pub mod ros2;
pub mod scenario;

pub use calibration::Calibration;
pub use scenario::{
    CameraError, CameraSide, HeadSetup, KinematicError, Noise, Occlusion, PoseError, Preset,
    Scenario, ScenarioError, TargetSetup,
};

/// The JSON Schemas vservo publishes, by file name under `schemas/json/`.
pub fn json_schemas() -> Vec<(String, serde_json::Value)> {
    let mut all = vec![
        (
            "scenario.schema.json".to_string(),
            serde_json::to_value(schemars::schema_for!(Scenario)).expect("schema serialises"),
        ),
        (
            "calibration.schema.json".to_string(),
            serde_json::to_value(schemars::schema_for!(calibration::Calibration))
                .expect("schema serialises"),
        ),
        (
            "control.schema.json".to_string(),
            serde_json::to_value(schemars::schema_for!(config::ControlConfig))
                .expect("schema serialises"),
        ),
        (
            "filter.schema.json".to_string(),
            serde_json::to_value(schemars::schema_for!(config::FilterConfig))
                .expect("schema serialises"),
        ),
    ];
    for (name, schema) in codec::message_schemas() {
        all.push((format!("{name}.schema.json"), schema));
    }
    all
}
