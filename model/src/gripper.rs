//! The gripper and its six LEDs (the paper's Fig. 3), and the grasp frame G.
//!
//! In E (the flange): z points out of the flange along the fingers, x out of the
//! back of the hand, where the LEDs face; y from the forefinger towards the
//! thumb. G1 sits on a post above the wrist, G2 on the back of the palm, G3/G4 on the
//! forefinger (tip, middle), G5/G6 on the thumb (tip, middle). The forefinger
//! turns about x through P3 by θ3, the thumb about −x through P5 by θ5: positive
//! angles open the hand.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

pub const LED_COUNT: usize = 6;

/// Pivot of the forefinger, P3, in E (m).
pub const P3: [f64; 3] = [0.01, -0.035, 0.10];
/// Pivot of the thumb, P5, in E (m).
pub const P5: [f64; 3] = [0.01, 0.035, 0.10];
/// Radius of an LED's lens (m): sets the blob size in the image.
pub const LED_RADIUS_M: f64 = 0.003;
/// An LED is seen while the angle between its axis and the line of sight is below this.
pub const LED_HALF_ANGLE_RAD: f64 = 80.0 * std::f64::consts::PI / 180.0;

/// LED axes lean back towards the wrist by this angle, so that a head looking
/// down over the wrist at the back of the hand sees them well.
const LED_LEAN_RAD: f64 = 35.0 * std::f64::consts::PI / 180.0;

/// Fingertip and finger-middle LEDs, relative to their pivot at θ = 0.
const TIP: Vector3<f64> = Vector3::new(0.0, 0.0, 0.06);
const MIDDLE: Vector3<f64> = Vector3::new(0.0, 0.0, 0.025);

/// A box of the gripper's body, which hides the LEDs behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyBox {
    /// Pose of the box centre in E.
    pub e_h_box: Isometry3<f64>,
    pub half_extents: Vector3<f64>,
}

impl BodyBox {
    /// Whether the segment from `a` to `b` (both in E) passes through the box.
    pub fn blocks(&self, a: &Point3<f64>, b: &Point3<f64>) -> bool {
        let inv = self.e_h_box.inverse();
        let (a, b) = (inv * a, inv * b);
        let d = b - a;
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for k in 0..3 {
            let h = self.half_extents[k];
            if d[k].abs() < 1e-15 {
                if a[k].abs() > h {
                    return false;
                }
            } else {
                let (mut lo, mut hi) = ((-h - a[k]) / d[k], (h - a[k]) / d[k]);
                if lo > hi {
                    std::mem::swap(&mut lo, &mut hi);
                }
                t0 = t0.max(lo);
                t1 = t1.min(hi);
                if t0 > t1 {
                    return false;
                }
            }
        }
        true
    }
}

/// The articulated LED model ᴱG_i and which LEDs are lit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Forefinger opening θ3 (rad).
    pub theta3: f64,
    /// Thumb opening θ5 (rad).
    pub theta5: f64,
    /// LEDs can be switched one by one (autonomous initialisation).
    pub lit: [bool; LED_COUNT],
}

impl Default for Gripper {
    fn default() -> Self {
        Self {
            theta3: 0.0,
            theta5: 0.0,
            lit: [true; LED_COUNT],
        }
    }
}

impl Gripper {
    fn forefinger(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.theta3)
    }

    fn thumb(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -self.theta5)
    }

    /// ᴱG_i, i = 1..6 (index 0..5), recalculated from θ3 and θ5.
    pub fn e_g(&self) -> [Point3<f64>; LED_COUNT] {
        let (p3, p5) = (Point3::from(P3), Point3::from(P5));
        let (f, t) = (self.forefinger(), self.thumb());
        [
            Point3::new(0.03, 0.0, 0.02),
            Point3::new(0.02, 0.025, 0.06),
            p3 + f * TIP,
            p3 + f * MIDDLE,
            p5 + t * TIP,
            p5 + t * MIDDLE,
        ]
    }

    /// The axis each LED shines along, in E.
    pub fn e_normals(&self) -> [Vector3<f64>; LED_COUNT] {
        let x = Vector3::new(LED_LEAN_RAD.cos(), 0.0, -LED_LEAN_RAD.sin());
        [
            x,
            x,
            self.forefinger() * x,
            self.forefinger() * x,
            self.thumb() * x,
            self.thumb() * x,
        ]
    }

    /// ᴱH_G: origin at the midpoint of G3 and G5, y towards G5, z the flange
    /// axis made orthogonal to y, x = y × z.
    pub fn e_h_g(&self) -> Isometry3<f64> {
        let g = self.e_g();
        grasp_frame(&g[2], &g[4], &Vector3::z())
    }

    /// The body: wrist block, palm, and one box along each finger.
    pub fn body(&self) -> [BodyBox; 4] {
        let boxed = |centre: Vector3<f64>, rot: UnitQuaternion<f64>, half: Vector3<f64>| BodyBox {
            e_h_box: Isometry3::from_parts(Translation3::from(centre), rot),
            half_extents: half,
        };
        let finger = |pivot: [f64; 3], rot: UnitQuaternion<f64>| {
            let p = Vector3::from(pivot) - Vector3::new(0.012, 0.0, 0.0);
            boxed(
                p + rot * Vector3::new(0.0, 0.0, 0.034),
                rot,
                Vector3::new(0.009, 0.008, 0.034),
            )
        };
        [
            boxed(
                Vector3::new(-0.005, 0.0, 0.02),
                UnitQuaternion::identity(),
                Vector3::new(0.017, 0.015, 0.015),
            ),
            boxed(
                Vector3::new(-0.006, 0.0, 0.055),
                UnitQuaternion::identity(),
                Vector3::new(0.014, 0.045, 0.045),
            ),
            finger(P3, self.forefinger()),
            finger(P5, self.thumb()),
        ]
    }

    /// Which LEDs a camera centred at `e_cam` (in E) sees: lit, facing it within
    /// the LED's half angle, and not hidden by the gripper's body.
    pub fn visible_from(&self, e_cam: &Point3<f64>) -> [bool; LED_COUNT] {
        let (g, n, body) = (self.e_g(), self.e_normals(), self.body());
        std::array::from_fn(|i| {
            let to_cam = e_cam - g[i];
            let facing = n[i].dot(&to_cam) > to_cam.norm() * LED_HALF_ANGLE_RAD.cos();
            // Start just off the lens so the LED's own mount does not hide it.
            let start = g[i] + n[i] * 1e-3;
            self.lit[i] && facing && !body.iter().any(|b| b.blocks(&start, e_cam))
        })
    }
}

