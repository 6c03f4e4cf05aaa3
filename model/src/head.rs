//! The pan/tilt stereo head and its pinhole cameras.
//!
//! W is the head base: x right, y down, z forward. Pan turns about W's y axis
//! (positive looks right), tilt about the panned x axis (positive looks down):
//! ᵂH_C = Ry(pan) · Rx(−tilt), with C's origin at W's. The cameras sit at
//! ᶜX = ∓b (left at −b) and are each turned in by the verge angle ν.

use nalgebra::{Isometry3, Point2, Point3, Translation3, UnitQuaternion, Vector3};

use crate::gripper::{Gripper, LED_COUNT, LED_RADIUS_M};
use vservo_schemas::{
    CameraError, CameraSide, HeadSetup, scenario::IMAGE_HEIGHT, scenario::IMAGE_WIDTH,
};

/// Pinhole intrinsics. Pixel (i, j) has its centre at (i, j); the image spans
/// [−0.5, w − 0.5] x [−0.5, h − 0.5].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    pub fn centred(focal_px: f64) -> Self {
        Self {
            fx: focal_px,
            fy: focal_px,
            cx: (IMAGE_WIDTH as f64 - 1.0) / 2.0,
            cy: (IMAGE_HEIGHT as f64 - 1.0) / 2.0,
            width: IMAGE_WIDTH,
            height: IMAGE_HEIGHT,
        }
    }

    /// These intrinsics with both focal lengths times `factor`.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            fx: self.fx * factor,
            fy: self.fy * factor,
            ..*self
        }
    }

    /// Projection of a point in the camera's optical frame; None behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        (p.z > 1e-6)
            .then(|| Point2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// Direction (not normalised, z = 1) of the ray through pixel (u, v).
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    pub fn contains(&self, p: &Point2<f64>) -> bool {
        p.x >= -0.5
            && p.y >= -0.5
            && p.x <= self.width as f64 - 0.5
            && p.y <= self.height as f64 - 0.5
    }
}

/// One camera of the rig: its pose in C and its intrinsics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub c_h_cam: Isometry3<f64>,
    pub intrinsics: Intrinsics,
}

impl Camera {
    /// Image of a point given in W, with the head at `w_h_c`.
    pub fn project_w(&self, w_h_c: &Isometry3<f64>, w_x: &Point3<f64>) -> Option<Point2<f64>> {
        self.intrinsics.project(&(self.cam_h_w(w_h_c) * w_x))
    }

    pub fn cam_h_w(&self, w_h_c: &Isometry3<f64>) -> Isometry3<f64> {
        (w_h_c * self.c_h_cam).inverse()
    }

    /// Which of the LEDs `e_g` this camera would measure with the head at
    /// `w_h_c` and E at `w_h_e` (the model scaled by `k1`): inside the image,
    /// facing the camera, clear of the gripper's body and
    /// `LED_SEPARATION_SIGMAS` from every other LED so seen.
    pub fn leds_seen(
        &self,
        w_h_c: &Isometry3<f64>,
        e_g: &[Point3<f64>; LED_COUNT],
        w_h_e: &Isometry3<f64>,
        k1: f64,
    ) -> [bool; LED_COUNT] {
        let cam_h_w = self.cam_h_w(w_h_c);
        let w_cam = w_h_c * self.c_h_cam * Point3::origin();
        // The model at K1 times its size: the camera at 1/K1 of its place.
        let shown =
            Gripper::default().visible_from(&Point3::from((w_h_e.inverse() * w_cam).coords / k1));
        let at: [Option<(Point2<f64>, f64)>; LED_COUNT] = std::array::from_fn(|i| {
            let c = cam_h_w * (w_h_e * Point3::from(e_g[i].coords * k1));
            let uv = self.intrinsics.project(&c)?;
            let sigma = (self.intrinsics.fx * LED_RADIUS_M * k1 / c.z).max(1.0);
            (shown[i] && self.intrinsics.contains(&uv)).then_some((uv, sigma))
        });
        std::array::from_fn(|i| {
            at[i].is_some_and(|(uv, sigma)| {
                (0..LED_COUNT).all(|j| {
                    j == i
                        || at[j].is_none_or(|(other, _)| {
                            (other - uv).norm() >= LED_SEPARATION_SIGMAS * sigma
                        })
                })
            })
        })
    }
}

/// Two LEDs closer in an image than this many of their blobs' σ (the LED's
/// radius in pixels) share one blob of the colour filter, or bias each
/// other's centre: neither is measured. Seed 99's s0122: at its goal the left
/// camera saw the LED pattern edge on, four LEDs in two blobs.
pub const LED_SEPARATION_SIGMAS: f64 = 4.0;

