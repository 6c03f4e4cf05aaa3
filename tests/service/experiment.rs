//! `vservo experiment`: the paper's claims, re-measured through the stack
//! (every trial a recorded lockstep task on a worker of that process). Here,
//! not in the stack tier, because they keep both cores busy and the stack
//! tier has realtime tasks.

use serde_json::Value;

/// Runs `vservo experiment ARGS` into a fresh folder; returns results.json
/// and the folder (removed by the caller).
fn experiment(name: &str, args: &[&str]) -> (Value, std::path::PathBuf) {
    let out = std::env::temp_dir().join(format!("vservo-exp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut all = vec!["experiment", name, "--out", out.to_str().unwrap()];
    all.extend(args);
    let (ok, stdout, stderr) = crate::common::vservo(&all);
    assert!(ok, "vservo {all:?}: {stderr}");
    // The Markdown table goes to stdout and to results.md.
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert_eq!(stdout, md);
    assert!(
        md.contains("| controller | converged | e_T | e_theta | true e_T | true e_theta | K1 |")
    );
    let svg = std::fs::read_to_string(out.join(format!("{name}.svg"))).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("true e_T"),
        "{name}.svg"
    );
    let doc: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    for t in doc["trials"].as_array().unwrap() {
        let name = t["name"].as_str().unwrap();
        let csv = std::fs::read_to_string(out.join(format!("series/{name}.csv"))).unwrap();
        let frames = t["result"]["frames"].as_u64().unwrap() as usize;
        // A row per control cycle (the status stream starts at the first).
        assert!(
            csv.lines().count() > frames / 2,
            "{name}: {} rows",
            csv.lines().count()
        );
        assert!(
            out.join(t["recording"].as_str().unwrap()).is_file(),
            "{name}"
        );
    }
    (doc, out)
}

/// The trial's final value of a result field.
fn final_of(doc: &Value, trial: &str, field: &str) -> f64 {
    let t = doc["trials"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == trial)
        .unwrap_or_else(|| panic!("no trial {trial}"));
    t["result"][field]
        .as_f64()
        .unwrap_or_else(|| panic!("{trial}: no {field} in {t}"))
}

#[test]
fn table1_orders_the_controllers_as_the_paper_did() {
    let (doc, out) = experiment("table1", &["--trials", "1"]);
    let e_t = |c: &str| final_of(&doc, &format!("{c}-s1"), "true_e_t_mm");
    let (hybrid, ecl, eol) = (e_t("hybrid"), e_t("ecl"), e_t("eol"));
    eprintln!("table1 seed 1 true e_T: hybrid {hybrid:.2}, ECL {ecl:.2}, EOL {eol:.2} mm");
    assert!(hybrid < 5.4, "hybrid {hybrid} mm (the paper: 5.4)");
    assert!(
        ecl > 4.0 * hybrid && eol > 4.0 * hybrid,
        "{hybrid} {ecl} {eol}"
    );
    // Every trial's recording is a complete MCAP of its task.
    let recording = out.join("recordings/hybrid-s1.mcap");
    let script = "import sys\nfrom mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\n\
                  s = r.get_summary()\nprint(len(s.channels), [m.name for m in r.iter_metadata()])";
    let py = crate::common::python()
        .args(["-c", script, recording.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&py.stdout);
    assert!(
        py.status.success() && text.contains("vservo.task"),
        "{text} {}",
        String::from_utf8_lossy(&py.stderr)
    );
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn under_baseline_errors_the_hybrid_stays_put_while_ecl_grows() {
    let (doc, out) = experiment("baseline", &["--at", "0.7", "--at", "1.5"]);
    for scale in ["+0.70", "+1.50"] {
        let hybrid = final_of(&doc, &format!("{scale}-hybrid-s1"), "true_e_t_mm");
        let ecl = final_of(&doc, &format!("{scale}-ecl-s1"), "true_e_t_mm");
        let k1 = final_of(&doc, &format!("{scale}-hybrid-s1"), "k1");
        eprintln!(
            "baseline x{scale}: true e_T hybrid {hybrid:.2} mm (K1 {k1:.3}), ECL {ecl:.2} mm"
        );
        assert!(hybrid < 2.0, "hybrid {hybrid} mm at x{scale}");
        // ECL's rigid model misses by centimetres (where it ends depends on
        // the LEDs it weighs as it creeps: 22.6 and 49.2 mm on this day).
        assert!(
            ecl > 15.0 && ecl > 10.0 * hybrid,
            "ECL {ecl} mm at x{scale}"
        );
        // For a pure baseline error K1 is the scale itself (eq. 9).
        let s: f64 = scale.parse().unwrap();
        assert!((k1 - s).abs() < 0.02, "K1 {k1} at x{scale}");
    }
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn the_verge_extension_holds_where_the_papers_linear_model_breaks() {
    let (doc, out) = experiment("verge", &["--at", "-0.07", "--at", "0.14"]);
    let get = |at: &str, c: &str, f: &str| final_of(&doc, &format!("{at}-{c}-s1"), f);
    for at in ["-0.07", "+0.14"] {
        let (t, theta) = (
            get(at, "hybrid-verge", "true_e_t_mm"),
            get(at, "hybrid-verge", "true_e_theta_rad"),
        );
        eprintln!("verge {at}: hybrid-verge true e_T {t:.2} mm, e_theta {theta:.4} rad");
        assert!(
            t < 3.0 && theta < 0.02,
            "hybrid-verge at {at}: {t} mm, {theta} rad"
        );
    }
    // Past ±0.05 rad the plain hybrid controller is off in position or in
    // angle while its own measurement says it is done.
    let far = get("+0.14", "hybrid", "true_e_t_mm");
    let (near_t, near_theta) = (
        get("-0.07", "hybrid", "true_e_t_mm"),
        get("-0.07", "hybrid", "true_e_theta_rad"),
    );
    eprintln!(
        "verge: hybrid true e_T {far:.2} mm at +0.14; {near_t:.2} mm, e_theta {near_theta:.4} rad at -0.07"
    );
    assert!(far > 15.0, "hybrid at +0.14: {far} mm");
    assert!(
        near_t > 5.0 || near_theta > 0.05,
        "hybrid at -0.07: {near_t} mm, {near_theta} rad"
    );
    let _ = std::fs::remove_dir_all(out);
}
