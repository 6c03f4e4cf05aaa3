//! The settings a user may tune per task, carried by the TaskSpec: the
//! controller's gains and limits, and the filter's noises. Every field has
//! a default, so a request names only what it changes; `Check` bounds them.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Gains, limits and termination of the controller (section III), and
/// how the head looks and searches (section V).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ControlConfig {
    /// k1 of eq. 2 (1/s): rotation.
    pub k_rotation: f64,
    /// k2 of eq. 3 (1/s): translation.
    pub k_translation: f64,
    /// Speed limits of the grasp frame (m/s, rad/s); a faster screw is scaled down whole.
    pub max_speed_m_s: f64,
    pub max_rate_rad_s: f64,
    /// The task is done when |ᴳT_O| and ᴳθ_O stay under these for `settle_frames`.
    pub done_m: f64,
    pub done_rad: f64,
    pub settle_frames: u32,
    /// Above this estimated error the head tracks the object alone (m).
    pub gaze_switch_m: f64,
    /// Head speed limit (rad/s).
    pub gaze_rate_rad_s: f64,
    /// With no target in sight the gripper rises this far at this speed
    /// (m, m/s), in case it hides a marker.
    pub clear_height_m: f64,
    pub clear_speed_m_s: f64,
    /// Where the head looks for a target it has not found (W, m): the
    /// middle of the workspace, a configuration, not where any target is.
    pub home_w_m: [f64; 3],
    /// Searching for a target not found, or for a gripper one camera has
    /// lost near the target: after `search_after_frames`, the gaze steps
    /// round home, or round where it looks, by offsets of this size (pan,
    /// tilt; rad), `search_dwell_frames` each.
    pub search_rad: [f64; 2],
    pub search_after_frames: u32,
    pub search_dwell_frames: u32,
}

impl Default for ControlConfig {
    fn default() -> Self {
        Self {
            k_rotation: 0.8,
            k_translation: 0.8,
            max_speed_m_s: 0.1,
            max_rate_rad_s: 0.4,
            done_m: 0.001,
            done_rad: 0.01,
            settle_frames: 10,
            gaze_switch_m: 0.05,
            gaze_rate_rad_s: 0.6,
            clear_height_m: 0.2,
            clear_speed_m_s: 0.08,
            home_w_m: [0.05, 0.30, 0.60],
            // About 60 and 50 px of image at the default 450 px focal length.
            search_rad: [0.14, 0.11],
            search_after_frames: 25,
            search_dwell_frames: 20,
        }
    }
}

/// The fusion filter's noises and iterations (the iterated EKF of section
/// IV-C). Defaults suit the simulated robot.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct FilterConfig {
    /// σ of an LED's image position (px).
    pub pixel_sigma_px: f64,
    /// σ of the kinematic pose's position (m) and orientation (rad).
    pub kinematic_sigma_m: f64,
    pub kinematic_sigma_rad: f64,
    /// White-noise acceleration of the constant-velocity model: linear
    /// (m/s^1.5) and angular (rad/s^1.5).
    pub acceleration_sigma: f64,
    pub angular_acceleration_sigma: f64,
    /// Random walk of the hand-eye transform, the slowly varying bias between
    /// kinematic and visual pose (m/√s, rad/√s), and of K1 (1/√s).
    pub hand_eye_walk_m: f64,
    pub hand_eye_walk_rad: f64,
    pub scale_walk: f64,
    /// Initial σ of pose (m, rad), velocity (m/s, rad/s), hand-eye (m, rad) and K1.
    pub initial_sigma: [f64; 7],
    /// `hybrid-verge`: initial σ of δν (rad), its random walk (rad/√s), and
    /// the σ (rad) that one frame's LEDs must pin δν to, given every other
    /// state, for δν to take part; weaker frames leave it as it is.
    pub verge_sigma_rad: f64,
    pub verge_walk_rad: f64,
    pub verge_observable_rad: f64,
    /// `hybrid-verge`: initial σ of δf, the relative focal-length
    /// correction (a calibrated focal length good to some 2 %: wider, the
    /// first frames traded δν for δf, seed 1's s0050 −0.087 for +0.006),
    /// and its random walk (1/√s). No single frame pins δf below some 0.03,
    /// but the frames of a motion do, so δf takes part in every stereo
    /// frame the estimate explains.
    pub focal_sigma: f64,
    pub focal_walk: f64,
    /// Gauss-Newton iterations stop when the step's Mahalanobis length² falls
    /// below `step_tolerance`, or after `max_iterations`.
    pub max_iterations: u32,
    pub step_tolerance: f64,
}

impl Default for FilterConfig {
    fn default() -> Self {
        Self {
            pixel_sigma_px: 0.3,
            kinematic_sigma_m: 0.001,
            kinematic_sigma_rad: 0.002,
            acceleration_sigma: 0.3,
            angular_acceleration_sigma: 1.0,
            hand_eye_walk_m: 5e-4,
            hand_eye_walk_rad: 1e-3,
            scale_walk: 1e-3,
            initial_sigma: [0.005, 0.02, 0.05, 0.1, 0.02, 0.03, 0.05],
            verge_sigma_rad: 0.1,
            verge_walk_rad: 1e-3,
            verge_observable_rad: 0.05,
            focal_sigma: 0.02,
            focal_walk: 1e-4,
            max_iterations: 5,
            step_tolerance: 1e-4,
        }
    }
}
