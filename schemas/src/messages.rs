//! Every message on the Zenoh key space (see `keys`). Small messages are JSON
//! tagged with their schema name; images are binary (`codec`). Poses follow
//! Foxglove's `Pose` shape, so the recordings plot as they are.

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::calibration::Calibration;
use crate::config::{ControlConfig, FilterConfig};
use crate::scenario::{CameraSide, Scenario};

/// A point or vector (m).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl From<Vector3<f64>> for Vec3 {
    fn from(v: Vector3<f64>) -> Self {
        Self {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

impl From<Point3<f64>> for Vec3 {
    fn from(p: Point3<f64>) -> Self {
        p.coords.into()
    }
}

impl Vec3 {
    pub fn vector(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.z)
    }

    pub fn point(&self) -> Point3<f64> {
        Point3::new(self.x, self.y, self.z)
    }
}

/// A unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Quat {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// A rigid transform ᴬH_B: B's origin and axes in A.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub position: Vec3,
    pub orientation: Quat,
}

impl From<&Isometry3<f64>> for Pose {
    fn from(h: &Isometry3<f64>) -> Self {
        let q = h.rotation.quaternion();
        Self {
            position: h.translation.vector.into(),
            orientation: Quat {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            },
        }
    }
}

impl Pose {
    /// The transform with its quaternion kept as written when that is unit
    /// to rounding, so that a pose written from an isometry reads back bit
    /// for bit; otherwise as `isometry`.
    pub fn exact_isometry(&self) -> Option<Isometry3<f64>> {
        let o = &self.orientation;
        let q = Quaternion::new(o.w, o.x, o.y, o.z);
        if (q.norm() - 1.0).abs() > 4.0 * f64::EPSILON
            || !self.position.vector().iter().all(|v| v.is_finite())
        {
            return self.isometry();
        }
        Some(Isometry3::from_parts(
            Translation3::from(self.position.vector()),
            UnitQuaternion::new_unchecked(q),
        ))
    }

    /// The transform; the quaternion is normalised (None if it is zero or not finite).
    pub fn isometry(&self) -> Option<Isometry3<f64>> {
        let o = &self.orientation;
        let q = Quaternion::new(o.w, o.x, o.y, o.z);
        let n = q.norm();
        let finite = [
            o.x,
            o.y,
            o.z,
            o.w,
            self.position.x,
            self.position.y,
            self.position.z,
        ]
        .iter()
        .all(|v| v.is_finite());
        (finite && n > 1e-9).then(|| {
            Isometry3::from_parts(
                Translation3::from(self.position.vector()),
                UnitQuaternion::new_normalize(q),
            )
        })
    }
}

/// A velocity screw: angular velocity Ω (rad/s) and linear velocity V (m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Twist {
    pub omega: [f64; 3],
    pub v: [f64; 3],
}

#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema, utoipa::ToSchema,
)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Controller {
    /// The paper's hybrid PBVS: vision and kinematics fused, the hand-eye
    /// transform and the scale K1 estimated online.
    Hybrid,
    /// The hybrid controller that also estimates the verge correction δν.
    HybridVerge,
    /// Endpoint closed loop: the gripper seen by the cameras alone.
    Ecl,
    /// Endpoint open loop: the gripper from the kinematics alone.
    Eol,
}

impl Controller {
    pub fn name(self) -> &'static str {
        match self {
            Controller::Hybrid => "hybrid",
            Controller::HybridVerge => "hybrid-verge",
            Controller::Ecl => "ecl",
            Controller::Eol => "eol",
        }
    }
}

#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema, utoipa::ToSchema,
)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    /// The sim advances a frame only when the last frame's screw and status
    /// are back: deterministic, as fast as the machine allows.
    #[default]
    Lockstep,
    /// 25 Hz on the wall clock; late commands are held, then the arm stops.
    Realtime,
}

