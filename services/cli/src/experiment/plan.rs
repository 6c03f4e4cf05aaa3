//! The trials of each experiment (section VI of the paper, and the
//! robustness campaign): which controller, seed and scenario each one runs.

use anyhow::{Context, Result, bail};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal, UnitCircle, UnitSphere};
use serde::Serialize;
use vservo_schemas::messages::Controller;
use vservo_schemas::scenario::{IMAGE_HEIGHT, IMAGE_WIDTH, Occlusion, PoseError, TargetSetup};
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
    /// Robustness: random scenes (every scenario field drawn), each run by
    /// every controller.
    Campaign,
}

impl Experiment {
    pub fn name(self) -> &'static str {
        match self {
            Experiment::Table1 => "table1",
            Experiment::Occlusion => "occlusion",
            Experiment::Baseline => "baseline",
            Experiment::Verge => "verge",
            Experiment::Campaign => "campaign",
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
            Experiment::Campaign => &[Controller::HybridVerge, Controller::Hybrid],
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
    /// What the campaign drew for this trial's scene.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scene: Option<SceneInfo>,
}

/// Initial pose errors of about the paper's size: 100 mm and 0.25 rad.
const START_TRANSLATION_M: f64 = 0.1;
const START_ROTATION_RAD: f64 = 0.25;

/// Exposures of the start that `target_in_view` looks at: the tracker
/// takes a marker only from a view where it looks whole, and the pixel
/// noise of one exposure can move an edge pixel.
const START_EXPOSURES: u64 = 5;

/// Whether both cameras see both target markers at the start (the gripper
/// can hide one), as the vision service would find them over its first
/// frames.
fn target_in_view(world: &mut World, seed: u64) -> bool {
    let mut renderer = vservo_sim::Renderer::new(seed);
    let mut images = [image::RgbImage::new(1, 1), image::RgbImage::new(1, 1)];
    let mut tracker = vservo_vision::ObjectTracker::default();
    let exposed = world.exposure;
    let seen = (0..START_EXPOSURES).any(|exposure| {
        world.exposure = exposure;
        for (k, side) in [CameraSide::Left, CameraSide::Right]
            .into_iter()
            .enumerate()
        {
            world.render(&mut renderer, side, &mut images[k]);
        }
        let view = tracker.observe(
            [&images[0], &images[1]],
            &world.calibrated_rig.cameras(),
            &world.gaze.w_h_c(),
            None,
        );
        view.w_h_o.is_some()
    });
    world.exposure = exposed;
    seen
}

/// A table1 scenario whose initial error has the paper's magnitude and a
/// direction drawn from `seed`; redrawn until the arm can reach the start
/// and both cameras see the gripper and the target there ("the camera and
/// target both initially visible").
fn table1_start(seed: u64) -> Result<Scenario> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x007a_b1e1_5ea7);
    let mut direction = |length: f64| -> [f64; 3] {
        let v: Vector3<f64> = Vector3::from_fn(|_, _| StandardNormal.sample(&mut rng));
        (v * (length / v.norm())).into()
    };
    for _ in 0..200 {
        let mut scenario = Preset::Table1.scenario();
        scenario.initial_error.translation_m = direction(START_TRANSLATION_M);
        scenario.initial_error.rotation_rad = direction(START_ROTATION_RAD);
        if World::new(&scenario, seed).is_ok_and(|mut w| target_in_view(&mut w, seed)) {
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
    anyhow::ensure!(
        experiment != Experiment::Campaign,
        "campaign is planned by scenes (campaign()), not trials"
    );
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
                    scene: None,
                });
            }
        }
    }
    Ok(out)
}

/// What the command line asks of a plan; None takes the experiment's default.
#[derive(Debug, Clone, Default)]
pub struct Request {
    pub trials: Option<usize>,
    pub scenes: Option<usize>,
    pub seed: Option<u64>,
    pub controllers: Vec<Controller>,
    pub values: Vec<f64>,
}

