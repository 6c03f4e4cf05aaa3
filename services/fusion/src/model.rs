//! The kinematic measurement model. The visual one, eq. 15, lives with the
//! gripper measurement (`vservo_vision::model`).

use nalgebra::{Isometry3, SMatrix, Translation3, Vector3, Vector6};
use vservo_geometry::so3;

/// How the filter reads ᵂH_E against the metric kinematics. The paper's
/// eq. 16 takes it as metric. A baseline error scales the whole
/// reconstruction by K1 about W's origin, the cameras' midpoint (NOTES 1),
/// not only the LED model; `Scaled(K1)` reads ᵂH_E that way, so a constant
/// hand-eye transform explains the arm's motion at any K1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    Metric,
    Scaled(f64),
}

impl Reading {
    fn k1(self) -> f64 {
        match self {
            Reading::Metric => 1.0,
            Reading::Scaled(k1) => k1,
        }
    }
}

/// S(1/K1) · ᵂH_E: the metric pose of a reconstructed one.
fn metric(w_h_e: &Isometry3<f64>, reading: Reading) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(w_h_e.translation.vector / reading.k1()),
        w_h_e.rotation,
    )
}

/// Eq. 16: ᴮĤ_E = ᴮH_W · ᵂĤ_E, the kinematic pose the state predicts
/// (with ᵂĤ_E made metric first under `Reading::Scaled`).
pub fn predicted_kinematic_pose(
    b_h_w: &Isometry3<f64>,
    w_h_e: &Isometry3<f64>,
    reading: Reading,
) -> Isometry3<f64> {
    b_h_w * metric(w_h_e, reading)
}

/// Eq. 16 solved for the pose: ᵂH_E = (ᴮH_W)⁻¹ · ᴮH_E, scaled back into the
/// reconstruction under `Reading::Scaled`.
pub fn pose_from_kinematics(
    b_h_w: &Isometry3<f64>,
    b_h_e: &Isometry3<f64>,
    reading: Reading,
) -> Isometry3<f64> {
    let w_h_e = b_h_w.inverse() * b_h_e;
    Isometry3::from_parts(
        Translation3::from(w_h_e.translation.vector * reading.k1()),
        w_h_e.rotation,
    )
}

/// Eq. 16 solved for the hand-eye transform: ᴮH_W = ᴮH_E · (ᵂH_E)⁻¹.
pub fn hand_eye_from(
    w_h_e: &Isometry3<f64>,
    b_h_e: &Isometry3<f64>,
    reading: Reading,
) -> Isometry3<f64> {
    b_h_e * metric(w_h_e, reading).inverse()
}

/// The residual of a measured kinematic pose against eq. 16, as (position,
/// rotation vector) in B: r = (p − p̂, log(R R̂ᵀ)), and H with
/// r(x ⊞ δ) ≈ r(x) − H δ, over (δp_WE, δθ_WE, δp_BW, δθ_BW, δK1). The K1
/// column is zero under `Reading::Metric`.
pub fn kinematic_residual(
    b_h_w: &Isometry3<f64>,
    w_h_e: &Isometry3<f64>,
    reading: Reading,
    b_h_e: &Isometry3<f64>,
) -> (Vector6<f64>, SMatrix<f64, 6, 13>) {
    let k1 = reading.k1();
    let predicted = predicted_kinematic_pose(b_h_w, w_h_e, reading);
    let dp = b_h_e.translation.vector - predicted.translation.vector;
    let dr = so3::log(&(b_h_e.rotation * predicted.rotation.inverse()));
    let b_r_w = b_h_w.rotation.to_rotation_matrix().into_inner();
    let lever: Vector3<f64> = b_r_w * w_h_e.translation.vector / k1;
    let jr = so3::right_jacobian_inverse(&dr);
    let mut h = SMatrix::<f64, 6, 13>::zeros();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&(b_r_w / k1));
    h.fixed_view_mut::<3, 3>(0, 6)
        .copy_from(&nalgebra::Matrix3::identity());
    h.fixed_view_mut::<3, 3>(0, 9)
        .copy_from(&(-so3::skew(&lever)));
    h.fixed_view_mut::<3, 3>(3, 3).copy_from(&(jr * b_r_w));
    h.fixed_view_mut::<3, 3>(3, 9).copy_from(&jr);
    if let Reading::Scaled(_) = reading {
        h.fixed_view_mut::<3, 1>(0, 12).copy_from(&(-lever / k1));
    }
    let mut r = Vector6::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(&dp);
    r.fixed_rows_mut::<3>(3).copy_from(&dr);
    (r, h)
}