#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum TaskState {
    Queued,
    Running,
    Converged,
    TimedOut,
    Failed,
    Cancelled,
}

impl TaskState {
    pub fn is_final(self) -> bool {
        !matches!(self, TaskState::Queued | TaskState::Running)
    }
}

/// How a task's measured e_T and e_θ were obtained.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum MeasuredBy {
    /// Both cameras saw at least 3 associated LEDs that fit the gripper's
    /// shape, and both target markers, in the frames averaged.
    Stereo,
}

/// A vservo service, as `--services`, `TaskSpec.services` and the `ready/`
/// and `alive/` keys name it.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    JsonSchema,
    utoipa::ToSchema,
)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Service {
    /// The world: images, kinematic pose and ground truth; moves the arm.
    Sim,
    /// LED and marker measurements.
    Vision,
    /// The pose estimate.
    Fusion,
    /// The arm's screw and the head's gaze.
    Control,
    /// The task's life: start, status, result.
    Supervisor,
    /// The MCAP recorder.
    Record,
    /// The HTTP API and dashboard.
    Api,
}

impl Service {
    pub const ALL: [Service; 7] = [
        Service::Sim,
        Service::Vision,
        Service::Fusion,
        Service::Control,
        Service::Supervisor,
        Service::Record,
        Service::Api,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Service::Sim => "sim",
            Service::Vision => "vision",
            Service::Fusion => "fusion",
            Service::Control => "control",
            Service::Supervisor => "supervisor",
            Service::Record => "record",
            Service::Api => "api",
        }
    }

    pub fn from_name(name: &str) -> Option<Service> {
        Service::ALL.into_iter().find(|s| s.name() == name)
    }

    /// `services` as `--services` takes them: `sim,vision,...`.
    pub fn list(services: &[Service]) -> String {
        let names: Vec<&str> = services.iter().map(|s| s.name()).collect();
        names.join(",")
    }
}

impl std::fmt::Display for Service {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `vservo/<task>/task`: announces a task to every service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    pub id: String,
    pub controller: Controller,
    pub scenario: Scenario,
    pub seed: u64,
    pub clock: Clock,
    /// Services the sim waits for before the first frame.
    pub services: Vec<Service>,
    /// Where the recorder writes this task's MCAP file (a path on the
    /// recorder's machine); null: `<recordings>/<id>.mcap`.
    #[serde(default)]
    pub recording: Option<String>,
    /// The worker stack whose services run the task (`vservo up` announces
    /// itself as one); null: whichever stack takes unassigned tasks.
    #[serde(default)]
    pub worker: Option<String>,
    /// The controller's gains, limits and search; absent fields take the
    /// defaults.
    #[serde(default)]
    pub control: ControlConfig,
    /// The fusion filter's noises and iterations; absent fields take the
    /// defaults.
    #[serde(default)]
    pub filter: FilterConfig,
    /// What the robot knows of itself; every service takes it from here.
    /// Null: the scenario's robot as it believes itself to be (its head
    /// under `camera_error`, the nominal arm, its hand-eye prior). `vservo
    /// run` and the API fill it in, so a recording holds what its task knew.
    #[serde(default)]
    pub calibration: Option<Calibration>,
}

/// `vservo/<task>/start`: every service is ready; the initialisation may begin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Start {
    pub services: Vec<Service>,
}

/// `vservo/<task>/ready/<service>`: a service has declared its subscribers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Ready {
    /// A service's name; on the cancel key, whoever cancels.
    pub service: String,
}

/// The header of a binary image message (`codec::encode_image`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ImageHeader {
    pub frame: u64,
    /// Sim time (s).
    pub t: f64,
    pub side: CameraSide,
    pub width: u32,
    pub height: u32,
    /// Head pan and tilt when the image was taken (rad).
    pub gaze: [f64; 2],
    /// Which LEDs were lit.
    pub lit: [bool; 6],
}