/// A stereo rig's parameters: the true ones the renderer uses, or the
/// calibrated ones the estimator believes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoRig {
    /// b: the cameras sit at ᶜX = ∓b.
    pub half_baseline: f64,
    /// ν: toe-in of each camera.
    pub verge: f64,
    /// Both cameras' pinhole intrinsics.
    pub intrinsics: Intrinsics,
}

impl StereoRig {
    pub fn from_setup(setup: &HeadSetup) -> Self {
        Self {
            half_baseline: setup.half_baseline_m,
            verge: setup.verge_rad,
            intrinsics: Intrinsics::centred(setup.focal_px),
        }
    }

    /// The calibrated model of a true rig under the scenario's `camera_error`.
    pub fn calibrated(&self, error: &CameraError) -> Self {
        Self {
            half_baseline: self.half_baseline * error.baseline_scale,
            verge: self.verge + error.verge_offset_rad,
            intrinsics: self.intrinsics.scaled(error.focal_scale),
        }
    }

    /// This rig corrected by an estimate's (δν, δf): its verge angle by
    /// δν, its focal length by the factor 1 + δf.
    pub fn corrected_by(&self, (verge, focal): (f64, f64)) -> Self {
        Self {
            verge: self.verge + verge,
            intrinsics: self.intrinsics.scaled(1.0 + focal),
            ..*self
        }
    }

    pub fn camera(&self, side: CameraSide) -> Camera {
        // The left camera at x = −b turns right (towards +x) by ν, the right one left.
        let (x, turn) = match side {
            CameraSide::Left => (-self.half_baseline, self.verge),
            CameraSide::Right => (self.half_baseline, -self.verge),
        };
        Camera {
            c_h_cam: Isometry3::from_parts(
                Translation3::new(x, 0.0, 0.0),
                UnitQuaternion::from_axis_angle(&Vector3::y_axis(), turn),
            ),
            intrinsics: self.intrinsics,
        }
    }

    pub fn cameras(&self) -> [Camera; 2] {
        [
            self.camera(CameraSide::Left),
            self.camera(CameraSide::Right),
        ]
    }
}

/// Pan and tilt of the head (rad).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Gaze {
    pub pan: f64,
    pub tilt: f64,
}

impl Gaze {
    /// ᵂH_C for this pan and tilt.
    pub fn w_h_c(&self) -> Isometry3<f64> {
        let pan = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), self.pan);
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -self.tilt);
        Isometry3::from_parts(Translation3::identity(), pan * tilt)
    }

    /// The gaze whose optical axis (C's z) passes through `w_x`.
    pub fn looking_at(w_x: &Point3<f64>) -> Self {
        let p = w_x.coords;
        Self {
            pan: p.x.atan2(p.z),
            tilt: p.y.atan2((p.x * p.x + p.z * p.z).sqrt()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn looking_at_centres_the_point() {
        let p = Point3::new(0.1, 0.3, 0.6);
        let w_h_c = Gaze::looking_at(&p).w_h_c();
        let c = w_h_c.inverse() * p;
        assert!(c.x.abs() < 1e-12 && c.y.abs() < 1e-12 && c.z > 0.0);
    }

    #[test]
    fn verged_cameras_fixate_ahead() {
        let rig = StereoRig {
            half_baseline: 0.1,
            verge: 0.15,
            intrinsics: Intrinsics::centred(450.0),
        };
        let fixation = Point3::new(0.0, 0.0, 0.1 / 0.15f64.tan());
        for cam in rig.cameras() {
            let uv = cam.project_w(&Isometry3::identity(), &fixation).unwrap();
            assert!((uv.x - cam.intrinsics.cx).abs() < 1e-9, "{uv}");
        }
        // A nearer point has positive disparity sense: left image right of right image.
        let near = Point3::new(0.0, 0.0, 0.4);
        let [l, r] = rig
            .cameras()
            .map(|c| c.project_w(&Isometry3::identity(), &near).unwrap());
        assert!(l.x > r.x);
    }

    #[test]
    fn calibrated_rig_follows_the_contract() {
        let rig = StereoRig {
            half_baseline: 0.1,
            verge: 0.15,
            intrinsics: Intrinsics::centred(450.0),
        };
        let cal = rig.calibrated(&CameraError {
            baseline_scale: 0.7,
            verge_offset_rad: 0.05,
            focal_scale: 1.1,
        });
        assert!((cal.half_baseline - 0.07).abs() < 1e-15);
        assert!((cal.verge - 0.2).abs() < 1e-15);
        assert!((cal.intrinsics.fx - 495.0).abs() < 1e-12);
        assert_eq!(cal.intrinsics.fx, cal.intrinsics.fy);
    }
}
