//! The experiments' plans: what the paper ran, trial by trial.

use vservo_cli::experiment::{Experiment, Request, plan, plan_request};
use vservo_schemas::messages::Controller;

#[test]
fn table1_runs_five_starts_of_the_papers_size_for_each_controller() {
    let trials = plan(Experiment::Table1, 5, &[], &[]).unwrap();
    assert_eq!(trials.len(), 15);
    let mut starts = Vec::new();
    for t in &trials {
        let e = &t.scenario.initial_error;
        let norm = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!((norm(e.translation_m) - 0.1).abs() < 1e-12, "{}", t.name);
        assert!((norm(e.rotation_rad) - 0.25).abs() < 1e-12, "{}", t.name);
        // The same start for every controller at a seed, another at each seed.
        let start = (t.seed, e.translation_m, e.rotation_rad);
        if !starts
            .iter()
            .any(|s: &(u64, [f64; 3], [f64; 3])| s.0 == t.seed)
        {
            assert!(starts.iter().all(|s| s.1 != start.1), "seed {}", t.seed);
            starts.push(start);
        }
        assert!(starts.contains(&start), "{}", t.name);
    }
    assert_eq!(starts.len(), 5);
    let of = |c: Controller| trials.iter().filter(|t| t.controller == c).count();
    assert_eq!(
        [
            of(Controller::Hybrid),
            of(Controller::Ecl),
            of(Controller::Eol)
        ],
        [5; 3]
    );
    // Planning is a pure function of the seeds.
    let again = plan(Experiment::Table1, 5, &[], &[]).unwrap();
    for (a, b) in trials.iter().zip(&again) {
        assert_eq!(a.scenario, b.scenario);
    }
}

#[test]
fn the_sweeps_cover_the_papers_ranges() {
    let baseline = plan(Experiment::Baseline, 1, &[], &[]).unwrap();
    let scales: Vec<f64> = baseline
        .iter()
        .filter(|t| t.controller == Controller::Hybrid)
        .map(|t| t.scenario.camera_error.baseline_scale)
        .collect();
    assert!(scales.len() >= 9, "{scales:?}");
    assert!((scales[0] - 0.7).abs() < 1e-9 && (scales[scales.len() - 1] - 1.5).abs() < 1e-9);
    assert!(
        baseline
            .iter()
            .all(|t| t.scenario.camera_error.verge_offset_rad == 0.0)
    );
    assert_eq!(baseline.len(), 2 * scales.len(), "hybrid and ECL");

    let verge = plan(Experiment::Verge, 1, &[], &[]).unwrap();
    let offsets: Vec<f64> = verge
        .iter()
        .filter(|t| t.controller == Controller::HybridVerge)
        .map(|t| t.scenario.camera_error.verge_offset_rad)
        .collect();
    assert!(offsets.len() >= 8, "{offsets:?}");
    assert_eq!((offsets[0], offsets[offsets.len() - 1]), (-0.07, 0.14));
    assert!(
        verge
            .iter()
            .all(|t| t.scenario.camera_error.baseline_scale == 1.0)
    );
    assert_eq!(verge.len(), 2 * offsets.len(), "hybrid and hybrid-verge");

    let occlusion = plan(Experiment::Occlusion, 2, &[], &[]).unwrap();
    assert_eq!(occlusion.len(), 2);
    assert!(
        occlusion
            .iter()
            .all(|t| !t.scenario.gripper_visible_at_start)
    );
    assert!(occlusion.iter().all(|t| !t.scenario.occlusions.is_empty()));
}