/// `vservo/<task>/sim/kinematics`: ᴮH_E from the encoders through the nominal model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct KinematicPose {
    pub frame: u64,
    pub t: f64,
    pub encoders_rad: [f64; 6],
    pub b_h_e: Pose,
}

/// `vservo/<task>/sim/truth`: what only the simulator knows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct GroundTruth {
    pub frame: u64,
    pub t: f64,
    pub w_h_e: Pose,
    pub w_h_g: Pose,
    pub w_h_o: Pose,
    pub b_h_w: Pose,
    /// True LED 3 and 5 (fingertips) and markers A and B, in W.
    pub g3: Vec3,
    pub g5: Vec3,
    pub a: Vec3,
    pub b: Vec3,
    /// LEDs each camera can see (left, right).
    pub visible: [[bool; 6]; 2],
    pub joints_rad: [f64; 6],
    /// The arm is held still: no fresh screw within the watchdog time.
    pub arm_stopped: bool,
    /// Largest joint speed over the last frame (rad/s).
    pub max_joint_speed: f64,
    /// How the arm's Cartesian controller was held back over the last
    /// frame (joints at their position limits, rates scaled to the speed
    /// limits); null when it was not.
    #[serde(default)]
    pub saturation: Option<String>,
}

/// `vservo/<task>/vision/leds/<side>`: the associated LEDs of one image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LedMeasurement {
    pub frame: u64,
    pub t: f64,
    pub side: CameraSide,
    pub gaze: [f64; 2],
    /// Image position (px) of LED 1..6 (index 0..5); null: not associated.
    pub leds: [Option<[f64; 2]>; 6],
    /// LED-coloured blobs the detector found.
    pub candidates: usize,
    /// The initialisation these LEDs were associated after (0: the task's
    /// first; each re-initialisation counts one up). Fusion applies that
    /// initialisation before fusing them.
    #[serde(default)]
    pub epoch: u32,
}

/// `vservo/<task>/vision/init`: the autonomous initialisation's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct InitResult {
    pub frame: u64,
    pub t: f64,
    /// The gaze the head ends on.
    pub gaze: [f64; 2],
    /// Whether the gripper was found; if not, the pose comes from the
    /// kinematics through the prior hand-eye transform.
    pub found: bool,
    pub w_h_e: Option<Pose>,
    pub k1: Option<f64>,
    pub rms_px: Option<f64>,
    /// Frames the procedure took.
    pub frames: u32,
    pub message: String,
    /// 0 for the task's first initialisation; a re-initialisation during the
    /// task (the gripper came into view, or was lost, or the estimate
    /// disagreed with its measurements) counts one up and restarts the
    /// estimator from it. Only found re-initialisations are published.
    #[serde(default)]
    pub epoch: u32,
    /// The verge and focal-length corrections (δν, δf) the procedure saw
    /// through. A re-initialisation for a gripper lost keeps the cameras the
    /// estimate had learnt, and the estimator carries them on; null: the
    /// calibrated cameras, and the estimator learns them afresh.
    #[serde(default)]
    pub camera_correction: Option<[f64; 2]>,
    /// The fit's covariance, 7x7 row-major: ᵂp_E (m), the rotation error
    /// as a rotation vector on the left (rad), K1; from its image
    /// residuals. Empty when the gripper was not found.
    #[serde(default)]
    pub fit_covariance: Vec<f64>,
    /// A re-initialisation for a gripper lost that found it where the
    /// estimate had it, within both their covariances: the estimator
    /// carries on and the epoch stays (the cameras only lost sight of LEDs,
    /// e.g. turned away from one).
    #[serde(default)]
    pub carried_on: bool,
}

/// The covariance of (ᵂp_E, ᵂθ_E, K1) a fit and an estimate are compared in.
pub type PoseScaleCovariance = nalgebra::SMatrix<f64, 7, 7>;

