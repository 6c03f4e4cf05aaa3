//! The calibration document: all that vservo's services know of the robot.
//! It holds the stereo cameras (intrinsics as in ROS `sensor_msgs/CameraInfo`,
//! the baseline and the verge), the arm's DH table, the gripper's LED model
//! and the hand-eye prior. A task carries one (`TaskSpec.calibration`);
//! `vservo calibration` writes the one a scenario's robot believes, and
//! `--calibration FILE` reads one back.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::messages::Pose;

/// The robot as vservo believes it to be.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    pub cameras: StereoCalibration,
    pub arm: ArmCalibration,
    pub gripper: LedModel,
    /// ᴮH_W known from earlier trials: the hand-eye transform the estimator
    /// starts from before it has seen the gripper.
    pub b_h_w_prior: Pose,
}

/// The pan/tilt head's cameras. C, the head frame, pans about W's y axis and
/// tilts about its own x axis; each camera sits on C's x axis and is turned
/// in about C's y axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StereoCalibration {
    /// b (m): the left camera sits at ᶜX = −b, the right at +b.
    pub half_baseline_m: f64,
    /// ν (rad): each camera's toe-in, towards the other camera's side.
    pub verge_rad: f64,
    pub left: CameraInfo,
    pub right: CameraInfo,
}

/// A camera's intrinsics in the convention of ROS `sensor_msgs/CameraInfo`:
/// K, R and P row-major, pixel (0, 0) centred at (0, 0). vservo models
/// undistorted pinholes, so `d` is all zeros, R the identity and P = [K | 0].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraInfo {
    pub width: u32,
    pub height: u32,
    /// `plumb_bob`.
    pub distortion_model: String,
    /// The distortion coefficients (k1, k2, t1, t2, k3).
    pub d: Vec<f64>,
    /// [fx, 0, cx, 0, fy, cy, 0, 0, 1] (px).
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
}

/// The arm's kinematics: standard Denavit-Hartenberg, one row per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArmCalibration {
    pub dh: [DhRow; 6],
}

/// One link: A = Rz(q + offset) · Tz(d) · Tx(a) · Rx(alpha).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DhRow {
    pub d_m: f64,
    pub a_m: f64,
    pub alpha_rad: f64,
    /// The joint's offset: the encoder reads q where the link turns q + offset.
    pub offset_rad: f64,
    /// The joint's limits [low, high].
    pub qlim_rad: [f64; 2],
}

/// The gripper's LEDs and grasp frame, in the flange frame E.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct LedModel {
    /// ᴱG_i: LEDs G1 to G6 (m).
    pub e_g_m: [[f64; 3]; 6],
    /// ᴱH_G: the grasp frame.
    pub e_h_g: Pose,
}
