//! The Puma 560: standard Denavit-Hartenberg kinematics (the model of
//! roboticstoolbox-python, `rtb.models.DH.Puma560()`), and the Puma's own
//! Cartesian "tool-tip" velocity controller.

use nalgebra::{Isometry3, Matrix6, Translation3, UnitQuaternion, Vector3, Vector6};
use vservo_geometry::Screw;

/// The joints' names, base to wrist, in `joint_states` and the URDF.
pub use vservo_schemas::ros2::robot::ARM_JOINTS as JOINT_NAMES;

/// One standard DH link: A = Rz(q + offset) · Tz(d) · Tx(a) · Rx(alpha).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhLink {
    pub d: f64,
    pub a: f64,
    pub alpha: f64,
    pub offset: f64,
    /// Joint limits (rad).
    pub qlim: [f64; 2],
}

impl DhLink {
    fn transform(&self, q: f64) -> Isometry3<f64> {
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q + self.offset);
        let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), self.alpha);
        // Rz(θ) Tz(d) Tx(a) Rx(α) = (Rz·Rx, Rz·(a, 0, d)).
        Isometry3::from_parts(
            Translation3::from(rz * Vector3::new(self.a, 0.0, self.d)),
            rz * rx,
        )
    }
}

/// Joint configuration (rad).
pub type Joints = [f64; 6];

/// A Puma 560 model: the nominal one the robot's controller believes, or the
/// true arm the simulator moves.
#[derive(Debug, Clone, PartialEq)]
pub struct Puma560 {
    pub links: [DhLink; 6],
}

const HALF_PI: f64 = std::f64::consts::FRAC_PI_2;

impl Puma560 {
    /// roboticstoolbox-python's Puma 560 (metres, radians).
    pub fn nominal() -> Self {
        let deg = std::f64::consts::PI / 180.0;
        let link = |d, a, alpha, lo: f64, hi: f64| DhLink {
            d,
            a,
            alpha,
            offset: 0.0,
            qlim: [lo * deg, hi * deg],
        };
        Self {
            links: [
                link(0.67183, 0.0, HALF_PI, -160.0, 160.0),
                link(0.0, 0.4318, 0.0, -45.0, 225.0),
                link(0.15005, 0.0203, -HALF_PI, -225.0, 45.0),
                link(0.4318, 0.0, HALF_PI, -110.0, 170.0),
                link(0.0, 0.0, -HALF_PI, -100.0, 100.0),
                link(0.0, 0.0, 0.0, -266.0, 266.0),
            ],
        }
    }

    /// The true arm of a scenario whose nominal model's joint offsets exceed
    /// the true ones by `nominal_minus_true` (the scenario's `kinematic_error`).
    pub fn true_arm(nominal: &Puma560, nominal_minus_true: &Joints) -> Self {
        let mut arm = nominal.clone();
        for (link, e) in arm.links.iter_mut().zip(nominal_minus_true) {
            link.offset -= e;
        }
        arm
    }

    /// Forward kinematics ᴮH_E: base to flange.
    pub fn fk(&self, q: &Joints) -> Isometry3<f64> {
        self.links
            .iter()
            .zip(q)
            .fold(Isometry3::identity(), |t, (l, &qi)| t * l.transform(qi))
    }

