//! The SO(3) calculus of an error-state filter: orientation errors are small
//! rotation vectors applied on the left, R = exp([δθ]×) R̂, so that no Euler
//! singularity can occur anywhere.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// [a]×, the matrix of the cross product a × ·.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// exp: rotation vector to rotation.
pub fn exp(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*phi)
}

/// log: rotation to rotation vector, angle in [0, π].
pub fn log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// J_l(φ): exp(φ + ε) ≈ exp(J_l(φ) ε) exp(φ).
pub fn left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = skew(phi);
    if theta < 1e-6 {
        return Matrix3::identity() + 0.5 * k + k * k / 6.0;
    }
    let t2 = theta * theta;
    Matrix3::identity()
        + (1.0 - theta.cos()) / t2 * k
        + (theta - theta.sin()) / (t2 * theta) * k * k
}

/// J_r⁻¹(φ): log(exp(φ) exp(ε)) ≈ φ + J_r⁻¹(φ) ε.
pub fn right_jacobian_inverse(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = skew(phi);
    let c = if theta < 1e-6 {
        1.0 / 12.0 + theta * theta / 720.0
    } else {
        1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    Matrix3::identity() + 0.5 * k + c * k * k
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    // Norms stay below π, where log is the inverse of exp.
    fn vec3(r: f64) -> impl Strategy<Value = Vector3<f64>> {
        proptest::array::uniform3(-r..r).prop_map(Vector3::from)
    }

    proptest! {
        #[test]
        fn left_jacobian_matches_finite_differences(phi in vec3(1.5), e in vec3(1.0)) {
            let eps = 1e-6;
            let lhs = exp(&(phi + e * eps)) * exp(&phi).inverse();
            let want = left_jacobian(&phi) * e;
            prop_assert!((log(&lhs) / eps - want).norm() < 1e-5 * (1.0 + want.norm()));
        }

        #[test]
        fn right_jacobian_inverse_matches_finite_differences(phi in vec3(1.5), e in vec3(1.0)) {
            let eps = 1e-6;
            let got = (log(&(exp(&phi) * exp(&(e * eps)))) - phi) / eps;
            let want = right_jacobian_inverse(&phi) * e;
            prop_assert!((got - want).norm() < 1e-5 * (1.0 + want.norm()));
        }
    }

    #[test]
    fn skew_is_the_cross_product() {
        let (a, b) = (Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.3, 0.7, -1.1));
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
    }
}
