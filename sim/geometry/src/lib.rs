//! The frame and pose mathematics every part of vservo shares.
//!
//! Frames are named as in Taylor and Kleeman (Fig. 2): `W` head base, `C` stereo
//! head (after pan and tilt), `L`/`R` the two cameras, `B` the Puma base, `E` the
//! end-effector (flange), `G` the grasp frame, `O` the object. A transform that
//! maps points from frame A into frame B is named `b_h_a` (the paper's ᴮH_A),
//! so `w_h_e * e_x` gives ᵂX and compositions read right to left:
//! `b_h_e = b_h_w * w_h_e`.

mod pose;
mod screw;
mod similarity;
pub mod so3;

pub use pose::{PoseVector, angle_axis, from_rotation_vector, rotation_vector};
pub use screw::{Screw, adjoint};
pub use similarity::similarity_fit;

pub use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
    Vector6,
};
