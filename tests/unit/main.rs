//! Unit tier: the Puma, the scenario, the renderer, detection and fusion, through
//! their public APIs and the `vservo` binary.

mod cli;
mod dependencies;
mod experiment;
mod fusion;
mod kinematics;
mod render;
mod scenario;
mod vision;

use std::path::PathBuf;

/// The repository root (the `vservo` package's manifest folder).
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Runs the `vservo` binary; returns (status success, stdout, stderr).
pub fn vservo(args: &[&str]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vservo"))
        .args(args)
        .output()
        .expect("vservo runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A fresh folder under the target directory for one test's files.
pub fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// table1 seen through perfectly calibrated cameras, for tests about
/// something other than calibration.
pub fn calibrated_table1() -> vservo_schemas::Scenario {
    vservo_schemas::Scenario {
        camera_error: vservo_schemas::CameraError::default(),
        ..vservo_schemas::Preset::Table1.scenario()
    }
}
