//! The trials of each experiment (section VI of the paper): which
//! controller, seed and scenario each one runs.

use anyhow::{Context, Result, bail};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use vservo_schemas::messages::Controller;
use vservo_schemas::{CameraSide, Preset, Scenario};
use vservo_sim::World;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Experiment {
    /// Table I: positioning accuracy of hybrid, ECL and EOL.
    Table1,
    /// Fig. 8: the gripper starts out of view, the left image is occluded from 6 s.
    Occlusion,
    /// Fig. 9: the calibrated baseline scaled from 0.7 to 1.5.
    Baseline,
    /// Fig. 10: the calibrated verge offset from -0.07 to +0.14 rad.
    Verge,
}

impl Experiment {
    pub fn name(self) -> &'static str {
        match self {
            Experiment::Table1 => "table1",
            Experiment::Occlusion => "occlusion",
            Experiment::Baseline => "baseline",
            Experiment::Verge => "verge",
        }
    }

    /// Trials per controller (and per swept value) unless --trials says.
    pub fn default_trials(self) -> usize {
        match self {
            Experiment::Table1 => 5,
            _ => 1,
        }
    }

    pub fn controllers(self) -> &'static [Controller] {
        match self {
            Experiment::Table1 => &[Controller::Hybrid, Controller::Ecl, Controller::Eol],
            Experiment::Occlusion => &[Controller::Hybrid],
            Experiment::Baseline => &[Controller::Hybrid, Controller::Ecl],
            Experiment::Verge => &[Controller::Hybrid, Controller::HybridVerge],
        }
    }

    /// The swept camera error and its values; None for table1 and occlusion.
    pub fn sweep(self) -> Option<(&'static str, Vec<f64>)> {
        match self {
            Experiment::Baseline => Some((
                "baseline scale",
                (0..9).map(|k| 0.7 + 0.1 * k as f64).collect(),
            )),
            Experiment::Verge => Some((
                "verge offset (rad)",
                vec![
                    -0.07, -0.05, -0.03, -0.01, 0.01, 0.03, 0.05, 0.07, 0.09, 0.11, 0.14,
                ],
            )),
            _ => None,
        }
    }
}

/// One trial: a task the experiment runs.
#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    /// Unique in the experiment, safe in file names.
    pub name: String,
    pub controller: Controller,
    pub seed: u64,
    /// The swept value (baseline scale, verge offset), if any.
    pub x: Option<f64>,
    pub scenario: Scenario,
}

/// Initial pose errors of about the paper's size: 100 mm and 0.25 rad.
const START_TRANSLATION_M: f64 = 0.1;
const START_ROTATION_RAD: f64 = 0.25;

/// Whether both cameras see both target markers at the start (the gripper
/// can hide one), as the vision service would find them.
fn target_in_view(world: &World, seed: u64) -> bool {
    let mut renderer = vservo_sim::Renderer::new(seed);
    let mut images = [image::RgbImage::new(1, 1), image::RgbImage::new(1, 1)];
    for (k, side) in [CameraSide::Left, CameraSide::Right]
        .into_iter()
        .enumerate()
    {
        world.render(&mut renderer, side, &mut images[k]);
    }
    let view = vservo_vision::ObjectTracker::default().observe(
        [&images[0], &images[1]],
        &world.calibrated_rig.cameras(),
        &world.gaze.w_h_c(),
    );
    view.a.is_some() && view.b.is_some()
}

/// A table1 scenario whose initial error has the paper's magnitude and a
/// direction drawn from `seed`; redrawn until the arm can reach the start
/// and both cameras see the gripper and the target there ("the camera and
/// target both initially visible").
fn table1_start(seed: u64) -> Result<Scenario> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7ab1_e1_5ea7);
    let mut direction = |length: f64| -> [f64; 3] {
        let v: Vector3<f64> = Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng));
        (v * (length / v.norm())).into()
    };
    for _ in 0..200 {
        let mut scenario = Preset::Table1.scenario();
        scenario.initial_error.translation_m = direction(START_TRANSLATION_M);
        scenario.initial_error.rotation_rad = direction(START_ROTATION_RAD);
        if World::new(&scenario, seed).is_ok_and(|w| target_in_view(&w, seed)) {
            return Ok(scenario);
        }
    }
    bail!(
        "no start pose for seed {seed} in 200 draws that the arm reaches with the gripper in view"
    )
}

/// The trials of `experiment`: `trials` seeds (1, 2, ...) per controller
/// and swept value, for `controllers` and at `values` (default: the
/// experiment's own).
pub fn plan(
    experiment: Experiment,
    trials: usize,
    controllers: &[Controller],
    values: &[f64],
) -> Result<Vec<Trial>> {
    anyhow::ensure!(trials > 0, "--trials must be at least 1");
    let controllers = match controllers.is_empty() {
        true => experiment.controllers(),
        false => controllers,
    };
    let mut out = Vec::new();
    let values: Vec<Option<f64>> = match (experiment.sweep(), values) {
        (None, []) => vec![None],
        (None, _) => bail!(
            "--at sets a swept value; {} sweeps none (baseline and verge do)",
            experiment.name()
        ),
        (Some((_, v)), []) => v.into_iter().map(Some).collect(),
        (Some((name, _)), v) => {
            let (lo, hi) = match experiment {
                Experiment::Baseline => (0.2, 5.0),
                _ => (-0.3, 0.3),
            };
            if let Some(bad) = v
                .iter()
                .find(|x| !(x.is_finite() && (lo..=hi).contains(*x)))
            {
                bail!("--at {bad}: the {name} must lie in {lo} to {hi}");
            }
            v.iter().copied().map(Some).collect()
        }
    };
    for x in values {
        for &controller in controllers {
            for seed in 1..=trials as u64 {
                let scenario = match (experiment, x) {
                    (Experiment::Table1, _) => table1_start(seed)
                        .with_context(|| format!("planning table1 trial {seed}"))?,
                    (Experiment::Occlusion, _) => Preset::Occlusion.scenario(),
                    (Experiment::Baseline, Some(scale)) => {
                        let mut s = Preset::Table1.scenario();
                        s.camera_error.baseline_scale = scale;
                        s.camera_error.verge_offset_rad = 0.0;
                        s
                    }
                    (Experiment::Verge, Some(offset)) => {
                        let mut s = Preset::Table1.scenario();
                        s.camera_error.baseline_scale = 1.0;
                        s.camera_error.verge_offset_rad = offset;
                        s
                    }
                    _ => unreachable!("sweeps have values"),
                };
                let at = x.map(|x| format!("{x:+.2}-")).unwrap_or_default();
                out.push(Trial {
                    name: format!("{at}{}-s{seed}", controller.name()),
                    controller,
                    seed,
                    x,
                    scenario,
                });
            }
        }
    }
    Ok(out)
}
