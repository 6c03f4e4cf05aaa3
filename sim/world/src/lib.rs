//! The simulated world of vservo: an upper-torso robot (Puma 560 arm, pan/tilt
//! stereo head, LED gripper) and a two-marker target, with *true* models the
//! simulator moves and renders with, and *nominal/calibrated* models the rest
//! of the system believes. Every calibration or kinematic error of a scenario
//! enters only through the difference between the two.

mod noise;
pub mod render;
mod texture;
pub mod world;

// The robot's own types: the true world is built of the same ones.
pub use render::{CameraTruth, Renderer};
pub use vservo_model::{
    Camera, CartesianController, FRAME_DT_S, Gaze, Gripper, Intrinsics, Joints, LED_COUNT,
    MotionReport, Puma560, RobotModel, StereoRig, Target, gripper, head, puma, target,
};
pub use world::{World, WorldError};