/// Grasp frame from the two fingertip points and an approach direction, all in
/// one frame: origin at their midpoint, y from `g3` to `g5`, z the approach
/// made orthogonal to y, x = y × z.
pub fn grasp_frame(g3: &Point3<f64>, g5: &Point3<f64>, approach: &Vector3<f64>) -> Isometry3<f64> {
    let y = (g5 - g3).normalize();
    let z = (approach - y * y.dot(approach)).normalize();
    frame_from_axes(nalgebra::center(g3, g5), y.cross(&z), y, z)
}

/// A pose from an origin and three orthonormal axes (columns of its rotation).
pub fn frame_from_axes(
    origin: Point3<f64>,
    x: Vector3<f64>,
    y: Vector3<f64>,
    z: Vector3<f64>,
) -> Isometry3<f64> {
    let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(
        Translation3::from(origin.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grasp_frame_sits_between_the_fingertips() {
        let gripper = Gripper::default();
        let g = gripper.e_g();
        let e_h_g = gripper.e_h_g();
        let mid = nalgebra::center(&g[2], &g[4]);
        assert!((e_h_g.translation.vector - mid.coords).norm() < 1e-15);
        let y = e_h_g.rotation * Vector3::y();
        assert!((y - (g[4] - g[2]).normalize()).norm() < 1e-12);
    }

    #[test]
    fn fingers_rotate_about_their_pivots() {
        let open = Gripper {
            theta3: 0.2,
            theta5: 0.3,
            ..Default::default()
        };
        let g = open.e_g();
        let (p3, p5) = (Point3::from(P3), Point3::from(P5));
        assert!(((g[2] - p3).norm() - TIP.norm()).abs() < 1e-15);
        assert!(((g[4] - p5).norm() - TIP.norm()).abs() < 1e-15);
        // Opening moves the forefinger towards −y and the thumb towards +y.
        assert!(g[2].y < P3[1] && g[4].y > P5[1]);
        // Palm LEDs do not move.
        assert_eq!(g[0], Gripper::default().e_g()[0]);
    }

    #[test]
    fn leds_face_the_back_of_the_hand() {
        let gripper = Gripper::default();
        assert_eq!(
            gripper.visible_from(&Point3::new(0.5, 0.0, 0.08)),
            [true; 6]
        );
        // From the palm side every LED is hidden.
        assert_eq!(
            gripper.visible_from(&Point3::new(-0.5, 0.0, 0.08)),
            [false; 6]
        );
        // Switched off is not visible.
        let mut dark = gripper;
        dark.lit[3] = false;
        assert!(!dark.visible_from(&Point3::new(0.5, 0.0, 0.08))[3]);
    }

    #[test]
    fn the_palm_hides_a_fingertip_seen_along_the_hand() {
        let gripper = Gripper::default();
        let g3 = gripper.e_g()[2];
        // Looking back along the fingers, 61 degrees off the LED's axis.
        let d = Vector3::new(-0.1, 0.0, -0.99);
        assert!(gripper.e_normals()[2].dot(&d.normalize()) > LED_HALF_ANGLE_RAD.cos());
        assert!(!gripper.visible_from(&(g3 + d * 5.0))[2]);
        // Raised above the palm, the same LED is seen.
        assert!(gripper.visible_from(&(g3 + Vector3::new(0.3, 0.0, -0.99) * 5.0))[2]);
    }

    #[test]
    fn box_blocks_only_segments_through_it() {
        let b = BodyBox {
            e_h_box: Isometry3::identity(),
            half_extents: Vector3::new(1.0, 1.0, 1.0),
        };
        assert!(b.blocks(&Point3::new(-2.0, 0.0, 0.0), &Point3::new(2.0, 0.0, 0.0)));
        assert!(!b.blocks(&Point3::new(-2.0, 1.5, 0.0), &Point3::new(2.0, 1.5, 0.0)));
        // Stops short of the box.
        assert!(!b.blocks(&Point3::new(-3.0, 0.0, 0.0), &Point3::new(-1.5, 0.0, 0.0)));
    }
}
