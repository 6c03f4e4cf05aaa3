//! The measurement geometry the estimator uses, on the *calibrated* cameras.

use nalgebra::{Isometry3, Matrix2x3, Matrix3, Point2, Point3, SMatrix, Vector3};
use vservo_geometry::so3::skew;
use vservo_model::{Camera, Intrinsics};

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

/// One camera at one gaze, as the estimator linearises it: ᶜᵃᵐH_W as a
/// rotation matrix and translation, computed once per frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    pub cam_r_w: Matrix3<f64>,
    pub cam_t_w: Vector3<f64>,
    pub intrinsics: Intrinsics,
}

impl CameraView {
    pub fn new(camera: &Camera, w_h_c: &Isometry3<f64>) -> Self {
        let cam_h_w = camera.cam_h_w(w_h_c);
        Self {
            cam_r_w: cam_h_w.rotation.to_rotation_matrix().into_inner(),
            cam_t_w: cam_h_w.translation.vector,
            intrinsics: camera.intrinsics,
        }
    }

    /// The same camera turned in by `delta` more about its own y axis (its
    /// centre stays): ᶜᵃᵐ'H_W = Ry(−δ) · ᶜᵃᵐH_W, as `StereoRig::camera` turns it.
    pub fn turned(&self, delta: f64) -> Self {
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), -delta).into_inner();
        Self {
            cam_r_w: r * self.cam_r_w,
            cam_t_w: r * self.cam_t_w,
            intrinsics: self.intrinsics,
        }
    }

    /// The same camera with its focal length scaled by `scale` (the principal
    /// point stays), as `StereoRig::corrected_by` scales it.
    pub fn focused(&self, scale: f64) -> Self {
        let mut intrinsics = self.intrinsics;
        intrinsics.fx *= scale;
        intrinsics.fy *= scale;
        Self {
            intrinsics,
            ..*self
        }
    }
}

/// Eq. 15 and its Jacobian: the image of LED i for the pose (ᵂR_E, ᵂp_E) and
/// scale `k1`, with the 2x9 derivative with respect to (δp, δθ, δK1, δturn,
/// δf), where the pose error acts on the left in W: ᵂH_E = (exp(δθ) ᵂR̂_E,
/// ᵂp̂_E + δp), δturn turns the camera in about its own y axis
/// (`CameraView::turned`), and δf scales its focal length by 1 + δf
/// (`CameraView::focused`).
/// None when the LED would be behind the camera.
pub fn project_led_jacobian(
    view: &CameraView,
    w_r_e: &Matrix3<f64>,
    w_p_e: &Vector3<f64>,
    k1: f64,
    e_g: &Point3<f64>,
) -> Option<(Point2<f64>, SMatrix<f64, 2, 9>)> {
    let w_g = w_r_e * e_g.coords;
    let c = view.cam_r_w * (w_g * k1 + w_p_e) + view.cam_t_w;
    let uv = view.intrinsics.project(&Point3::from(c))?;
    let (iz, k) = (1.0 / c.z, &view.intrinsics);
    let d_proj = Matrix2x3::new(
        k.fx * iz,
        0.0,
        -k.fx * c.x * iz * iz,
        0.0,
        k.fy * iz,
        -k.fy * c.y * iz * iz,
    );
    let d_p = d_proj * view.cam_r_w;
    let mut jac = SMatrix::<f64, 2, 9>::zeros();
    jac.fixed_view_mut::<2, 3>(0, 0).copy_from(&d_p);
    jac.fixed_view_mut::<2, 3>(0, 3)
        .copy_from(&(-d_p * skew(&(w_g * k1))));
    jac.fixed_view_mut::<2, 1>(0, 6).copy_from(&(d_p * w_g));
    // d/dδ of Ry(−δ) c is c × y.
    jac.fixed_view_mut::<2, 1>(0, 7)
        .copy_from(&(d_proj * c.cross(&Vector3::y())));
    jac.set_column(8, &(uv - Point2::new(k.cx, k.cy)));
    Some((uv, jac))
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
