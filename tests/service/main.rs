//! Service tier: whole servo tasks on the embedded stack (every service in
//! one `vservo run` process, talking over Zenoh), judged by their results.

#[path = "../common/mod.rs"]
mod common;

use common::{run_embedded, without_id};
use serde_json::Value;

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
    for r in [&hybrid, &ecl, &eol] {
        assert_eq!(r["state"], "converged", "{r}");
        assert!(f(r, "sim_time_s") < 15.0, "{r}");
    }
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
