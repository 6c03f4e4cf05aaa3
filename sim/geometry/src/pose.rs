//! Pose vectors (X, Y, Z, φ, θ, ψ) and rotation parameterisations.

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// The paper's pose vector ᴬp_B = (X, Y, Z, φ, θ, ψ).
///
/// Euler convention (one for all of vservo): roll φ about x, pitch θ about y,
/// yaw ψ about z, composed as R = Rz(ψ) · Ry(θ) · Rx(φ) (fixed-axis x-y-z). It is
/// singular only at θ = ±π/2; nothing in vservo filters on these angles, they
/// are for reading and writing poses.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PoseVector {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub phi: f64,
    pub theta: f64,
    pub psi: f64,
}

impl PoseVector {
    pub fn from_isometry(h: &Isometry3<f64>) -> Self {
        let t = h.translation.vector;
        let (phi, theta, psi) = h.rotation.euler_angles();
        Self {
            x: t.x,
            y: t.y,
            z: t.z,
            phi,
            theta,
            psi,
        }
    }

    pub fn to_isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(self.x, self.y, self.z),
            UnitQuaternion::from_euler_angles(self.phi, self.theta, self.psi),
        )
    }

    pub fn as_vector(&self) -> Vector6<f64> {
        Vector6::new(self.x, self.y, self.z, self.phi, self.theta, self.psi)
    }

    pub fn from_vector(v: &Vector6<f64>) -> Self {
        Self {
            x: v[0],
            y: v[1],
            z: v[2],
            phi: v[3],
            theta: v[4],
            psi: v[5],
        }
    }
}

/// Angle and unit axis of a rotation, the (θ, A) of eq. 2. The angle lies in
/// [0, π]; the identity has angle 0 and, by convention, the x axis.
pub fn angle_axis(q: &UnitQuaternion<f64>) -> (f64, Unit<Vector3<f64>>) {
    match q.axis_angle() {
        Some((axis, angle)) => (angle, axis),
        None => (0.0, Vector3::x_axis()),
    }
}

/// The rotation vector θA of a rotation (the exponential coordinates).
pub fn rotation_vector(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// Pose from a translation and a rotation vector, the form the scenario's
/// error poses take.
pub fn from_rotation_vector(translation: Vector3<f64>, rotation: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(translation),
        UnitQuaternion::from_scaled_axis(rotation),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn pose_strategy() -> impl Strategy<Value = PoseVector> {
        (
            -2.0..2.0f64,
            -2.0..2.0f64,
            -2.0..2.0f64,
            -3.1..3.1f64,
            -1.5..1.5f64,
            -3.1..3.1f64,
        )
            .prop_map(|(x, y, z, phi, theta, psi)| PoseVector {
                x,
                y,
                z,
                phi,
                theta,
                psi,
            })
    }

    proptest! {
        #[test]
        fn pose_vector_round_trips(p in pose_strategy()) {
            let back = PoseVector::from_isometry(&p.to_isometry());
            prop_assert!((back.as_vector() - p.as_vector()).abs().max() < 1e-9);
        }

        #[test]
        fn euler_convention_is_rz_ry_rx(p in pose_strategy()) {
            let r = p.to_isometry().rotation.to_rotation_matrix();
            let expect = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), p.psi)
                * nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), p.theta)
                * nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), p.phi);
            prop_assert!((r.matrix() - expect.matrix()).abs().max() < 1e-12);
        }

        #[test]
        fn composition_and_inverse(a in pose_strategy(), b in pose_strategy()) {
            let (ha, hb) = (a.to_isometry(), b.to_isometry());
            let id = ha * hb * (ha * hb).inverse();
            prop_assert!(id.translation.vector.norm() < 1e-9);
            prop_assert!(id.rotation.angle() < 1e-9);
            // Associativity on a point: (A·B)·X = A·(B·X).
            let x = nalgebra::Point3::new(0.3, -0.2, 0.7);
            prop_assert!(((ha * hb) * x - ha * (hb * x)).norm() < 1e-12);
        }

        #[test]
        fn angle_axis_reconstructs_rotation(rv in proptest::array::uniform3(-1.7..1.7f64)) {
            let v = Vector3::from(rv);
            let q = UnitQuaternion::from_scaled_axis(v);
            let (angle, axis) = angle_axis(&q);
            prop_assert!((0.0..=std::f64::consts::PI).contains(&angle));
            let back = UnitQuaternion::from_axis_angle(&axis, angle);
            prop_assert!(back.angle_to(&q) < 1e-9);
            prop_assert!((rotation_vector(&q) - v).norm() < 1e-9);
        }
    }

    #[test]
    fn identity_angle_axis() {
        let (angle, axis) = angle_axis(&UnitQuaternion::identity());
        assert_eq!(angle, 0.0);
        assert_eq!(axis.into_inner(), Vector3::x());
    }
}
