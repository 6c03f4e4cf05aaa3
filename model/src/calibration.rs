//! The calibration document read into the types the services compute with,
//! and the document a scenario's robot believes.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use vservo_geometry::from_rotation_vector;
use vservo_schemas::calibration::{ArmCalibration, CameraInfo, DhRow, LedModel, StereoCalibration};
use vservo_schemas::check::{Check, Invalid};
use vservo_schemas::messages::{Pose, TaskSpec};
use vservo_schemas::{Calibration, Scenario};

use crate::gripper::{Gripper, LED_COUNT};
use crate::head::{Intrinsics, StereoRig};
use crate::puma::{DhLink, Puma560};

/// The Puma base B in the head base W, as the torso is built: the right
/// shoulder, 0.25 m to the right of and 0.25 m below the head, facing forward
/// (B: x forward, y left, z up; the shoulder is d1 = 0.672 m above B's origin).
pub fn mount_w_h_b() -> Isometry3<f64> {
    let r = Matrix3::from_columns(&[Vector3::z(), -Vector3::x(), -Vector3::y()]);
    Isometry3::from_parts(
        Translation3::new(0.25, 0.25 + 0.67183, 0.0),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )
}

/// A calibration document as the geometry the services compute with.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotModel {
    pub rig: StereoRig,
    pub arm: Puma560,
    /// ᴱG_i.
    pub e_g: [Point3<f64>; LED_COUNT],
    pub e_h_g: Isometry3<f64>,
    /// ᴮH_W known before the gripper is seen.
    pub b_h_w_prior: Isometry3<f64>,
}

impl RobotModel {
    /// Reads a document, after its checks.
    pub fn from_calibration(c: &Calibration) -> Result<Self, Invalid> {
        c.check()?;
        let cams = &c.cameras;
        let k = &cams.left.k;
        let pose = |field: &str, p: &Pose| {
            p.exact_isometry().ok_or_else(|| Invalid {
                field: field.into(),
                message: "must be a finite pose".into(),
            })
        };
        Ok(Self {
            rig: StereoRig {
                half_baseline: cams.half_baseline_m,
                verge: cams.verge_rad,
                intrinsics: Intrinsics {
                    fx: k[0],
                    fy: k[4],
                    cx: k[2],
                    cy: k[5],
                    width: cams.left.width,
                    height: cams.left.height,
                },
            },
            arm: Puma560 {
                links: c.arm.dh.map(|r| DhLink {
                    d: r.d_m,
                    a: r.a_m,
                    alpha: r.alpha_rad,
                    offset: r.offset_rad,
                    qlim: r.qlim_rad,
                }),
            },
            e_g: c.gripper.e_g_m.map(Point3::from),
            e_h_g: pose("gripper.e_h_g", &c.gripper.e_h_g)?,
            b_h_w_prior: pose("b_h_w_prior", &c.b_h_w_prior)?,
        })
    }

    /// What the robot of `scenario` believes: its head under the scenario's
    /// `camera_error`, the nominal arm, the gripper as built, and the hand-eye
    /// transform known from earlier trials, the true one times
    /// `hand_eye_error`.
    pub fn believed(scenario: &Scenario) -> Self {
        let he = &scenario.hand_eye_error;
        let gripper = Gripper::default();
        Self {
            rig: StereoRig::from_setup(&scenario.head).calibrated(&scenario.camera_error),
            arm: Puma560::nominal(),
            e_g: gripper.e_g(),
            e_h_g: gripper.e_h_g(),
            b_h_w_prior: mount_w_h_b().inverse()
                * from_rotation_vector(he.translation_m.into(), he.rotation_rad.into()),
        }
    }

    /// The model a task's services use: its calibration, or the one its
    /// scenario's robot believes.
    pub fn of_task(spec: &TaskSpec) -> Result<Self, Invalid> {
        match &spec.calibration {
            Some(c) => Self::from_calibration(c).map_err(|e| e.within("calibration")),
            None => Ok(Self::believed(&spec.scenario)),
        }
    }

    /// The document of this model.
    pub fn calibration(&self) -> Calibration {
        let i = &self.rig.intrinsics;
        let k = [i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0];
        let info = CameraInfo {
            width: i.width,
            height: i.height,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k,
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ],
        };
        Calibration {
            cameras: StereoCalibration {
                half_baseline_m: self.rig.half_baseline,
                verge_rad: self.rig.verge,
                left: info.clone(),
                right: info,
            },
            arm: ArmCalibration {
                dh: self.arm.links.map(|l| DhRow {
                    d_m: l.d,
                    a_m: l.a,
                    alpha_rad: l.alpha,
                    offset_rad: l.offset,
                    qlim_rad: l.qlim,
                }),
            },
            gripper: LedModel {
                e_g_m: self.e_g.map(|p| p.coords.into()),
                e_h_g: Pose::from(&self.e_h_g),
            },
            b_h_w_prior: Pose::from(&self.b_h_w_prior),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vservo_schemas::Preset;

    #[test]
    fn a_document_reads_back_bit_for_bit() {
        for preset in [Preset::Table1, Preset::Occlusion] {
            let mut scenario = preset.scenario();
            scenario.hand_eye_error.rotation_rad = [0.03, -0.02, 0.05];
            scenario.camera_error.focal_scale = 1.02;
            let model = RobotModel::believed(&scenario);
            let doc = model.calibration();
            let json = serde_json::to_string(&doc).unwrap();
            let back: Calibration = serde_json::from_str(&json).unwrap();
            assert_eq!(RobotModel::from_calibration(&back).unwrap(), model);
        }
    }

    #[test]
    fn a_bad_document_names_its_field() {
        let mut doc = RobotModel::believed(&Preset::Table1.scenario()).calibration();
        doc.cameras.right.k[0] *= 1.01;
        doc.cameras.right.p[0] = doc.cameras.right.k[0];
        let e = RobotModel::from_calibration(&doc).unwrap_err();
        assert_eq!(e.field, "cameras.right.k", "{e}");
        let mut doc = RobotModel::believed(&Preset::Table1.scenario()).calibration();
        doc.cameras.left.d[0] = 0.1;
        assert_eq!(
            RobotModel::from_calibration(&doc).unwrap_err().field,
            "cameras.left.d"
        );
        let mut doc = RobotModel::believed(&Preset::Table1.scenario()).calibration();
        doc.arm.dh[2].a_m = f64::NAN;
        assert_eq!(
            RobotModel::from_calibration(&doc).unwrap_err().field,
            "arm.dh[2].a_m"
        );
        let mut doc = RobotModel::believed(&Preset::Table1.scenario()).calibration();
        doc.b_h_w_prior.orientation.w *= 1.5;
        assert_eq!(
            RobotModel::from_calibration(&doc).unwrap_err().field,
            "b_h_w_prior.orientation"
        );
    }
}
