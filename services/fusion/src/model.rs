//! The kinematic measurement model. The visual one, eq. 15, lives with the
//! gripper measurement (`vservo_vision::model`).

use nalgebra::{Isometry3, SMatrix, Vector3, Vector6};
use vservo_geometry::so3;

/// Eq. 16: ᴮĤ_E = ᴮH_W · ᵂĤ_E, the kinematic pose the state predicts.
pub fn predicted_kinematic_pose(b_h_w: &Isometry3<f64>, w_h_e: &Isometry3<f64>) -> Isometry3<f64> {
    b_h_w * w_h_e
}

/// Eq. 16 solved for the pose: ᵂH_E = (ᴮH_W)⁻¹ · ᴮH_E.
pub fn pose_from_kinematics(b_h_w: &Isometry3<f64>, b_h_e: &Isometry3<f64>) -> Isometry3<f64> {
    b_h_w.inverse() * b_h_e
}

/// The residual of a measured kinematic pose against eq. 16, as (position,
/// rotation vector) in B: r = (p − p̂, log(R R̂ᵀ)), and H with
/// r(x ⊞ δ) ≈ r(x) − H δ, over (δp_WE, δθ_WE, δp_BW, δθ_BW).
pub fn kinematic_residual(
    b_h_w: &Isometry3<f64>,
    w_h_e: &Isometry3<f64>,
    b_h_e: &Isometry3<f64>,
) -> (Vector6<f64>, SMatrix<f64, 6, 12>) {
    let predicted = predicted_kinematic_pose(b_h_w, w_h_e);
    let dp = b_h_e.translation.vector - predicted.translation.vector;
    let dr = so3::log(&(b_h_e.rotation * predicted.rotation.inverse()));
    let b_r_w = b_h_w.rotation.to_rotation_matrix().into_inner();
    let lever: Vector3<f64> = b_r_w * w_h_e.translation.vector;
    let jr = so3::right_jacobian_inverse(&dr);
    let mut h = SMatrix::<f64, 6, 12>::zeros();
    h.fixed_view_mut::<3, 3>(0, 0).copy_from(&b_r_w);
    h.fixed_view_mut::<3, 3>(0, 6)
        .copy_from(&nalgebra::Matrix3::identity());
    h.fixed_view_mut::<3, 3>(0, 9)
        .copy_from(&(-so3::skew(&lever)));
    h.fixed_view_mut::<3, 3>(3, 3).copy_from(&(jr * b_r_w));
    h.fixed_view_mut::<3, 3>(3, 9).copy_from(&jr);
    let mut r = Vector6::zeros();
    r.fixed_rows_mut::<3>(0).copy_from(&dp);
    r.fixed_rows_mut::<3>(3).copy_from(&dr);
    (r, h)
}
