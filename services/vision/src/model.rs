//! The measurement geometry the estimator uses, on the *calibrated* cameras.

use nalgebra::{Isometry3, Point2, Point3, Vector3};
use vservo_sim::Camera;

/// Eq. 15: ᴸ'ᴿĝ_i = ᴸ'ᴿP · ᶜH_W · ᵂĤ_E · (K1 · ᴱG_i), the image of LED i
/// for a pose and scale (eq. 4 is the case K1 = 1). `c_h_w` is the head's
/// (ᵂH_C)⁻¹; None when the LED would be behind the camera.
pub fn project_led(
    camera: &Camera,
    c_h_w: &Isometry3<f64>,
    w_h_e: &Isometry3<f64>,
    k1: f64,
    e_g: &Point3<f64>,
) -> Option<Point2<f64>> {
    let cam_h_c = camera.c_h_cam.inverse();
    camera
        .intrinsics
        .project(&(cam_h_c * (c_h_w * (w_h_e * Point3::from(e_g.coords * k1)))))
}

/// Stereo reconstruction of one point from its two images, in W: the
/// midpoint of the closest approach of the two rays (the least-squares point
/// of eq. 7 for a verged rig). None for parallel rays.
pub fn triangulate(
    left: &Camera,
    right: &Camera,
    w_h_c: &Isometry3<f64>,
    uv_l: &Point2<f64>,
    uv_r: &Point2<f64>,
) -> Option<Point3<f64>> {
    let ray = |cam: &Camera, uv: &Point2<f64>| {
        let w_h_cam = w_h_c * cam.c_h_cam;
        (
            w_h_cam * Point3::origin(),
            w_h_cam.rotation * cam.intrinsics.ray(uv.x, uv.y),
        )
    };
    let ((o1, d1), (o2, d2)) = (ray(left, uv_l), ray(right, uv_r));
    let w0: Vector3<f64> = o1 - o2;
    let (a, b, c) = (d1.dot(&d1), d1.dot(&d2), d2.dot(&d2));
    let (d, e) = (d1.dot(&w0), d2.dot(&w0));
    let den = a * c - b * b;
    if den.abs() < 1e-12 {
        return None;
    }
    let (s, t) = ((b * e - c * d) / den, (a * e - b * d) / den);
    Some(nalgebra::center(&(o1 + d1 * s), &(o2 + d2 * t)))
}
