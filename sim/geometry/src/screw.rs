//! Velocity screws and their change of frame.

use nalgebra::{Isometry3, Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// A velocity screw (Ω, V): angular and linear velocity of a frame's origin,
/// expressed in some frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Screw {
    /// Angular velocity Ω (rad/s).
    pub omega: [f64; 3],
    /// Linear velocity V of the frame origin (m/s).
    pub v: [f64; 3],
}

impl Screw {
    pub const ZERO: Screw = Screw {
        omega: [0.0; 3],
        v: [0.0; 3],
    };

    pub fn new(omega: Vector3<f64>, v: Vector3<f64>) -> Self {
        Self {
            omega: omega.into(),
            v: v.into(),
        }
    }

    pub fn omega(&self) -> Vector3<f64> {
        Vector3::from(self.omega)
    }

    pub fn v(&self) -> Vector3<f64> {
        Vector3::from(self.v)
    }

    /// Stacked as (V, Ω), the row order of the Puma's geometric Jacobian.
    pub fn linear_first(&self) -> Vector6<f64> {
        let (v, w) = (self.v(), self.omega());
        Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z)
    }

    /// Change of frame of a velocity screw (Hutchinson, Hager and Corke 1996,
    /// eq. 9): a rigid body moving with screw ᴮṙ = (ᴮΩ, ᴮV) at the origin of B
    /// moves, seen at the origin of A and in A's axes, with
    /// ᴬΩ = R ᴮΩ and ᴬV = R ᴮV + p × (R ᴮΩ), where ᴬH_B = (R, p).
    ///
    /// `a_h_b` is ᴬH_B; `self` is expressed in B. This is the "tool-tip"
    /// transform that carries a grasp-frame screw to the end-effector through ᴱH_G.
    pub fn transform(&self, a_h_b: &Isometry3<f64>) -> Screw {
        let r = a_h_b.rotation;
        let p = a_h_b.translation.vector;
        let omega = r * self.omega();
        let v = r * self.v() + p.cross(&omega);
        Screw::new(omega, v)
    }

    /// Expresses the screw in rotated axes without moving the reference point.
    pub fn rotate(&self, r: &nalgebra::UnitQuaternion<f64>) -> Screw {
        Screw::new(r * self.omega(), r * self.v())
    }
}

/// The 6x6 matrix of [`Screw::transform`], acting on (V, Ω) stacked linear
/// first: the adjoint of ᴬH_B.
pub fn adjoint(a_h_b: &Isometry3<f64>) -> Matrix6<f64> {
    let r = a_h_b.rotation.to_rotation_matrix().into_inner();
    let p = a_h_b.translation.vector;
    let px: Matrix3<f64> = p.cross_matrix();
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(&(px * r));
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::from_rotation_vector;
    use proptest::prelude::*;

    fn iso() -> impl Strategy<Value = Isometry3<f64>> {
        (
            proptest::array::uniform3(-1.0..1.0f64),
            proptest::array::uniform3(-2.0..2.0f64),
        )
            .prop_map(|(t, r)| from_rotation_vector(Vector3::from(t), Vector3::from(r)))
    }

    fn screw() -> impl Strategy<Value = Screw> {
        (
            proptest::array::uniform3(-1.0..1.0f64),
            proptest::array::uniform3(-1.0..1.0f64),
        )
            .prop_map(|(w, v)| Screw { omega: w, v })
    }

    proptest! {
        /// The screw transform must agree with moving the body for a short time:
        /// a point fixed to the body at B's origin, seen from A.
        #[test]
        fn transform_matches_finite_motion(a_h_b in iso(), s in screw()) {
            let dt = 1e-6;
            // Motion of B over dt, expressed in B: exp of the screw.
            let b_motion = from_rotation_vector(s.v() * dt, s.omega() * dt);
            let a_h_b_later = a_h_b * b_motion;
            // A's origin, as a point of the moving body, expressed in A.
            let body_point_b = a_h_b.inverse() * nalgebra::Point3::origin();
            let moved = a_h_b_later * body_point_b;
            let expect = s.transform(&a_h_b);
            prop_assert!((moved.coords / dt - expect.v()).norm() < 1e-5);
            let drot = a_h_b_later.rotation * a_h_b.rotation.inverse();
            prop_assert!((drot.scaled_axis() / dt - expect.omega()).norm() < 1e-5);
        }

        #[test]
        fn transform_composes_and_inverts(a_h_b in iso(), b_h_c in iso(), s in screw()) {
            let two_steps = s.transform(&b_h_c).transform(&a_h_b);
            let one_step = s.transform(&(a_h_b * b_h_c));
            prop_assert!((two_steps.linear_first() - one_step.linear_first()).norm() < 1e-12);
            let back = s.transform(&a_h_b).transform(&a_h_b.inverse());
            prop_assert!((back.linear_first() - s.linear_first()).norm() < 1e-12);
        }

        #[test]
        fn adjoint_matches_transform(a_h_b in iso(), s in screw()) {
            let m = adjoint(&a_h_b) * s.linear_first();
            prop_assert!((m - s.transform(&a_h_b).linear_first()).norm() < 1e-12);
        }
    }
}
