//! The grasping target: markers A and B, and the object frame O.

use nalgebra::{Isometry3, Point3, Vector3};

use crate::gripper::frame_from_axes;

/// Marker radius (m).
pub const MARKER_RADIUS_M: f64 = 0.008;

/// The two coloured markers, in W.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    /// Marker A (green).
    pub a: Point3<f64>,
    /// Marker B (blue).
    pub b: Point3<f64>,
}

impl Target {
    /// ᵂH_O of the true markers.
    pub fn w_h_o(&self) -> Isometry3<f64> {
        object_frame(&self.a, &self.b)
    }
}

/// The object frame from two marker positions in W: origin at A, y towards B,
/// z = W's y axis (down) made orthogonal to y, so the gripper comes from
/// above, x = y × z (for B to the left of A, towards the head). Two points fix
/// only five degrees of freedom; W's vertical fixes the roll about A-B.
/// Degenerate for a vertical A-B, which scenarios reject.
pub fn object_frame(a: &Point3<f64>, b: &Point3<f64>) -> Isometry3<f64> {
    let y = (b - a).normalize();
    let down = Vector3::y();
    let z = (down - y * y.dot(&down)).normalize();
    frame_from_axes(*a, y.cross(&z), y, z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn object_frame_convention() {
        let t = Target {
            a: Point3::new(0.05, 0.3, 0.6),
            b: Point3::new(-0.01, 0.3, 0.6),
        };
        let o = t.w_h_o();
        assert!((o * Point3::origin() - t.a).norm() < 1e-15);
        let r = o.rotation;
        assert!(
            (r * Vector3::y() - (-Vector3::x())).norm() < 1e-12,
            "y points left, to B"
        );
        assert!(
            (r * Vector3::z() - Vector3::y()).norm() < 1e-12,
            "z points down"
        );
        assert!(
            (r * Vector3::x() - (-Vector3::z())).norm() < 1e-12,
            "x points towards the head"
        );
    }
}