/// The trials the command line asks for; a flag the experiment does not
/// take is refused by name.
pub fn plan_request(experiment: Experiment, r: &Request) -> Result<Vec<Trial>> {
    if let Some(c) = r
        .controllers
        .iter()
        .enumerate()
        .find_map(|(k, c)| r.controllers[..k].contains(c).then_some(c))
    {
        bail!("--controller {} is given twice", c.name());
    }
    match experiment {
        Experiment::Campaign => {
            if r.trials.is_some() {
                bail!(
                    "--trials does not apply to campaign: each scene is one trial per controller; give --scenes N"
                );
            }
            if !r.values.is_empty() {
                bail!(
                    "--at does not apply to campaign: it sweeps nothing, its scenes draw every scenario field (--scenes, --seed)"
                );
            }
            campaign(
                r.scenes.unwrap_or(CAMPAIGN_SCENES),
                r.seed.unwrap_or(CAMPAIGN_SEED),
                &r.controllers,
            )
        }
        _ => {
            if r.scenes.is_some() {
                bail!(
                    "--scenes applies to campaign only; {} takes --trials",
                    experiment.name()
                );
            }
            if r.seed.is_some() {
                bail!(
                    "--seed applies to campaign only; {} runs the seeds 1 to --trials",
                    experiment.name()
                );
            }
            plan(
                experiment,
                r.trials.unwrap_or(experiment.default_trials()),
                &r.controllers,
                &r.values,
            )
        }
    }
}

/// Scenes of a campaign unless --scenes says.
pub const CAMPAIGN_SCENES: usize = 200;
/// The campaign seed unless --seed says.
pub const CAMPAIGN_SEED: u64 = 1;
/// Draws per scene before the generator gives up.
const MAX_START_DRAWS: u32 = 1000;
const MAX_TARGET_DRAWS: u32 = 100;

/// The campaign's trials: scenes 0 to `scenes` − 1 of `seed`, each run by
/// every controller (default hybrid-verge and hybrid) on the same scenario
/// and task seed; named `s<scene>-<controller>`.
pub fn campaign(scenes: usize, seed: u64, controllers: &[Controller]) -> Result<Vec<Trial>> {
    anyhow::ensure!(scenes > 0, "--scenes must be at least 1");
    let controllers = match controllers.is_empty() {
        true => Experiment::Campaign.controllers(),
        false => controllers,
    };
    let mut out = Vec::with_capacity(scenes * controllers.len());
    for index in 0..scenes {
        let (scenario, info) = campaign_scene(seed, index)
            .with_context(|| format!("planning scene {index} of campaign seed {seed}"))?;
        for &controller in controllers {
            out.push(Trial {
                name: format!("s{index:04}-{}", controller.name()),
                controller,
                seed: info.task_seed,
                x: None,
                scenario: scenario.clone(),
                scene: Some(info.clone()),
            });
        }
    }
    Ok(out)
}

/// Where a campaign scene's gripper starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StartKind {
    /// Near the goal, where the cameras see the gripper (unless its LEDs
    /// face away, see [`SceneInfo::leds_at_goal`]).
    InView,
    /// Far to the side or back, where the cameras mostly do not see it.
    OutOfView,
    /// A few cm over the target, where the gripper may hide a marker.
    AboveTarget,
}

impl StartKind {
    pub const ALL: [StartKind; 3] = [
        StartKind::InView,
        StartKind::OutOfView,
        StartKind::AboveTarget,
    ];

    pub fn name(self) -> &'static str {
        match self {
            StartKind::InView => "in_view",
            StartKind::OutOfView => "out_of_view",
            StartKind::AboveTarget => "above_target",
        }
    }
}

/// What a campaign scene drew beyond its scenario, and what its start looks like.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneInfo {
    /// The campaign seed and the scene's index: the scene's key.
    pub campaign_seed: u64,
    pub index: usize,
    /// The task seed (image noise, distractors, backdrop, encoder noise).
    pub task_seed: u64,
    pub start: StartKind,
    /// Targets drawn again because the arm cannot reach their goal pose.
    pub target_redraws: u32,
    /// Starts drawn again: out of the arm's reach, or seen in part (one
    /// camera only, or fewer than 3 LEDs).
    pub redraws: u32,
    /// LEDs each camera (left, right) sees at t = 0.
    pub leds_at_start: [usize; 2],
    /// LEDs each camera would see with the gripper at the goal (fewer than
    /// 3: the LEDs face away, so the last stretch is servoed blind).
    pub leds_at_goal: [usize; 2],
    /// A target marker not found in a camera's start image (the gripper is
    /// in the way): the vision service cannot place the target at first.
    pub target_hidden_at_start: bool,
    /// Yaw of A→B about W's vertical, relative to the line of sight from
    /// the head to A (rad, −π to π): 0 B straight behind A, ±π/2 across the view.
    pub ab_yaw_rad: f64,
    /// |camera_error.verge_offset_rad|.
    pub verge_error_rad: f64,
    /// Why no controller can finish the scene, if so: a camera occluded
    /// whole from before the target's first stereo view to the end (the
    /// first view comes later when the gripper hides a marker at the
    /// start), or both cameras at once (the generator redraws those).
    pub impossible: Option<String>,
}