#[test]
fn a_plan_takes_chosen_values_and_controllers_and_refuses_bad_ones() {
    let some = plan(
        Experiment::Verge,
        2,
        &[Controller::HybridVerge],
        &[-0.02, 0.1],
    )
    .unwrap();
    let names: Vec<&str> = some.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "-0.02-hybrid-verge-s1",
            "-0.02-hybrid-verge-s2",
            "+0.10-hybrid-verge-s1",
            "+0.10-hybrid-verge-s2"
        ]
    );
    let err = |r: Result<Vec<_>, _>| format!("{:#}", r.unwrap_err());
    assert!(err(plan(Experiment::Table1, 1, &[], &[1.0])).contains("table1 sweeps none"));
    assert!(err(plan(Experiment::Baseline, 1, &[], &[f64::NAN])).contains("baseline scale"));
    assert!(err(plan(Experiment::Verge, 1, &[], &[0.5])).contains("-0.3 to 0.3"));
    assert!(err(plan(Experiment::Table1, 0, &[], &[])).contains("--trials"));
}

#[test]
fn the_command_line_names_a_bad_argument() {
    for (args, needle) in [
        (&["experiment", "fig11"][..], "fig11"),
        (
            &["experiment", "verge", "--controller", "pid"],
            "invalid value 'pid' for '--controller",
        ),
        (&["experiment", "verge", "--at", "abc"], "abc"),
        (&["experiment", "verge", "--local", "0"], "no workers"),
    ] {
        let (ok, _, err) = crate::vservo(args);
        assert!(!ok, "{args:?}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn a_campaign_runs_every_controller_on_the_same_scenes() {
    let request = Request {
        scenes: Some(3),
        ..Request::default()
    };
    let trials = plan_request(Experiment::Campaign, &request).unwrap();
    let names: Vec<&str> = trials.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "s0000-hybrid-verge",
            "s0000-hybrid",
            "s0001-hybrid-verge",
            "s0001-hybrid",
            "s0002-hybrid-verge",
            "s0002-hybrid"
        ]
    );
    for pair in trials.chunks(2) {
        let (a, b) = (&pair[0], &pair[1]);
        assert_eq!((&a.scenario, a.seed), (&b.scenario, b.seed), "{}", a.name);
        assert_eq!(a.scene, b.scene);
        a.scenario.validate().unwrap();
        assert_eq!(
            a.scene.as_ref().unwrap().campaign_seed,
            1,
            "the default seed"
        );
    }
    assert_ne!(trials[0].scenario, trials[2].scenario);
    // Another seed draws other scenes; a chosen controller runs alone.
    let other = plan_request(
        Experiment::Campaign,
        &Request {
            scenes: Some(3),
            seed: Some(2),
            controllers: vec![Controller::Ecl],
            ..Request::default()
        },
    )
    .unwrap();
    assert_eq!(other.len(), 3);
    assert!(other.iter().all(|t| t.controller == Controller::Ecl));
    assert_ne!(other[0].scenario, trials[0].scenario);
    // The paper's experiments plan as they did.
    let table1 = plan_request(Experiment::Table1, &Request::default()).unwrap();
    assert_eq!(table1.len(), 15);
    assert!(table1.iter().all(|t| t.scene.is_none()));
}

#[test]
fn the_command_line_refuses_flags_an_experiment_does_not_take() {
    for (args, needle) in [
        (&["experiment", "campaign", "--scenes", "0"][..], "--scenes"),
        (&["experiment", "campaign", "--scenes", "many"], "--scenes"),
        (&["experiment", "campaign", "--trials", "2"], "--trials"),
        (&["experiment", "campaign", "--at", "0.01"], "--at"),
        (&["experiment", "campaign", "--seed", "x"], "--seed"),
        (
            &[
                "experiment",
                "campaign",
                "--controller",
                "hybrid",
                "--controller",
                "hybrid",
            ],
            "--controller hybrid is given twice",
        ),
        (
            &["experiment", "campaign", "--keep-recordings", "some"],
            "--keep-recordings",
        ),
        (&["experiment", "table1", "--scenes", "3"], "--scenes"),
        (&["experiment", "verge", "--seed", "2"], "--seed"),
    ] {
        let (ok, _, err) = crate::vservo(args);
        assert!(!ok, "{args:?}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}
