//! The filter state x = (ᵂp_E, ᵂṙ_E, ᴮp_W, K1, δν, δf) and its error-state calculus.
//! Orientations are kept as rotations; their errors are rotation vectors
//! applied on the left (R = exp(δθ) R̂), so the filter has no singularity.

use nalgebra::{Isometry3, Point3, SMatrix, SVector, Translation3, Vector3};
use vservo_geometry::{Screw, so3};

/// The error state's blocks, where the estimate's covariance says: the
/// states the measurements touch first (pose, hand-eye, K1, verge and focal
/// corrections); the velocity, which no measurement sees directly, last.
pub use vservo_schemas::messages::covariance::{
    DIM, FOCAL, HAND_EYE_POS, HAND_EYE_ROT, OMEGA, POS, ROT, SCALE, VEL, VERGE,
};
/// The number of measured states.
pub const MEASURED: usize = 15;

pub type Tangent = SVector<f64, DIM>;
pub type Covariance = SMatrix<f64, DIM, DIM>;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// ᵂH_E, the end-effector pose.
    pub w_h_e: Isometry3<f64>,
    /// ᵂṙ_E: velocity of E's origin and angular velocity, both in W's axes.
    pub velocity: Screw,
    /// ᴮH_W, the hand-eye transform.
    pub b_h_w: Isometry3<f64>,
    /// K1, the scale that absorbs the camera calibration errors (eq. 8).
    pub k1: f64,
    /// δν, added to the calibrated verge of each camera (`hybrid-verge`;
    /// zero and frozen otherwise).
    pub verge: f64,
    /// δf: the calibrated focal length of both cameras is f · (1 + δf)
    /// (`hybrid-verge`; zero and frozen otherwise).
    pub focal: f64,
}

fn moved(h: &Isometry3<f64>, dp: Vector3<f64>, dtheta: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(h.translation.vector + dp),
        so3::exp(&dtheta) * h.rotation,
    )
}

impl State {
    /// x ⊞ δ.
    pub fn plus(&self, d: &Tangent) -> State {
        let v3 = |i: usize| d.fixed_rows::<3>(i).into_owned();
        State {
            w_h_e: moved(&self.w_h_e, v3(POS), v3(ROT)),
            velocity: Screw::new(
                self.velocity.omega() + v3(OMEGA),
                self.velocity.v() + v3(VEL),
            ),
            b_h_w: moved(&self.b_h_w, v3(HAND_EYE_POS), v3(HAND_EYE_ROT)),
            k1: self.k1 + d[SCALE],
            verge: self.verge + d[VERGE],
            focal: self.focal + d[FOCAL],
        }
    }

    /// x ⊟ y: the δ with y ⊞ δ = x.
    pub fn minus(&self, y: &State) -> Tangent {
        let mut d = Tangent::zeros();
        let mut put = |i: usize, v: Vector3<f64>| d.fixed_rows_mut::<3>(i).copy_from(&v);
        put(
            POS,
            self.w_h_e.translation.vector - y.w_h_e.translation.vector,
        );
        put(
            ROT,
            so3::log(&(self.w_h_e.rotation * y.w_h_e.rotation.inverse())),
        );
        put(VEL, self.velocity.v() - y.velocity.v());
        put(OMEGA, self.velocity.omega() - y.velocity.omega());
        put(
            HAND_EYE_POS,
            self.b_h_w.translation.vector - y.b_h_w.translation.vector,
        );
        put(
            HAND_EYE_ROT,
            so3::log(&(self.b_h_w.rotation * y.b_h_w.rotation.inverse())),
        );
        d[SCALE] = self.k1 - y.k1;
        d[VERGE] = self.verge - y.verge;
        d[FOCAL] = self.focal - y.focal;
        d
    }

    /// Constant-velocity motion over `dt`; the calibration stays constant.
    pub fn predicted(&self, dt: f64) -> State {
        let d = self.velocity.v() * dt;
        State {
            w_h_e: moved(&self.w_h_e, d, self.velocity.omega() * dt),
            ..*self
        }
    }

    /// The scaled LED model point K1 · ᴱG_i in W, where the estimate puts LED i
    /// (the Ĝ_i of eqs. 17 and 18).
    pub fn w_g(&self, e_g: &Point3<f64>) -> Point3<f64> {
        self.w_h_e * Point3::from(e_g.coords * self.k1)
    }

    pub fn is_finite(&self) -> bool {
        let iso = |h: &Isometry3<f64>| {
            h.translation.vector.iter().all(|v| v.is_finite())
                && h.rotation.coords.iter().all(|v| v.is_finite())
        };
        iso(&self.w_h_e)
            && iso(&self.b_h_w)
            && self
                .velocity
                .omega
                .iter()
                .chain(&self.velocity.v)
                .all(|v| v.is_finite())
            && self.k1.is_finite()
            && self.verge.is_finite()
            && self.focal.is_finite()
    }
}

/// ∂(x ⊞ δ predicted) / ∂δ: the error-state transition over `dt`.
pub fn transition(x: &State, dt: f64) -> Covariance {
    let mut f = Covariance::identity();
    let phi = x.velocity.omega() * dt;
    f.fixed_view_mut::<3, 3>(POS, VEL)
        .copy_from(&(nalgebra::Matrix3::identity() * dt));
    f.fixed_view_mut::<3, 3>(ROT, ROT)
        .copy_from(so3::exp(&phi).to_rotation_matrix().matrix());
    f.fixed_view_mut::<3, 3>(ROT, OMEGA)
        .copy_from(&(so3::left_jacobian(&phi) * dt));
    f
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> State {
        State {
            w_h_e: Isometry3::new(Vector3::new(0.1, 0.2, 0.6), Vector3::new(0.3, -0.2, 1.0)),
            velocity: Screw::new(Vector3::new(0.5, -0.3, 0.8), Vector3::new(0.05, 0.0, -0.02)),
            b_h_w: Isometry3::new(Vector3::new(0.2, -0.9, 0.1), Vector3::new(1.2, 0.1, -0.4)),
            k1: 1.1,
            verge: -0.02,
            focal: 0.01,
        }
    }

    #[test]
    fn plus_and_minus_invert_each_other() {
        let x = sample();
        let d = Tangent::from_fn(|i, _| 0.01 * (i as f64 - 9.0));
        assert!((x.plus(&d).minus(&x) - d).norm() < 1e-12);
    }

    #[test]
    fn transition_matches_finite_differences() {
        let (x, dt, eps) = (sample(), 0.04, 1e-6);
        let f = transition(&x, dt);
        let base = x.predicted(dt);
        for j in 0..DIM {
            let mut d = Tangent::zeros();
            d[j] = eps;
            let col = x.plus(&d).predicted(dt).minus(&base) / eps;
            assert!((col - f.column(j)).norm() < 1e-6, "column {j}");
        }
    }
}