impl InitResult {
    /// `fit_covariance` row-major, as the message carries it.
    pub fn fit_covariance_of(c: &PoseScaleCovariance) -> Vec<f64> {
        c.transpose().as_slice().to_vec()
    }

    /// The fit's covariance; None when the message carries none.
    pub fn fit_covariance(&self) -> Option<PoseScaleCovariance> {
        (self.fit_covariance.len() == 49)
            .then(|| PoseScaleCovariance::from_row_slice(&self.fit_covariance))
    }
}

/// `vservo/<task>/fault`: a service could not go on with the task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Fault {
    pub service: String,
    pub message: String,
}

/// `vservo/<task>/vision/object`: markers A and B triangulated with the
/// calibrated cameras, and the object frame ᵂH_O built from them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObjectObservation {
    pub frame: u64,
    pub t: f64,
    /// This frame's triangulations (null: the marker was not found in both images).
    pub a: Option<Vec3>,
    pub b: Option<Vec3>,
    /// The filtered object frame (null until both markers were seen).
    pub w_h_o: Option<Pose>,
    /// The head's gaze for these images.
    pub gaze: [f64; 2],
    /// The mean angle between the head now and the views `w_h_o` rests on,
    /// for the marker whose views lie farther (rad): seen from another gaze,
    /// the target carries the cameras' depth error turned by that angle,
    /// which the gripper seen now does not.
    #[serde(default)]
    pub view_gaze_rad: Option<f64>,
}

/// Frames (10 s) a peer's message may lie past the last frame a service
/// handled: one further is no frame of the task's, and taken as the newest
/// it would stand for every real frame after it (an image or a target
/// observation of frame u64::MAX froze vision's and control's lockstep).
pub const FRAME_WINDOW: u64 = 250;

/// Whether `frame` lies within `FRAME_WINDOW` of `handled`, the last frame
/// a service handled (None: none yet, and any frame may start a task).
pub fn in_frame_window(handled: Option<u64>, frame: u64) -> bool {
    handled.is_none_or(|h| frame <= h.saturating_add(FRAME_WINDOW))
}

/// A target seen whole from gazes farther than this from the head's, on
/// average (rad), cannot confirm a grasp (the supervisor's gaze rule; the
/// controller then looks at it again): the cameras' depth error turns with
/// the head, and the target carries it turned by that angle while the
/// gripper seen now does not. A focal length 3 % off, which the filter's
/// correction may leave nearly as it is, puts 3 % of depth error on a target
/// 0.8 m away: turned by 0.2 rad, 4.8 mm. Seed 2026122502's s0048, its
/// marker A seen only before the head turned 0.29 rad, δf −0.006 for a true
/// −0.030, converged 6.8 mm truly off while the cameras measured 0.75 mm
/// (at 0.3 rad, the rule's first bound). Seed 31415's s0008, its target seen
/// only as the head first turned to it, 0.49 rad away, converged 9.5 mm
/// truly off while the cameras measured 0.4 mm. At 0.15 rad, seed 1 lost 7
/// of its 180 converged scenes (0.2 to 1.2 mm truly off), most of them
/// targets no look from above saw whole again.
pub const VIEW_GAZE_RAD: f64 = 0.2;

/// The observability level of one filter update (section IV-C).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema, utoipa::ToSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Gating {
    /// Both cameras see >= 3 LEDs: every state.
    Stereo,
    /// Exactly one camera sees >= 3: pose and hand-eye, not scale.
    Monocular,
    /// No camera sees 3: the pose follows the kinematics; hand-eye and scale hold.
    Kinematic,
    /// Nothing to update with; the prediction stands.
    None,
}

impl Gating {
    pub fn name(self) -> &'static str {
        match self {
            Gating::Stereo => "stereo",
            Gating::Monocular => "monocular",
            Gating::Kinematic => "kinematic",
            Gating::None => "none",
        }
    }
}

