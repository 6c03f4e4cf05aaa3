//! The endpoint open-loop baseline: no filter; the pose comes from the
//! kinematic pose through the hand-eye transform found at initialisation.

use nalgebra::Isometry3;

use crate::model::{Reading, pose_from_kinematics};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eol {
    /// ᴮH_W from the autonomous initialisation, never updated.
    pub b_h_w: Isometry3<f64>,
}

impl Eol {
    pub fn w_h_e(&self, b_h_e: &Isometry3<f64>) -> Isometry3<f64> {
        pose_from_kinematics(&self.b_h_w, b_h_e, Reading::Metric)
    }
}