    /// The geometric Jacobian of the flange in the base frame, rows
    /// (vx, vy, vz, wx, wy, wz), together with ᴮH_E (both need the same chain).
    pub fn jacobian(&self, q: &Joints) -> (Matrix6<f64>, Isometry3<f64>) {
        let mut frames = [Isometry3::identity(); 7];
        for i in 0..6 {
            frames[i + 1] = frames[i] * self.links[i].transform(q[i]);
        }
        let p_end = frames[6].translation.vector;
        let mut j = Matrix6::zeros();
        for i in 0..6 {
            let z = frames[i].rotation * Vector3::z();
            let p = frames[i].translation.vector;
            let v = z.cross(&(p_end - p));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        (j, frames[6])
    }

    /// Joint angles that put the flange at `b_h_e`, by damped Gauss-Newton from
    /// `seed`. Used to place the true arm at a scenario's start pose.
    pub fn inverse(
        &self,
        b_h_e: &Isometry3<f64>,
        seed: &Joints,
    ) -> Result<Joints, KinematicsError> {
        let mut q = *seed;
        for _ in 0..200 {
            let (j, now) = self.jacobian(&q);
            let err = pose_error(b_h_e, &now);
            if err.norm() < 1e-12 {
                // Revolute joints: take the turn nearest the middle of the
                // limits. Joint 6 spans 532°, and a wrist wound near one
                // limit could not turn the way the servo needs.
                for (qi, link) in q.iter_mut().zip(&self.links) {
                    let tau = std::f64::consts::TAU;
                    let mid = 0.5 * (link.qlim[0] + link.qlim[1]);
                    *qi -= tau * ((*qi - mid) / tau).round();
                }
                if let Some(i) =
                    (0..6).find(|&i| q[i] < self.links[i].qlim[0] || q[i] > self.links[i].qlim[1])
                {
                    return Err(KinematicsError::OutsideLimits {
                        joint: i + 1,
                        q: q[i],
                    });
                }
                return Ok(q);
            }
            let dq = dls_solve(&j, &err, 1e-4);
            for i in 0..6 {
                q[i] += dq[i];
            }
        }
        Err(KinematicsError::Unreachable)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum KinematicsError {
    #[error("the pose is out of the Puma's reach from this configuration")]
    Unreachable,
    #[error("reaching the pose needs joint {joint} at {q:.3} rad, beyond its limits")]
    OutsideLimits { joint: usize, q: f64 },
}

/// Pose error (linear first, rotation vector second) taking `now` to `goal`,
/// both in the same frame.
fn pose_error(goal: &Isometry3<f64>, now: &Isometry3<f64>) -> Vector6<f64> {
    let dp = goal.translation.vector - now.translation.vector;
    let dr = (goal.rotation * now.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// Damped least squares: Jᵀ (J Jᵀ + λ² I)⁻¹ x.
fn dls_solve(j: &Matrix6<f64>, x: &Vector6<f64>, lambda: f64) -> Vector6<f64> {
    let a = j * j.transpose() + Matrix6::identity() * (lambda * lambda);
    let y = a
        .cholesky()
        .map(|c| c.solve(x))
        .unwrap_or_else(Vector6::zeros);
    j.transpose() * y
}

/// What the Cartesian controller had to give up during one camera frame. It is
/// never silent: the sim publishes it with the kinematic pose.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct MotionReport {
    /// Smallest factor by which joint rates were scaled to respect the speed
    /// limits (1: no saturation).
    pub speed_scale: f64,
    /// Joints that hit a position limit during the frame.
    pub at_position_limit: [bool; 6],
    /// Largest damping factor λ used by the damped least squares (0: none).
    pub max_damping: f64,
    /// Smallest manipulability |det J| seen.
    pub min_manipulability: f64,
    /// Resolved-rate steps integrated.
    pub substeps: u32,
}

impl MotionReport {
    pub fn saturated(&self) -> bool {
        self.speed_scale < 1.0 || self.at_position_limit.iter().any(|&b| b)
    }
}

/// The Puma's Cartesian "tool-tip" velocity controller: resolved rates through
/// the *nominal* model at `rate_hz`, damped near singularities, with joint
/// speed and position limits.
#[derive(Debug, Clone)]
pub struct CartesianController {
    pub model: Puma560,
    pub rate_hz: f64,
    /// Joint speed limits (rad/s).
    pub max_joint_speed: Joints,
    /// Manipulability below which damping starts.
    pub manipulability_threshold: f64,
    /// Damping factor at zero manipulability.
    pub max_damping: f64,
}

impl CartesianController {
    pub fn new(model: Puma560) -> Self {
        Self {
            model,
            rate_hz: 500.0,
            // Conservative fractions of the Puma 560's rated joint speeds.
            max_joint_speed: [1.5, 1.5, 1.5, 3.0, 3.0, 3.0],
            manipulability_threshold: 0.004,
            max_damping: 0.04,
        }
    }

    /// Integrates the tool screw ᴱṙ (in E, at E's origin) for `dt` seconds,
    /// moving the joints `q` of the true arm. The rates are computed from the
    /// nominal model at the measured joints, as the real controller would:
    /// the encoder `reading` at the start, advanced by the motion since.
    pub fn integrate(
        &self,
        q: &mut Joints,
        reading: &Joints,
        e_screw: &Screw,
        dt: f64,
    ) -> MotionReport {
        let offset: [f64; 6] = std::array::from_fn(|i| reading[i] - q[i]);
        let steps = ((dt * self.rate_hz).ceil() as u32).max(1);
        let h = dt / steps as f64;
        let mut report = MotionReport {
            speed_scale: 1.0,
            min_manipulability: f64::INFINITY,
            substeps: steps,
            ..Default::default()
        };
        for _ in 0..steps {
            let measured: Joints = std::array::from_fn(|i| q[i] + offset[i]);
            let (j, b_h_e) = self.model.jacobian(&measured);
            let b_screw = e_screw.rotate(&b_h_e.rotation).linear_first();
            let w = j.determinant().abs();
            let lambda = if w < self.manipulability_threshold {
                self.max_damping * (1.0 - (w / self.manipulability_threshold).powi(2)).sqrt()
            } else {
                0.0
            };
            let mut qd = dls_solve(&j, &b_screw, lambda);
            let scale = (0..6)
                .map(|i| self.max_joint_speed[i] / qd[i].abs().max(1e-300))
                .fold(1.0f64, f64::min);
            qd *= scale;
            for i in 0..6 {
                let [lo, hi] = self.model.links[i].qlim;
                let next = q[i] + qd[i] * h;
                if next < lo || next > hi {
                    report.at_position_limit[i] = true;
                }
                q[i] = next.clamp(lo, hi);
            }
            report.speed_scale = report.speed_scale.min(scale);
            report.max_damping = report.max_damping.max(lambda);
            report.min_manipulability = report.min_manipulability.min(w);
        }
        report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // roboticstoolbox's `qn` as it prints it, not π.
    #[allow(clippy::approx_constant)]
    const QN: Joints = [0.0, 0.785, -3.14159, 0.0, 0.785, 0.0];

    #[test]
    fn jacobian_matches_finite_differences() {
        let arm = Puma560::nominal();
        let q = [0.3, 0.6, -2.5, 0.4, 0.7, -0.2];
        let (j, t0) = arm.jacobian(&q);
        let eps = 1e-7;
        for i in 0..6 {
            let mut qp = q;
            qp[i] += eps;
            let d = pose_error(&arm.fk(&qp), &t0) / eps;
            assert!(
                (d - j.column(i)).norm() < 1e-6,
                "column {i}: {d} vs {}",
                j.column(i)
            );
        }
    }

    #[test]
    fn inverse_leaves_the_wrist_room_to_turn_both_ways() {
        let arm = Puma560::nominal();
        for q6 in [-4.5, -3.5, 1.7, 3.0, 4.5] {
            let q = [0.2, 0.9, -2.6, 0.3, 0.6, q6];
            let back = arm.inverse(&arm.fk(&q), &q).unwrap();
            assert!(
                back[5].abs() <= std::f64::consts::PI + 1e-9,
                "{q6}: {}",
                back[5]
            );
            let turns = (back[5] - q6) / std::f64::consts::TAU;
            assert!(
                (turns - turns.round()).abs() < 1e-9,
                "the same pose: {turns}"
            );
        }
    }

    #[test]
    fn inverse_recovers_a_configuration() {
        let arm = Puma560::nominal();
        let q = [0.2, 0.9, -2.6, 0.3, 0.6, 0.1];
        let seed = [0.1, 0.8, -2.7, 0.2, 0.5, 0.0];
        let back = arm.inverse(&arm.fk(&q), &seed).unwrap();
        for i in 0..6 {
            assert!((back[i] - q[i]).abs() < 1e-9);
        }
    }

    #[test]
    fn true_arm_differs_by_the_offsets() {
        let nominal = Puma560::nominal();
        let err = [0.01, -0.02, 0.0, 0.0, 0.0, 0.0];
        let truth = Puma560::true_arm(&nominal, &err);
        let q = QN;
        let mut q_shift = q;
        q_shift[0] -= 0.01;
        q_shift[1] += 0.02;
        // The true arm at q is where the nominal model puts q - error.
        let a = truth.fk(&q);
        let b = nominal.fk(&q_shift);
        assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
        assert!((a.translation.vector - nominal.fk(&q).translation.vector).norm() > 1e-3);
    }

    #[test]
    fn tool_screw_moves_the_flange_as_commanded() {
        let arm = Puma560::nominal();
        let ctl = CartesianController::new(arm.clone());
        let mut q = [0.2, 0.9, -2.6, 0.3, 0.6, 0.1];
        let start = arm.fk(&q);
        // 10 mm/s along the tool's own z axis, for 0.4 s: 4 mm.
        let screw = Screw::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 0.01));
        let reading = q;
        let report = ctl.integrate(&mut q, &reading, &screw, 0.4);
        assert_eq!(report.substeps, 200);
        assert!(!report.saturated());
        let end = arm.fk(&q);
        let moved = start.inverse() * end;
        assert!((moved.translation.vector - Vector3::new(0.0, 0.0, 0.004)).norm() < 1e-6);
        assert!(moved.rotation.angle() < 1e-6);
    }

    #[test]
    fn speed_saturation_is_reported() {
        let arm = Puma560::nominal();
        let ctl = CartesianController::new(arm.clone());
        let mut q = [0.2, 0.9, -2.6, 0.3, 0.6, 0.1];
        let screw = Screw::new(Vector3::new(0.0, 0.0, 20.0), Vector3::zeros());
        let reading = q;
        let report = ctl.integrate(&mut q, &reading, &screw, 0.04);
        assert!(report.speed_scale < 1.0);
        assert!(report.saturated());
    }

    #[test]
    fn position_limits_hold_and_are_reported() {
        let arm = Puma560::nominal();
        let ctl = CartesianController::new(arm.clone());
        let mut q = [0.2, 0.9, -2.6, 0.3, 1.7, 0.1];
        let limit = arm.links[4].qlim[1];
        let mut hit = false;
        for _ in 0..10 {
            // The tool screw that turns joint 5 alone, towards its upper limit.
            let (j, b_h_e) = arm.jacobian(&q);
            let col = j.column(4);
            let b_screw = Screw::new(
                Vector3::new(col[3], col[4], col[5]),
                Vector3::new(col[0], col[1], col[2]),
            );
            let e_screw = b_screw.rotate(&b_h_e.rotation.inverse());
            let reading = q;
            let r = ctl.integrate(&mut q, &reading, &e_screw, 0.04);
            hit |= r.at_position_limit[4];
            for i in 0..6 {
                let [lo, hi] = arm.links[i].qlim;
                assert!(q[i] >= lo && q[i] <= hi);
            }
        }
        assert!(hit, "joint 5 never reached its limit: {q:?}");
        assert_eq!(q[4], limit);
    }
}