impl std::fmt::Display for Gating {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `vservo/<task>/fusion/estimate`: the end-effector estimate of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Estimate {
    pub frame: u64,
    pub t: f64,
    pub controller: Controller,
    pub w_h_e: Pose,
    /// ᵂṙ_E (W axes); zero for EOL.
    pub velocity: Twist,
    pub b_h_w: Pose,
    /// K1; null where the controller has none.
    pub k1: Option<f64>,
    /// δν (rad), the estimated correction of the calibrated verge angle;
    /// null where the controller has none (all but `hybrid-verge`).
    #[serde(default)]
    pub verge_correction_rad: Option<f64>,
    /// δf, the estimated relative correction of the calibrated focal
    /// length: the cameras' focal length is f · (1 + δf); null where the
    /// controller has none (all but `hybrid-verge`).
    #[serde(default)]
    pub focal_correction: Option<f64>,
    /// The 21x21 error-state covariance, row-major, in the order of
    /// [`covariance`] (position, rotation, hand-eye position and rotation,
    /// K1, δν, δf, velocity, angular velocity); empty for EOL.
    pub covariance: Vec<f64>,
    /// `kinematic` for EOL.
    pub gating: Gating,
    pub leds_used: [usize; 2],
    pub iterations: u32,
    pub nis: f64,
    pub dof: usize,
}

/// Where each block of `Estimate::covariance` starts (its rows and
/// columns): the filter's error state. Rotation errors are rotation vectors
/// on the left, R = exp(δθ) R̂.
pub mod covariance {
    pub const DIM: usize = 21;
    pub const POS: usize = 0;
    pub const ROT: usize = 3;
    pub const HAND_EYE_POS: usize = 6;
    pub const HAND_EYE_ROT: usize = 9;
    pub const SCALE: usize = 12;
    pub const VERGE: usize = 13;
    pub const FOCAL: usize = 14;
    pub const VEL: usize = 15;
    pub const OMEGA: usize = 18;
}

impl Estimate {
    /// The covariance of (ᵂp_E, ᵂθ_E, K1), in the order of
    /// `InitResult::fit_covariance`; None without a full covariance or K1.
    pub fn pose_scale_covariance(&self) -> Option<PoseScaleCovariance> {
        use covariance::{DIM, POS, SCALE};
        if self.covariance.len() != DIM * DIM || self.k1.is_none() {
            return None;
        }
        let index = |i: usize| if i < 6 { POS + i } else { SCALE };
        Some(PoseScaleCovariance::from_fn(|r, c| {
            self.covariance[index(r) * DIM + index(c)]
        }))
    }

    /// The camera calibration's correction this estimate believes, (δν,
    /// δf); zero where the controller estimates none.
    pub fn camera_correction(&self) -> (f64, f64) {
        (
            self.verge_correction_rad.unwrap_or(0.0),
            self.focal_correction.unwrap_or(0.0),
        )
    }
}

/// `vservo/<task>/control/screw`: the tool screw for the arm, in E.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ControlScrew {
    pub frame: u64,
    pub t: f64,
    pub e_screw: Twist,
    /// The estimated grasp-to-object error |ᴳT_O| (m) and ᴳθ_O (rad);
    /// null while there is no estimate or no object.
    pub error_m: Option<f64>,
    pub error_rad: Option<f64>,
    /// The error has stayed under the threshold long enough.
    pub converged: bool,
    /// No fresh estimate: the screw is zero.
    pub stale: bool,
    /// The head is turning through gaze offsets for a view of the gripper
    /// that a camera lost near the target: a claim waits for the round.
    #[serde(default)]
    pub searching: bool,
}

/// `vservo/<task>/control/head`: gaze for the next frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HeadCommand {
    pub frame: u64,
    pub gaze: [f64; 2],
}

/// `vservo/<task>/capture` query payload: one still frame of the
/// initialisation (the arm holds still).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CaptureRequest {
    /// Where to look (null: stay).
    pub gaze: Option<[f64; 2]>,
    pub lit: [bool; 6],
}

