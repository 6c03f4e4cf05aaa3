//! vservo's data types: what users write (scenarios) and, as the services grow,
//! every message on the Zenoh key space. Each type derives its JSON Schema;
//! the checked-in copies under `schemas/json/` are kept current by a test.

pub mod scenario;

pub use scenario::{
    CameraError, CameraSide, HeadSetup, KinematicError, Noise, Occlusion, PoseError, Preset,
    Scenario, ScenarioError, TargetSetup,
};

/// The JSON Schemas vservo publishes, by file name under `schemas/json/`.
pub fn json_schemas() -> Vec<(&'static str, serde_json::Value)> {
    vec![(
        "scenario.schema.json",
        serde_json::to_value(schemars::schema_for!(Scenario)).expect("schema serialises"),
    )]
}