/// Scene `index` of campaign `seed`: every scenario field drawn from a
/// ChaCha8 stream keyed by (seed, index), so the same pair gives the same
/// scene bit for bit. In the order drawn (U = uniform):
///
/// - task seed: U over u32;
/// - `target.a_w_m` (W, m): x U[−0.10, 0.20], y U[0.22, 0.38], z U[0.50, 0.72];
/// - `target.b_minus_a_m`: length U[0.04, 0.08] m, elevation U[−0.3, 0.3]
///   rad, and B left of A turned about W's vertical by U[−1.2, 1.2] rad
///   (towards or away from the head): the grasp frame's x is O's, so a bar
///   with B to the right of A would turn the gripper's LEDs away from the
///   cameras at the goal, where no visual servo can see them;
/// - `camera_error`: baseline_scale U[0.7, 1.5], verge_offset_rad
///   U[−0.07, 0.07], focal_scale U[0.97, 1.03];
/// - `hand_eye_error`: translation uniform direction, length U[0, 0.03] m;
///   rotation uniform axis, angle U[0, 0.05] rad;
/// - `kinematic_error.joint_offset_rad`: each U[−0.02, 0.02];
/// - `noise`: pixel_sigma_px U[0, 6], joint_sigma_rad U[0, 0.001];
/// - `distractors`: U{0..8};
/// - `occlusions`: U{0, 1, 2} of them, see [`occlusion`]; a second
///   full-frame one on the other camera that would overlap the first in
///   time is drawn again, so one camera always sees;
/// - `max_time_s` 30; `head` the default;
/// - the start (`initial_error`, ᴼH_G at t = 0), see [`start`]: in view
///   with probability 0.5, out of view 0.25, above the target 0.25.
///
/// A target whose goal pose the arm cannot reach is drawn again (after the
/// occlusions, before the start). A start the arm cannot reach, or one the
/// cameras see in part (only one camera, or fewer than 3 LEDs: the sim
/// refuses either flag) is drawn again with the next draws of the stream,
/// of the same kind; a start where the gripper hides a target marker is
/// kept. `gripper_visible_at_start` is what the geometry says, so the kind
/// names where a start was drawn, not what the cameras see: where the A→B
/// line points to the right the gripper at the goal turns its LEDs away
/// from the head, and an in-view start there is seen by neither camera.
pub fn campaign_scene(seed: u64, index: usize) -> Result<(Scenario, SceneInfo)> {
    use std::f64::consts::PI;
    use vservo_schemas::scenario::{CameraError, KinematicError, Noise};

    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&(index as u64).to_le_bytes());
    let mut rng = ChaCha8Rng::from_seed(key);
    let task_seed = u64::from(rng.random::<u32>());

    let target = draw_target(&mut rng);
    let camera_error = CameraError {
        baseline_scale: rng.random_range(0.7..=1.5),
        verge_offset_rad: rng.random_range(-0.07..=0.07),
        focal_scale: rng.random_range(0.97..=1.03),
    };
    let hand_eye_error = PoseError {
        translation_m: ball(&mut rng, 0.0, 0.03),
        rotation_rad: ball(&mut rng, 0.0, 0.05),
    };
    let kinematic_error = KinematicError {
        joint_offset_rad: std::array::from_fn(|_| rng.random_range(-0.02..=0.02)),
    };
    let noise = Noise {
        pixel_sigma_px: rng.random_range(0.0..=6.0),
        joint_sigma_rad: rng.random_range(0.0..=0.001),
    };
    let distractors = rng.random_range(0..=8);
    let count = rng.random_range(0..=2);
    let mut occlusions = Vec::new();
    while occlusions.len() < count {
        let o = occlusion(&mut rng);
        let mut with = occlusions.clone();
        with.push(o);
        if both_blind(&with).is_none() {
            occlusions = with;
        }
    }
    let mut scenario = Scenario {
        initial_error: PoseError::default(),
        camera_error,
        hand_eye_error,
        kinematic_error,
        noise,
        distractors,
        occlusions,
        gripper_visible_at_start: true,
        max_time_s: 30.0,
        head: Default::default(),
        target,
    };
    // A goal out of the arm's reach is no scenario: the target is drawn again.
    let (mut target_redraws, mut goal) = (0, World::build(&scenario, task_seed));
    while goal.is_err() {
        target_redraws += 1;
        if target_redraws >= MAX_TARGET_DRAWS {
            bail!("no target in {MAX_TARGET_DRAWS} draws whose goal pose the arm reaches");
        }
        scenario.target = draw_target(&mut rng);
        goal = World::build(&scenario, task_seed);
    }
    let leds_at_goal = goal.map(|w| leds_seen(&w))?;

    let kind = match rng.random::<f64>() {
        u if u < 0.5 => StartKind::InView,
        u if u < 0.75 => StartKind::OutOfView,
        _ => StartKind::AboveTarget,
    };
    let (mut redraws, mut unreachable) = (0, 0);
    let (mut world, leds_at_start) = loop {
        scenario.initial_error = start(kind, &mut rng, &scenario);
        match World::build(&scenario, task_seed) {
            Ok(world) => {
                let leds = leds_seen(&world);
                let seen = leds.iter().all(|&n| n >= 3);
                let unseen = leds.iter().all(|&n| n == 0);
                if seen || unseen {
                    scenario.gripper_visible_at_start = seen;
                    break (world, leds);
                }
            }
            Err(_) => unreachable += 1,
        }
        redraws += 1;
        if redraws >= MAX_START_DRAWS {
            bail!(
                "no {} start in {MAX_START_DRAWS} draws: {unreachable} out of the arm's reach, {} seen only in part",
                kind.name(),
                redraws - unreachable
            );
        }
    };
    scenario
        .validate()
        .context("the generator drew an invalid scenario")?;

    let [a, d] = [scenario.target.a_w_m, scenario.target.b_minus_a_m];
    let ab_yaw_rad = (d[0].atan2(d[2]) - a[0].atan2(a[2]) + PI).rem_euclid(2.0 * PI) - PI;
    let info_hidden = !target_in_view(&mut world, task_seed);
    let info = SceneInfo {
        campaign_seed: seed,
        index,
        task_seed,
        start: kind,
        target_redraws,
        redraws,
        leds_at_start,
        leds_at_goal,
        target_hidden_at_start: info_hidden,
        ab_yaw_rad,
        verge_error_rad: scenario.camera_error.verge_offset_rad.abs(),
        impossible: both_blind(&scenario.occlusions)
            .map(|(from, to)| {
                format!(
                    "both cameras fully occluded from {from:.2} s to {}",
                    to.map_or("the end".into(), |t| format!("{t:.2} s"))
                )
            })
            .or_else(|| never_stereo(&scenario.occlusions, info_hidden))
            .or_else(|| markers_never_apart(&world)),
    };
    Ok((scenario, info))
}

