//! The simulated world of vservo: an upper-torso robot (Puma 560 arm, pan/tilt
//! stereo head, LED gripper) and a two-marker target, with *true* models the
//! simulator moves and renders with, and *nominal/calibrated* models the rest
//! of the system believes. Every calibration or kinematic error of a scenario
//! enters only through the difference between the two.

pub mod gripper;
pub mod head;
mod noise;
pub mod puma;
pub mod render;
pub mod target;
mod texture;
pub mod world;

pub use gripper::{Gripper, LED_COUNT};
pub use head::{Camera, Gaze, Intrinsics, StereoRig};
pub use puma::{CartesianController, Joints, MotionReport, Puma560};
pub use render::{CameraTruth, Renderer};
pub use target::Target;
pub use world::{FRAME_DT_S, World, WorldError};
