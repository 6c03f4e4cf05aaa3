//! A robot's ROS 2 interface, as a real one offers it: the stereo pair as
//! `sensor_msgs/Image`s and the joints as `sensor_msgs/JointState` out; a
//! tool twist, head positions and the gripper's LEDs in. The sim speaks it
//! (`vservo robot`); vservo's robot service drives any robot that does.
//!
//! | topic (under the namespace) | type | direction |
//! | --- | --- | --- |
//! | `camera/left/image_raw`, `camera/right/image_raw` | `sensor_msgs/Image` (rgb8) | out |
//! | `joint_states` | `sensor_msgs/JointState`: `joint1`..`joint6`, `head_pan`, `head_tilt` | out |
//! | `gripper/led_states` | `sensor_msgs/JointState`: `led_1`..`led_6`, 1 lit, 0 dark | out |
//! | `arm/cmd_twist` | `geometry_msgs/TwistStamped`: ᴱṙ, stamped with the frame it answers | in |
//! | `head/command` | `sensor_msgs/JointState`: `head_pan`, `head_tilt` positions | in |
//! | `gripper/led_command` | `sensor_msgs/JointState`: `led_1`..`led_6` | in |
//! | `sim/ground_truth` | `std_msgs/String`: a `GroundTruth` as JSON (the sim alone) | out |
//!
//! Every message of one frame carries that frame's stamp.

use super::msg::{Header, JointState, Time, Twist, TwistStamped, Vector3};
use crate::check::Invalid;
use crate::messages;
use crate::scenario::CameraSide;

/// The LEDs, as the names of `led_states` and `led_command`.
pub const LED_NAMES: [&str; 6] = ["led_1", "led_2", "led_3", "led_4", "led_5", "led_6"];

/// The arm's joints and then the head's, as `joint_states` names them.
pub const ARM_JOINTS: [&str; 6] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"];
pub const HEAD_JOINTS: [&str; 2] = ["head_pan", "head_tilt"];

/// The topics of the robot under one namespace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotTopics {
    namespace: String,
}

impl RobotTopics {
    /// `namespace` as ROS 2 allows it: `/` and names of letters, digits and
    /// `_`, none starting with a digit (`/robot`, `/lab/puma`).
    pub fn new(namespace: &str) -> Result<RobotTopics, String> {
        let trimmed = namespace.trim_end_matches('/');
        let ok = trimmed.starts_with('/')
            && trimmed.len() <= 200
            && trimmed[1..].split('/').all(|n| {
                !n.is_empty()
                    && !n.starts_with(|c: char| c.is_ascii_digit())
                    && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            });
        if !ok {
            return Err(format!(
                "the robot namespace `{namespace}` is not a ROS 2 namespace: give `/` and names \
                 of letters, digits and `_`, e.g. /robot"
            ));
        }
        Ok(RobotTopics {
            namespace: trimmed.to_string(),
        })
    }

    fn topic(&self, rest: &str) -> String {
        format!("{}/{rest}", self.namespace)
    }

    pub fn namespace(&self) -> &str {
        &self.namespace
    }
    pub fn image(&self, side: CameraSide) -> String {
        self.topic(&format!("camera/{}/image_raw", side.name()))
    }
    pub fn joint_states(&self) -> String {
        self.topic("joint_states")
    }
    pub fn led_states(&self) -> String {
        self.topic("gripper/led_states")
    }
    pub fn cmd_twist(&self) -> String {
        self.topic("arm/cmd_twist")
    }
    pub fn head_command(&self) -> String {
        self.topic("head/command")
    }
    pub fn led_command(&self) -> String {
        self.topic("gripper/led_command")
    }
    pub fn ground_truth(&self) -> String {
        self.topic("sim/ground_truth")
    }
}

/// The LEDs as a `JointState` at `stamp`: 1 lit, 0 dark.
pub fn leds(stamp: Time, lit: &[bool; 6]) -> JointState {
    JointState {
        header: Header {
            stamp,
            frame_id: String::new(),
        },
        name: LED_NAMES.iter().map(|n| n.to_string()).collect(),
        position: lit.iter().map(|&l| f64::from(u8::from(l))).collect(),
        velocity: Vec::new(),
        effort: Vec::new(),
    }
}