/// Marker A in a box around the table1 target; A→B any horizontal way,
/// tilted a little (see [`campaign_scene`]).
/// How far the AB line turns from lying across the view, B left of A (rad).
const AB_TURN_RAD: f64 = 1.2;

fn draw_target(rng: &mut ChaCha8Rng) -> TargetSetup {
    use std::f64::consts::PI;
    let a_w_m = [
        rng.random_range(-0.10..=0.20),
        rng.random_range(0.22..=0.38),
        rng.random_range(0.50..=0.72),
    ];
    let (length, yaw, elevation): (f64, f64, f64) = (
        rng.random_range(0.04..=0.08),
        -PI / 2.0 + rng.random_range(-AB_TURN_RAD..=AB_TURN_RAD),
        rng.random_range(-0.3..=0.3),
    );
    // Yaw 0 points along W's z (away from the head), π/2 along W's x.
    TargetSetup {
        a_w_m,
        b_minus_a_m: [
            length * elevation.cos() * yaw.sin(),
            length * elevation.sin(),
            length * elevation.cos() * yaw.cos(),
        ],
    }
}

/// LEDs each camera (left, right) sees now.
fn leds_seen(world: &World) -> [usize; 2] {
    [CameraSide::Left, CameraSide::Right]
        .map(|side| world.led_truth(side).visible.iter().filter(|v| **v).count())
}

