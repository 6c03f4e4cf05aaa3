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

pub use pose::{PoseVector, angle_axis, from_rotation_vector, rotation_vector};
pub use screw::{Screw, adjoint};

pub use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
    Vector6,
};

/// The coordinate frames of the paper (Fig. 2), used to label transforms in
/// messages and recordings.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
pub enum Frame {
    /// Head base: fixed to the torso, origin at the pan/tilt centre.
    W,
    /// Stereo head after pan and tilt; the cameras sit at ᶜX = ±b.
    C,
    /// Left camera (optical frame: x right, y down, z along the optical axis).
    L,
    /// Right camera.
    R,
    /// Puma base.
    B,
    /// End-effector: the Puma flange.
    E,
    /// Grasp frame: midpoint of the fingertip LEDs G3 and G5, y towards G5.
    G,
    /// Object frame: at marker A, y towards marker B.
    O,
}

impl Frame {
    pub const ALL: [Frame; 8] = [
        Frame::W,
        Frame::C,
        Frame::L,
        Frame::R,
        Frame::B,
        Frame::E,
        Frame::G,
        Frame::O,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Frame::W => "W",
            Frame::C => "C",
            Frame::L => "L",
            Frame::R => "R",
            Frame::B => "B",
            Frame::E => "E",
            Frame::G => "G",
            Frame::O => "O",
        }
    }
}