/// Which LEDs a `leds` message lights; None unless it names all six.
pub fn lit_of(m: &JointState) -> Option<[bool; 6]> {
    positions_of(m, &LED_NAMES).map(|p| p.map(|v| v > 0.5))
}

/// The positions of `names` in `m`, in that order, by name: None when one
/// is missing or not finite.
pub fn positions_of<const N: usize>(m: &JointState, names: &[&str; N]) -> Option<[f64; N]> {
    if m.position.len() != m.name.len() {
        return None;
    }
    let mut out = [0.0; N];
    for (o, name) in out.iter_mut().zip(names) {
        let i = m.name.iter().position(|n| n == name)?;
        *o = m.position[i];
        if !o.is_finite() {
            return None;
        }
    }
    Some(out)
}

/// The tool screw ᴱṙ as `arm/cmd_twist` carries it, stamped with the frame
/// it answers, in E.
pub fn twist_stamped(stamp: Time, screw: &messages::Twist) -> TwistStamped {
    let v = |a: [f64; 3]| Vector3 {
        x: a[0],
        y: a[1],
        z: a[2],
    };
    TwistStamped {
        header: Header {
            stamp,
            frame_id: "E".into(),
        },
        twist: Twist {
            linear: v(screw.v),
            angular: v(screw.omega),
        },
    }
}

/// The screw of a `cmd_twist`, after the checks a screw has: finite, and
/// within vservo's bounds.
pub fn screw_of(m: &TwistStamped) -> Result<messages::Twist, Invalid> {
    let a = |v: &Vector3| [v.x, v.y, v.z];
    let screw = messages::Twist {
        omega: a(&m.twist.angular),
        v: a(&m.twist.linear),
    };
    crate::check::twist("twist", &screw)?;
    Ok(screw)
}

/// A stamp as seconds.
pub fn seconds(t: Time) -> f64 {
    f64::from(t.sec) + f64::from(t.nanosec) * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn namespaces_are_checked_and_topics_lie_under_them() {
        let t = RobotTopics::new("/lab/puma/").unwrap();
        assert_eq!(
            t.image(CameraSide::Right),
            "/lab/puma/camera/right/image_raw"
        );
        assert_eq!(t.cmd_twist(), "/lab/puma/arm/cmd_twist");
        for bad in ["", "/", "robot", "/9x", "/a b", "/a//b", "/é"] {
            let e = RobotTopics::new(bad).unwrap_err();
            assert!(e.contains("not a ROS 2 namespace"), "{bad}: {e}");
        }
    }

    #[test]
    fn joints_are_read_by_name_and_a_missing_or_bad_one_refuses_the_message() {
        let lit = [true, false, true, true, false, true];
        let m = leds(Time { sec: 1, nanosec: 5 }, &lit);
        assert_eq!(lit_of(&m), Some(lit));
        let mut shuffled = m.clone();
        shuffled.name.reverse();
        shuffled.position.reverse();
        assert_eq!(lit_of(&shuffled), Some(lit));
        let mut short = m.clone();
        short.position.pop();
        assert_eq!(lit_of(&short), None);
        let mut nan = m;
        nan.position[2] = f64::NAN;
        assert_eq!(lit_of(&nan), None);
        assert_eq!(
            seconds(Time {
                sec: 2,
                nanosec: 500_000_000
            }),
            2.5
        );
        let screw = messages::Twist {
            omega: [0.1, 0.2, 0.3],
            v: [-0.01, 0.0, 0.02],
        };
        let mut m = twist_stamped(Time::default(), &screw);
        assert_eq!(screw_of(&m).unwrap(), screw);
        m.twist.angular.y = f64::INFINITY;
        assert!(
            screw_of(&m)
                .unwrap_err()
                .to_string()
                .contains("twist.omega[1]")
        );
    }
}
