//! The robot as a URDF, for RViz and Foxglove: the head's pan and tilt with
//! the two cameras, the Puma 560 from its DH table, the gripper with its
//! LEDs. Its joints are those of `joint_states`, so a bag or a live task
//! moves it. Its links are `/tf`'s frames under `model/` (`model/E`), hung
//! from `/tf`'s W: the robot drawn where it believes itself (its encoders
//! through its nominal kinematics, its hand-eye prior), beside the true
//! frames, never in their place.

use std::fmt::Write;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::puma::JOINT_NAMES;
use crate::{Gripper, RobotModel};

/// The head's joints: pan about W's y, tilt about −x (`Gaze::w_h_c`).
pub use vservo_schemas::ros2::robot::HEAD_JOINTS;

fn origin(h: &Isometry3<f64>) -> String {
    let t = h.translation.vector;
    let (r, p, y) = h.rotation.euler_angles();
    format!(
        "<origin xyz=\"{:.9} {:.9} {:.9}\" rpy=\"{:.12} {:.12} {:.12}\"/>",
        t.x, t.y, t.z, r, p, y
    )
}

fn at(x: f64, y: f64, z: f64) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// A cylinder of `length` along z from `from`, turned by `rotation`.
fn rod(out: &mut String, from: &Isometry3<f64>, length: f64, material: &str) {
    if length.abs() < 1e-6 {
        return;
    }
    let centre = from * at(0.0, 0.0, length / 2.0);
    let _ = writeln!(
        out,
        "    <visual>{}<geometry><cylinder radius=\"0.03\" length=\"{:.6}\"/></geometry>\
         <material name=\"{material}\"/></visual>",
        origin(&centre),
        length.abs()
    );
}

/// The links' prefix; W, the root, is `/tf`'s own.
pub const PREFIX: &str = "model/";

fn frame(name: &str) -> String {
    if name == "W" {
        name.to_string()
    } else {
        format!("{PREFIX}{name}")
    }
}

fn link(out: &mut String, name: &str, visuals: &str) {
    let _ = writeln!(out, "  <link name=\"{}\">\n{visuals}  </link>", frame(name));
}

fn joint(
    out: &mut String,
    name: &str,
    kind: &str,
    parent: &str,
    child: &str,
    o: &Isometry3<f64>,
    axis: Option<(&str, [f64; 2])>,
) {
    let _ = writeln!(out, "  <joint name=\"{name}\" type=\"{kind}\">");
    let _ = writeln!(
        out,
        "    <parent link=\"{}\"/>\n    <child link=\"{}\"/>\n    {}",
        frame(parent),
        frame(child),
        origin(o)
    );
    if let Some((axis, [lo, hi])) = axis {
        let _ = writeln!(
            out,
            "    <axis xyz=\"{axis}\"/>\n    <limit lower=\"{lo:.9}\" upper=\"{hi:.9}\" effort=\"100\" velocity=\"3\"/>"
        );
    }
    let _ = writeln!(out, "  </joint>");
}

/// The URDF of `model`, the robot as it believes itself (the base where its
/// hand-eye prior puts it).
pub fn urdf(model: &RobotModel) -> String {
    let mut out = String::from("<?xml version=\"1.0\"?>\n<robot name=\"vservo\">\n");
    out.push_str(
        "  <material name=\"arm\"><color rgba=\"0.75 0.75 0.78 1\"/></material>\n  \
         <material name=\"head\"><color rgba=\"0.2 0.2 0.25 1\"/></material>\n  \
         <material name=\"led\"><color rgba=\"1 0.1 0.1 1\"/></material>\n",
    );
    link(&mut out, "W", "");
    // The head: pan, then tilt, then the cameras on C.
    let half_pi = std::f64::consts::FRAC_PI_2;
    let id = Isometry3::identity();
    link(&mut out, "head_pan_link", "");
    joint(
        &mut out,
        HEAD_JOINTS[0],
        "revolute",
        "W",
        "head_pan_link",
        &id,
        Some(("0 1 0", [-half_pi, half_pi])),
    );
    link(&mut out, "C", "");
    joint(
        &mut out,
        HEAD_JOINTS[1],
        "revolute",
        "head_pan_link",
        "C",
        &id,
        Some(("-1 0 0", [-half_pi, half_pi])),
    );
    for (camera, name) in model.rig.cameras().iter().zip(["L", "R"]) {
        let body = format!(
            "    <visual>{}<geometry><box size=\"0.04 0.04 0.06\"/></geometry><material name=\"head\"/></visual>\n",
            origin(&at(0.0, 0.0, -0.03))
        );
        link(&mut out, name, &body);
        joint(
            &mut out,
            &format!("C_to_{name}"),
            "fixed",
            "C",
            name,
            &camera.c_h_cam,
            None,
        );
    }
    // The arm: joint i turns about z after the fixed part of link i − 1
    // (Tz(d) Tx(a) Rx(α)) and its offset, so that its angle is the encoder's.
    link(&mut out, "B", "");
    joint(
        &mut out,
        "mount",
        "fixed",
        "W",
        "B",
        &model.b_h_w_prior.inverse(),
        None,
    );
    let mut parent = "B".to_string();
    let mut before = Isometry3::identity();
    for (i, l) in model.arm.links.iter().enumerate() {
        let name = format!("link{}", i + 1);
        let mut visuals = String::new();
        rod(&mut visuals, &Isometry3::identity(), l.d, "arm");
        let along_x =
            at(0.0, 0.0, l.d) * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), half_pi);
        rod(&mut visuals, &along_x, l.a, "arm");
        link(&mut out, &name, &visuals);
        let o = before * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), l.offset);
        joint(
            &mut out,
            JOINT_NAMES[i],
            "revolute",
            &parent,
            &name,
            &o,
            Some(("0 0 1", l.qlim)),
        );
        before = at(l.a, 0.0, l.d) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), l.alpha);
        parent = name;
    }
    // The gripper on the flange E: its body, and an LED at each ᴱG_i.
    let mut visuals = String::new();
    for b in Gripper::default().body() {
        let h = b.half_extents * 2.0;
        let _ = writeln!(
            visuals,
            "    <visual>{}<geometry><box size=\"{:.4} {:.4} {:.4}\"/></geometry><material name=\"arm\"/></visual>",
            origin(&b.e_h_box),
            h.x,
            h.y,
            h.z
        );
    }
    for g in &model.e_g {
        let _ = writeln!(
            visuals,
            "    <visual>{}<geometry><sphere radius=\"0.004\"/></geometry><material name=\"led\"/></visual>",
            origin(&at(g.x, g.y, g.z))
        );
    }
    link(&mut out, "E", &visuals);
    joint(&mut out, "flange", "fixed", &parent, "E", &before, None);
    link(&mut out, "G", "");
    joint(&mut out, "grasp", "fixed", "E", "G", &model.e_h_g, None);
    out.push_str("</robot>\n");
    out
}
