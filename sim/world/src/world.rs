//! A scenario's world: the true robot and scene, the nominal and calibrated
//! models the rest of vservo believes, and the simulation clock.

use image::RgbImage;
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use vservo_geometry::{Screw, from_rotation_vector};
use vservo_schemas::{CameraSide, Scenario};

use vservo_model::puma::KinematicsError;
use vservo_model::{
    CartesianController, FRAME_DT_S, Gaze, Gripper, Joints, MotionReport, Puma560, RobotModel,
    StereoRig, Target, mount_w_h_b,
};

use crate::render::{CameraTruth, Distractor, Renderer, View};

/// Configurations reaching forward and down, elbow up: where the inverse
/// kinematics of the goal pose begins. The best-conditioned solution is kept.
// Seeds, not angles of π: the elbow's -3.14 is where a search starts.
#[allow(clippy::approx_constant)]
const IK_SEEDS: [Joints; 4] = [
    [0.6, 0.785, -3.14, 0.0, 0.785, 0.0],
    [0.3, 0.785, -3.14, 0.0, 0.785, 0.0],
    [0.9, 0.6, -2.6, 0.0, 0.6, 0.0],
    [0.6, 0.5, -2.4, 0.0, 0.4, 0.0],
];

#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error("the start pose of the gripper cannot be reached (reduce initial_error)")]
    Unreachable(#[from] KinematicsError),
    #[error(
        "scenario field `gripper_visible_at_start` is {expected}, but at t = 0 the left camera sees {left} and the right {right} of the 6 LEDs; change the flag or initial_error"
    )]
    VisibilityMismatch {
        expected: bool,
        left: usize,
        right: usize,
    },
}

/// The world of one task.
pub struct World {
    pub scenario: Scenario,
    pub seed: u64,
    /// The arm as it truly is.
    pub true_arm: Puma560,
    /// The arm's controller, running on the arm model the robot believes.
    pub controller: CartesianController,
    /// True joint angles.
    pub q: Joints,
    pub true_rig: StereoRig,
    /// The cameras the robot believes (`believed.rig`).
    pub calibrated_rig: StereoRig,
    pub gaze: Gaze,
    /// True hand-eye transform ᴮH_W.
    pub b_h_w: Isometry3<f64>,
    /// The prior ᴮH_W known from earlier trials: the truth times `hand_eye_error`.
    pub b_h_w_prior: Isometry3<f64>,
    pub gripper: Gripper,
    pub target: Target,
    pub distractors: Vec<Distractor>,
    /// Sim time (s) and frame count.
    pub t: f64,
    pub frame: u64,
    /// Still exposures taken within the current frame (a re-initialisation's
    /// captures): each draws its own pixel noise.
    pub exposure: u64,
    encoder_rng: ChaCha8Rng,
    /// The last encoder reading, which the Cartesian controller works from.
    reading: Option<Joints>,
}