/// A vector of uniform direction and length U[lo, hi].
fn ball(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> [f64; 3] {
    let d: [f64; 3] = UnitSphere.sample(rng);
    (Vector3::from(d) * rng.random_range(lo..=hi)).into()
}

/// One campaign start ᴼH_G (translation in O's axes; O's z is W's down):
///
/// - in view: translation uniform direction, length U[0.03, 0.15] m;
///   rotation uniform axis, angle U[0.05, 0.35] rad;
/// - out of view: translation of length U[0.20, 0.40] m along
///   (cos φ, v, −sin φ) in W (normalised), φ U[0, π] (right, back towards
///   the head, left; never further away), v U[−0.3, 0.1] (mostly level,
///   tending up); rotation as in view;
/// - above the target: O-z U[−0.08, −0.03] m (up), lateral (O's x, y)
///   uniform direction, length U[0, 0.02] m; rotation uniform axis, angle
///   U[0, 0.2] rad.
fn start(kind: StartKind, rng: &mut ChaCha8Rng, scenario: &Scenario) -> PoseError {
    use std::f64::consts::PI;
    match kind {
        StartKind::InView => PoseError {
            translation_m: ball(rng, 0.03, 0.15),
            rotation_rad: ball(rng, 0.05, 0.35),
        },
        StartKind::OutOfView => {
            let phi = rng.random_range(0.0..=PI);
            let v = rng.random_range(-0.3..=0.1);
            let length = rng.random_range(0.20..=0.40);
            let w = Vector3::new(phi.cos(), v, -phi.sin()).normalize() * length;
            let t = scenario.target;
            let a = nalgebra::Point3::from(t.a_w_m);
            let w_h_o = vservo_sim::target::object_frame(&a, &(a + Vector3::from(t.b_minus_a_m)));
            PoseError {
                translation_m: (w_h_o.rotation.inverse() * w).into(),
                rotation_rad: ball(rng, 0.05, 0.35),
            }
        }
        StartKind::AboveTarget => {
            let [x, y]: [f64; 2] = UnitCircle.sample(rng);
            let lateral = rng.random_range(0.0..=0.02);
            let up = rng.random_range(0.03..=0.08);
            PoseError {
                translation_m: [x * lateral, y * lateral, -up],
                rotation_rad: ball(rng, 0.0, 0.2),
            }
        }
    }
}

/// One campaign occlusion: a camera left or right with probability 0.5;
/// the full frame with probability 0.5, else a rectangle covering
/// U[0.10, 0.60] of the image, its width fraction U[area, 1] (the height
/// follows), placed uniformly; from_s U[0, 15] s; to_s null (until the
/// end) with probability 0.5, else from_s + U[1, 8] s.
fn occlusion(rng: &mut ChaCha8Rng) -> Occlusion {
    let (w, h) = (IMAGE_WIDTH as f64, IMAGE_HEIGHT as f64);
    let camera = match rng.random_bool(0.5) {
        true => CameraSide::Left,
        false => CameraSide::Right,
    };
    let rect_px = match rng.random_bool(0.5) {
        true => [0.0, 0.0, w, h],
        false => {
            let area = rng.random_range(0.10..=0.60);
            let fw = rng.random_range(area..=1.0);
            let fh = area / fw;
            let x0 = rng.random_range(0.0..=1.0 - fw) * w;
            let y0 = rng.random_range(0.0..=1.0 - fh) * h;
            [x0, y0, (x0 + fw * w).min(w), (y0 + fh * h).min(h)]
        }
    };
    let from_s = rng.random_range(0.0..=15.0);
    let to_s = rng
        .random_bool(0.5)
        .then(|| from_s + rng.random_range(1.0..=8.0));
    Occlusion {
        camera,
        from_s,
        to_s,
        rect_px,
    }
}

/// The first time span in which both cameras are occluded whole, if any.
/// The initialisation's first stereo view of the target comes within this
/// time of the start (s).
const FIRST_VIEW_S: f64 = 0.5;

/// When both cameras can first see the target whole (s): at the
/// initialisation's first view, or, when the gripper hides a marker at the
/// start, once the control service has lifted it clear (nothing else moves
/// the arm before the target is found).
fn first_view_s(hidden_at_start: bool) -> f64 {
    let c = vservo_control::ControlConfig::default();
    match hidden_at_start {
        false => FIRST_VIEW_S,
        true => FIRST_VIEW_S + c.clear_height_m / c.clear_speed_m_s,
    }
}

/// A camera occluded whole from before the first view of the target to the
/// end: no stereo pair ever triangulates the target, so no controller can
/// know where it is.
fn never_stereo(occlusions: &[Occlusion], hidden_at_start: bool) -> Option<String> {
    let full = |o: &Occlusion| o.rect_px == [0.0, 0.0, IMAGE_WIDTH as f64, IMAGE_HEIGHT as f64];
    let first = first_view_s(hidden_at_start);
    occlusions
        .iter()
        .find(|o| full(o) && o.from_s < first && o.to_s.is_none())
        .map(|o| {
            let why = match hidden_at_start {
                true => format!(
                    "before the gripper, hiding a marker at the start, has risen clear ({first:.2} s)"
                ),
                false => "before its first view".to_string(),
            };
            format!(
                "the {} camera is fully occluded from {:.2} s to the end, {why}: the target is never seen by both cameras",
                o.camera.name(),
                o.from_s
            )
        })
}

/// At the best gaze, the markers' centres closer than this share of their
/// radii's sum make the scene impossible. Vision needs them 3 px further
/// apart than touching; the share leaves room for gazes the grid misses (two
/// campaign scenes at 0.93 and 0.99 saw the target).
const MARKERS_APART_SHARE: f64 = 0.9;
/// The gazes tried: this far in pan and tilt from looking at the target (rad).
const GAZE_SPAN_RAD: [f64; 2] = [0.4, 0.3];
const GAZE_STEP_RAD: f64 = 0.02;

/// A camera in which one marker's disc overlaps the other's from every
/// gaze that holds both in the image: the farther is never seen whole, so
/// the target is never triangulated. The head turns about W's origin, so the
/// cameras' centres move with the gaze and the overlap with them: a start
/// view alone cannot tell (markers that overlapped by under a pixel there
/// came apart as the head turned, in three campaign scenes that converged).
fn markers_never_apart(world: &World) -> Option<String> {
    use vservo_sim::Gaze;
    use vservo_sim::target::MARKER_RADIUS_M;
    let (a, b) = (world.target.a, world.target.b);
    let looking = Gaze::looking_at(&nalgebra::center(&a, &b));
    let steps = GAZE_SPAN_RAD.map(|span| (span / GAZE_STEP_RAD).round() as i32);
    [CameraSide::Left, CameraSide::Right]
        .into_iter()
        .find_map(|side| {
            let camera = world.true_rig.camera(side);
            let intr = camera.intrinsics;
            let disc = |w_h_c: &nalgebra::Isometry3<f64>, x: &nalgebra::Point3<f64>| {
                let c = camera.cam_h_w(w_h_c) * x;
                let uv = intr.project(&c)?;
                let r = intr.fx * MARKER_RADIUS_M / c.z;
                let inside = uv.x - r >= 0.0
                    && uv.y - r >= 0.0
                    && uv.x + r <= (intr.width - 1) as f64
                    && uv.y + r <= (intr.height - 1) as f64;
                inside.then_some((uv, r))
            };
            let mut best: Option<f64> = None;
            for i in -steps[0]..=steps[0] {
                for j in -steps[1]..=steps[1] {
                    let w_h_c = Gaze {
                        pan: looking.pan + i as f64 * GAZE_STEP_RAD,
                        tilt: looking.tilt + j as f64 * GAZE_STEP_RAD,
                    }
                    .w_h_c();
                    if let (Some((ua, ra)), Some((ub, rb))) = (disc(&w_h_c, &a), disc(&w_h_c, &b)) {
                        let apart = (ua - ub).norm() / (ra + rb);
                        best = Some(best.map_or(apart, |x: f64| x.max(apart)));
                    }
                }
            }
            best.filter(|&apart| apart < MARKERS_APART_SHARE).map(|apart| {
                format!(
                    "the markers' discs overlap in the {} camera from every gaze that holds both (their centres {:.0} % of their radii's sum apart at best): neither is ever seen whole and apart",
                    side.name(),
                    apart * 100.0
                )
            })
        })
}

fn both_blind(occlusions: &[Occlusion]) -> Option<(f64, Option<f64>)> {
    let full = |o: &Occlusion| o.rect_px == [0.0, 0.0, IMAGE_WIDTH as f64, IMAGE_HEIGHT as f64];
    let end = |o: &Occlusion| o.to_s.unwrap_or(f64::INFINITY);
    let mut spans = Vec::new();
    for (k, a) in occlusions.iter().enumerate() {
        for b in &occlusions[k + 1..] {
            let (from, to) = (a.from_s.max(b.from_s), end(a).min(end(b)));
            if full(a) && full(b) && a.camera != b.camera && from < to {
                spans.push((from, to.is_finite().then_some(to)));
            }
        }
    }
    spans.into_iter().min_by(|x, y| x.0.total_cmp(&y.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm(v: [f64; 3]) -> f64 {
        Vector3::from(v).norm()
    }

    /// Collects a drawn quantity and checks it stays in [lo, hi] and spans it.
    struct Range {
        name: &'static str,
        lo: f64,
        hi: f64,
        seen: Vec<f64>,
    }

    impl Range {
        fn new(name: &'static str, lo: f64, hi: f64) -> Range {
            Range {
                name,
                lo,
                hi,
                seen: Vec::new(),
            }
        }

        fn check(&self) {
            let (name, lo, hi) = (self.name, self.lo, self.hi);
            assert!(
                self.seen.len() >= 10,
                "{name}: only {} draws",
                self.seen.len()
            );
            let min = self.seen.iter().copied().fold(f64::INFINITY, f64::min);
            let max = self.seen.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let slack = 1e-12;
            assert!(
                min >= lo - slack && max <= hi + slack,
                "{name}: {min} to {max} leaves [{lo}, {hi}]"
            );
            let near = 0.1 * (hi - lo);
            assert!(
                min < lo + near && max > hi - near,
                "{name}: {min} to {max} does not span [{lo}, {hi}]"
            );
        }
    }

    #[test]
    fn campaign_scenes_are_valid_and_span_every_documented_range() {
        let mut r: Vec<Range> = [
            ("a_w_m x", -0.10, 0.20),
            ("a_w_m y", 0.22, 0.38),
            ("a_w_m z", 0.50, 0.72),
            ("AB length", 0.04, 0.08),
            ("AB elevation", -0.3, 0.3),
            (
                "AB yaw",
                -std::f64::consts::FRAC_PI_2 - AB_TURN_RAD,
                -std::f64::consts::FRAC_PI_2 + AB_TURN_RAD,
            ),
            ("baseline_scale", 0.7, 1.5),
            ("verge_offset_rad", -0.07, 0.07),
            ("focal_scale", 0.97, 1.03),
            ("hand-eye translation", 0.0, 0.03),
            ("hand-eye rotation", 0.0, 0.05),
            ("joint offset", -0.02, 0.02),
            ("pixel_sigma_px", 0.0, 6.0),
            ("joint_sigma_rad", 0.0, 0.001),
            ("distractors", 0.0, 8.0),
            ("occlusions", 0.0, 2.0),
            ("partial occlusion area", 0.10, 0.60),
            ("occlusion from_s", 0.0, 15.0),
            ("occlusion length", 1.0, 8.0),
            ("in-view translation", 0.03, 0.15),
            ("in-view rotation", 0.05, 0.35),
            ("out-of-view translation", 0.20, 0.40),
            ("out-of-view rotation", 0.05, 0.35),
            ("above: height", 0.03, 0.08),
            ("above: lateral", 0.0, 0.02),
            ("above: rotation", 0.0, 0.2),
        ]
        .into_iter()
        .map(|(n, lo, hi)| Range::new(n, lo, hi))
        .collect();
        let mut at = |name: &str, x: f64| {
            r.iter_mut()
                .find(|r| r.name == name)
                .expect("a range")
                .seen
                .push(x)
        };
        let (mut kinds, mut flags, mut hidden, mut full, mut open) = (vec![], vec![], 0, 0, 0);
        let mut overlapping = 0;
        for seed in [1, 2] {
            for index in 0..150 {
                let (s, info) = campaign_scene(seed, index).unwrap();
                let name = format!("seed {seed} scene {index}");
                s.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
                // The flag is what the geometry says, so the sim accepts it.
                let world =
                    World::new(&s, info.task_seed).unwrap_or_else(|e| panic!("{name}: {e}"));
                assert_eq!((info.campaign_seed, info.index), (seed, index));
                assert_eq!(
                    info.impossible,
                    never_stereo(&s.occlusions, info.target_hidden_at_start)
                        .or_else(|| markers_never_apart(&world)),
                    "{name}"
                );
                overlapping += usize::from(markers_never_apart(&world).is_some());
                assert_eq!(info.verge_error_rad, s.camera_error.verge_offset_rad.abs());
                assert!(info.ab_yaw_rad.abs() <= std::f64::consts::PI, "{name}");
                kinds.push(info.start);
                flags.push(s.gripper_visible_at_start);
                hidden += usize::from(info.target_hidden_at_start);
                let (a, d) = (s.target.a_w_m, s.target.b_minus_a_m);
                at("a_w_m x", a[0]);
                at("a_w_m y", a[1]);
                at("a_w_m z", a[2]);
                at("AB length", norm(d));
                at("AB elevation", (d[1] / norm(d)).asin());
                at("AB yaw", d[0].atan2(d[2]));
                at("baseline_scale", s.camera_error.baseline_scale);
                at("verge_offset_rad", s.camera_error.verge_offset_rad);
                at("focal_scale", s.camera_error.focal_scale);
                at("hand-eye translation", norm(s.hand_eye_error.translation_m));
                at("hand-eye rotation", norm(s.hand_eye_error.rotation_rad));
                for q in s.kinematic_error.joint_offset_rad {
                    at("joint offset", q);
                }
                at("pixel_sigma_px", s.noise.pixel_sigma_px);
                at("joint_sigma_rad", s.noise.joint_sigma_rad);
                at("distractors", s.distractors as f64);
                at("occlusions", s.occlusions.len() as f64);
                for o in &s.occlusions {
                    let [x0, y0, x1, y1] = o.rect_px;
                    let area = (x1 - x0) * (y1 - y0) / (IMAGE_WIDTH * IMAGE_HEIGHT) as f64;
                    match area == 1.0 {
                        true => full += 1,
                        false => at("partial occlusion area", area),
                    }
                    at("occlusion from_s", o.from_s);
                    match o.to_s {
                        Some(to) => at("occlusion length", to - o.from_s),
                        None => open += 1,
                    }
                }
                let (t, rot) = (s.initial_error.translation_m, s.initial_error.rotation_rad);
                match info.start {
                    StartKind::InView => {
                        at("in-view translation", norm(t));
                        at("in-view rotation", norm(rot));
                    }
                    StartKind::OutOfView => {
                        at("out-of-view translation", norm(t));
                        at("out-of-view rotation", norm(rot));
                    }
                    StartKind::AboveTarget => {
                        at("above: height", -t[2]);
                        at("above: lateral", t[0].hypot(t[1]));
                        at("above: rotation", norm(rot));
                    }
                }
            }
        }
        for range in &r {
            range.check();
        }
        for k in StartKind::ALL {
            let n = kinds.iter().filter(|x| **x == k).count();
            assert!(n >= 30, "{} starts of kind {}", n, k.name());
        }
        assert!(flags.contains(&true) && flags.contains(&false), "{flags:?}");
        assert!(
            hidden >= 5,
            "the gripper hides a target marker at t = 0 in {hidden} scenes"
        );
        assert!(
            full >= 10 && open >= 10,
            "{full} full frames, {open} without an end"
        );
        // Markers that never come apart are rare (5 of 1400 campaign scenes
        // that had failed): a rule that claims more calls possible scenes
        // impossible.
        eprintln!("{overlapping} of 300 scenes with markers never apart");
        assert!(
            (1..=6).contains(&overlapping),
            "{overlapping} of 300 scenes"
        );
    }

    #[test]
    fn a_campaign_scene_is_a_pure_function_of_seed_and_index() {
        let json = |seed, index| {
            let (s, info) = campaign_scene(seed, index).unwrap();
            serde_json::to_string(&(s, info)).unwrap()
        };
        assert_eq!(json(1, 7), json(1, 7));
        assert_ne!(json(1, 7), json(1, 8));
        assert_ne!(json(1, 7), json(2, 7));
        let trials = campaign(2, 5, &[]).unwrap();
        let names: Vec<&str> = trials.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "s0000-hybrid-verge",
                "s0000-hybrid",
                "s0001-hybrid-verge",
                "s0001-hybrid"
            ]
        );
        let (s, info) = campaign_scene(5, 1).unwrap();
        assert_eq!((&trials[2].scenario, trials[2].seed), (&s, info.task_seed));
        assert_eq!(trials[3].scene.as_ref(), Some(&info));
    }

    /// B straight behind A as the left camera sees A: impossible there,
    /// whatever the gaze; the table1 target, whose markers lie across the
    /// view, is not.
    #[test]
    fn markers_that_overlap_from_every_gaze_make_the_scene_impossible() {
        use vservo_sim::Gaze;
        let table1 = Preset::Table1.scenario();
        let world = World::new(&table1, 1).unwrap();
        assert_eq!(markers_never_apart(&world), None);

        let a = nalgebra::Point3::from(table1.target.a_w_m);
        let w_h_c = Gaze::looking_at(&a).w_h_c();
        let left =
            w_h_c * world.true_rig.camera(CameraSide::Left).c_h_cam * nalgebra::Point3::origin();
        let mut world = world;
        world.target.b = a + (a - left).normalize() * 0.06;
        let why = markers_never_apart(&world).expect("impossible");
        assert!(why.contains("left camera"), "{why}");
    }

    #[test]
    fn two_full_frame_occlusions_of_both_cameras_at_once_are_found() {
        let full = |camera, from_s, to_s| Occlusion {
            camera,
            from_s,
            to_s,
            rect_px: [0.0, 0.0, IMAGE_WIDTH as f64, IMAGE_HEIGHT as f64],
        };
        let (l, r) = (CameraSide::Left, CameraSide::Right);
        assert_eq!(
            both_blind(&[full(l, 2.0, Some(5.0)), full(r, 4.0, None)]),
            Some((4.0, Some(5.0)))
        );
        assert_eq!(
            both_blind(&[full(l, 2.0, None), full(r, 4.0, None)]),
            Some((4.0, None))
        );
        // One after the other, one camera twice, or one frame only in part: one camera always sees.
        assert_eq!(
            both_blind(&[full(l, 2.0, Some(4.0)), full(r, 4.0, None)]),
            None
        );
        assert_eq!(both_blind(&[full(l, 2.0, None), full(l, 4.0, None)]), None);
        let mut part = full(r, 0.0, None);
        part.rect_px[2] = 200.0;
        assert_eq!(both_blind(&[full(l, 0.0, None), part]), None);
    }
}