/// `vservo/<task>/status`: one control cycle as the supervisor sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Status {
    pub frame: u64,
    pub t: f64,
    pub state: TaskState,
    pub e_t_mm: Option<f64>,
    pub e_theta_rad: Option<f64>,
    pub true_e_t_mm: Option<f64>,
    pub true_e_theta_rad: Option<f64>,
    pub k1: Option<f64>,
    /// Associated LEDs, left and right.
    pub visible: [usize; 2],
    pub gating: Gating,
    pub error: Option<String>,
    /// How `e_t_mm` and `e_theta_rad` were measured; null when they are.
    #[serde(default)]
    pub measured_by: Option<MeasuredBy>,
    /// Why they are null (e.g. `the left camera sees 2 LEDs`).
    #[serde(default)]
    pub unmeasured_reason: Option<String>,
    /// What the task's own checks find inconsistent in the estimate the
    /// controller has settled on (its innovations out of their χ² band, a
    /// stray correction); vision re-initialises on 10 in a row.
    #[serde(default)]
    pub doubt: Option<String>,
    /// The filter has had the consistent stereo frames (3 s) after which
    /// one camera may carry it on, and its calibration had settled at the
    /// last of them; vision then keeps it through a re-initialisation that
    /// finds the gripper where it has it.
    #[serde(default)]
    pub steady: bool,
    /// The filter has had those 3 s of consistent stereo, however its
    /// calibration ended: one camera may carry its claim.
    #[serde(default)]
    pub settled: bool,
}

impl Status {
    /// How many frames past the newest a service has seen a status may
    /// judge: the supervisor judges a frame only once its inputs are out, so
    /// one further ahead is no supervisor's, and kept as the newest it would
    /// shadow every real judgement for the rest of the task.
    pub const AHEAD_FRAMES: u64 = 2;

    /// Whether this status may be a judgement, `newest` the newest frame of
    /// the task's other inputs seen (None: none yet).
    pub fn judges_a_frame_near(&self, newest: Option<u64>) -> bool {
        self.frame <= newest.unwrap_or(0).saturating_add(Self::AHEAD_FRAMES)
    }

    /// A running task's status of `frame` with nothing measured, for `why`.
    pub fn unmeasured(frame: u64, t: f64, why: &str) -> Status {
        Status {
            frame,
            t,
            state: TaskState::Running,
            e_t_mm: None,
            e_theta_rad: None,
            true_e_t_mm: None,
            true_e_theta_rad: None,
            k1: None,
            visible: [0; 2],
            gating: Gating::None,
            error: None,
            measured_by: None,
            unmeasured_reason: Some(why.into()),
            doubt: None,
            steady: false,
            settled: false,
        }
    }
}

/// A task's result (contract, "Task result"); `vservo/<task>/result`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TaskResult {
    pub id: String,
    pub controller: Controller,
    pub seed: u64,
    pub state: TaskState,
    pub sim_time_s: f64,
    pub frames: u64,
    pub e_t_mm: Option<f64>,
    pub e_theta_rad: Option<f64>,
    pub true_e_t_mm: Option<f64>,
    pub true_e_theta_rad: Option<f64>,
    pub k1: Option<f64>,
    pub recording: Option<String>,
    pub error: Option<String>,
    /// How `e_t_mm` and `e_theta_rad` were measured (`stereo`); null when
    /// the cameras could not measure them.
    #[serde(default)]
    pub measured_by: Option<MeasuredBy>,
    /// Why the measured errors are null.
    #[serde(default)]
    pub unmeasured_reason: Option<String>,
}

/// `vservo/<task>/recorded`: the recorder has finished the task's file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Recorded {
    pub path: String,
    pub messages: u64,
    pub bytes: u64,
    /// Why the file stopped short (a full disk, say); it holds what was
    /// written before. Null for a whole file.
    #[serde(default)]
    pub error: Option<String>,
}