/// Independent random streams of one seed, so that adding draws to one never
/// shifts another.
fn stream_seed(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl World {
    /// Builds the world of a scenario and checks it against the scenario's claims.
    pub fn new(scenario: &Scenario, seed: u64) -> Result<World, WorldError> {
        Self::believing(scenario, seed, RobotModel::believed(scenario))
    }

    /// The world of a scenario whose robot believes `model` (a task's
    /// calibration): its controller runs on the model's arm. Checked as `new`.
    pub fn believing(
        scenario: &Scenario,
        seed: u64,
        model: RobotModel,
    ) -> Result<World, WorldError> {
        let world = Self::build_believing(scenario, seed, model)?;
        world.check_start_visibility()?;
        Ok(world)
    }

    /// Builds the world without checking `gripper_visible_at_start`, for tools
    /// and tests that study arbitrary start poses.
    pub fn build(scenario: &Scenario, seed: u64) -> Result<World, WorldError> {
        Self::build_believing(scenario, seed, RobotModel::believed(scenario))
    }

    /// The true arm is the nominal one under the scenario's
    /// `kinematic_error`, whatever the robot believes.
    fn build_believing(
        scenario: &Scenario,
        seed: u64,
        model: RobotModel,
    ) -> Result<World, WorldError> {
        let true_arm = Puma560::true_arm(
            &Puma560::nominal(),
            &scenario.kinematic_error.joint_offset_rad,
        );
        // The torso holds the arm truly where it was built to.
        let b_h_w = mount_w_h_b().inverse();
        let t = &scenario.target;
        let a = Point3::from(t.a_w_m);
        let target = Target {
            a,
            b: a + Vector3::from(t.b_minus_a_m),
        };
        let gripper = Gripper::default();

        // Start pose: ᴼH_G = initial_error, so ᵂH_E = ᵂH_O · ᴼH_G · ᴳH_E.
        let ie = &scenario.initial_error;
        let o_h_g = from_rotation_vector(ie.translation_m.into(), ie.rotation_rad.into());
        // Solved by continuation from the goal so that the arm stays on one branch.
        let g_h_e = gripper.e_h_g().inverse();
        let goal = b_h_w * target.w_h_o() * g_h_e;
        let manipulability = |q: &Joints| true_arm.jacobian(q).0.determinant().abs();
        let mut q = IK_SEEDS
            .iter()
            .filter_map(|seed| true_arm.inverse(&goal, seed).ok())
            .max_by(|a, b| manipulability(a).total_cmp(&manipulability(b)))
            .ok_or(KinematicsError::Unreachable)?;
        for k in 1..=10 {
            let o_h_g_k = Isometry3::identity().lerp_slerp(&o_h_g, k as f64 / 10.0);
            q = true_arm.inverse(&(b_h_w * target.w_h_o() * o_h_g_k * g_h_e), &q)?;
        }

        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 1));
        let distractors = (0..scenario.distractors)
            .map(|_| Distractor {
                w_x: a + Vector3::new(
                    rng.random_range(-0.22..0.22),
                    rng.random_range(-0.12..0.08),
                    rng.random_range(-0.15..0.15),
                ),
                radius_m: rng.random_range(0.002..0.006),
                gain: rng.random_range(0.6..1.0),
            })
            .collect();

        let true_rig = StereoRig::from_setup(&scenario.head);
        Ok(World {
            scenario: scenario.clone(),
            seed,
            controller: CartesianController::new(model.arm),
            true_arm,
            q,
            true_rig,
            calibrated_rig: model.rig,
            gaze: Gaze::looking_at(&target.a),
            b_h_w,
            b_h_w_prior: model.b_h_w_prior,
            gripper,
            target,
            distractors,
            t: 0.0,
            frame: 0,
            exposure: 0,
            encoder_rng: ChaCha8Rng::seed_from_u64(stream_seed(seed, 2)),
            reading: None,
        })
    }

    fn check_start_visibility(&self) -> Result<(), WorldError> {
        let count = |side| self.led_truth(side).visible.iter().filter(|&&v| v).count();
        let (left, right) = (count(CameraSide::Left), count(CameraSide::Right));
        let expected = self.scenario.gripper_visible_at_start;
        let consistent = if expected {
            left >= 3 && right >= 3
        } else {
            left == 0 && right == 0
        };
        if consistent {
            Ok(())
        } else {
            Err(WorldError::VisibilityMismatch {
                expected,
                left,
                right,
            })
        }
    }

    /// True ᵂH_E now.
    pub fn w_h_e(&self) -> Isometry3<f64> {
        self.b_h_w.inverse() * self.true_arm.fk(&self.q)
    }

    /// True ᵂH_G now.
    pub fn w_h_g(&self) -> Isometry3<f64> {
        self.w_h_e() * self.gripper.e_h_g()
    }

    /// Joint encoder readings: the true angles plus encoder noise.
    pub fn encoders(&mut self) -> Joints {
        let sigma = self.scenario.noise.joint_sigma_rad;
        let mut q = self.q;
        if sigma > 0.0 {
            let n = Normal::new(0.0, sigma).expect("validated sigma");
            for qi in &mut q {
                *qi += n.sample(&mut self.encoder_rng);
            }
        }
        self.reading = Some(q);
        q
    }

    /// The kinematic pose ᴮH_E the Puma reports: encoders through the nominal model.
    pub fn kinematic_pose(&self, encoders: &Joints) -> Isometry3<f64> {
        self.controller.model.fk(encoders)
    }

    /// Drives the arm with the tool screw ᴱṙ for one frame and advances the
    /// clock. The controller works from the frame's encoder reading, as the
    /// robot's own would, never from the true angles.
    pub fn step(&mut self, e_screw: &Screw) -> MotionReport {
        let reading = self.reading.take().unwrap_or(self.q);
        let report = self
            .controller
            .integrate(&mut self.q, &reading, e_screw, FRAME_DT_S);
        self.frame += 1;
        self.exposure = 0;
        self.t = self.frame as f64 * FRAME_DT_S;
        report
    }

    /// Sets the time without moving anything (renders at a given instant).
    pub fn set_time(&mut self, t: f64) {
        self.frame = (t / FRAME_DT_S).round() as u64;
        self.t = t;
    }

    fn view(&self, side: CameraSide) -> View<'_> {
        View {
            camera: self.true_rig.camera(side),
            w_h_c: self.gaze.w_h_c(),
            w_h_e: self.w_h_e(),
            gripper: &self.gripper,
            target: &self.target,
            distractors: &self.distractors,
            occlusions: &self.scenario.occlusions,
            side,
            t: self.t,
            pixel_sigma: self.scenario.noise.pixel_sigma_px,
            noise_seed: match (
                stream_seed(self.seed, 3 + 2 * self.frame + side as u64),
                self.exposure,
            ) {
                (frame, 0) => frame,
                (frame, exposure) => stream_seed(frame, exposure),
            },
        }
    }

    /// Renders one camera's image now, returning where everything truly is.
    pub fn render(
        &self,
        renderer: &mut Renderer,
        side: CameraSide,
        out: &mut RgbImage,
    ) -> CameraTruth {
        renderer.render(&self.view(side), out)
    }

    /// The truth of one camera's image without drawing it.
    pub fn led_truth(&self, side: CameraSide) -> CameraTruth {
        crate::render::truth(&self.view(side))
    }
}
