//! What the robot knows of itself, and nothing of the world it is in: the
//! pan/tilt stereo head and its cameras, the Puma 560's DH kinematics, the
//! gripper's LEDs and grasp frame, the target's frame convention, and the
//! calibration document (`vservo_schemas::Calibration`) these are read from.
//! The services see the robot only through this crate; the simulator builds
//! its true world from the same types and the scenario's errors.

pub mod calibration;
pub mod gripper;
pub mod head;
pub mod puma;
pub mod target;
pub mod urdf;

pub use calibration::{RobotModel, mount_w_h_b};
pub use gripper::{Gripper, LED_COUNT};
pub use head::{Camera, Gaze, Intrinsics, StereoRig};
pub use puma::{CartesianController, JOINT_NAMES, Joints, MotionReport, Puma560};
pub use target::Target;

/// One camera frame at 25 Hz.
pub const FRAME_DT_S: f64 = 0.04;
