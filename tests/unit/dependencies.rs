//! What each crate may know, from `cargo metadata`: the services see the
//! robot through `vservo-model` and never link the simulator's true world.

use std::collections::BTreeMap;

use serde_json::Value;

use crate::repo;

/// Crates that may build on the simulator: the sim itself, the command line
/// that runs it, and the test streams drawn from its ground truth.
const MAY_SEE_THE_SIM: [&str; 4] = [
    "vservo-sim",
    "vservo-sim-service",
    "vservo-synthetic",
    "vservo-cli",
];
const SIM: [&str; 2] = ["vservo-sim", "vservo-sim-service"];

/// Each workspace crate's normal and build dependencies (dev-dependencies
/// are tests).
fn dependencies() -> BTreeMap<String, Vec<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(repo())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON");
    meta["packages"]
        .as_array()
        .expect("packages")
        .iter()
        .map(|p| {
            let deps = p["dependencies"]
                .as_array()
                .expect("dependencies")
                .iter()
                .filter(|d| d["kind"].as_str() != Some("dev"))
                .map(|d| d["name"].as_str().expect("a name").to_string())
                .collect();
            (p["name"].as_str().expect("a name").to_string(), deps)
        })
        .collect()
}

#[test]
fn no_service_links_the_simulator() {
    let all = dependencies();
    for service in [
        "vservo-vision",
        "vservo-fusion",
        "vservo-control",
        "vservo-supervisor",
        "vservo-recorder",
        "vservo-api",
        "vservo-bus",
        "vservo-schemas",
        "vservo-model",
    ] {
        assert!(all.contains_key(service), "{service} is a workspace crate");
    }
    let offenders: Vec<String> = all
        .iter()
        .filter(|(name, _)| !MAY_SEE_THE_SIM.contains(&name.as_str()))
        .flat_map(|(name, deps)| {
            deps.iter()
                .filter(|d| SIM.contains(&d.as_str()))
                .map(move |d| format!("{name} depends on {d}"))
        })
        .collect();
    assert!(offenders.is_empty(), "{offenders:?}");
    // And the check can fail: the CLI does depend on the sim.
    assert!(all["vservo-cli"].iter().any(|d| d == "vservo-sim"));
    // The services read the robot's model instead.
    for service in [
        "vservo-vision",
        "vservo-fusion",
        "vservo-supervisor",
        "vservo-control",
    ] {
        assert!(
            all[service].iter().any(|d| d == "vservo-model"),
            "{service} reads vservo-model"
        );
    }
}
