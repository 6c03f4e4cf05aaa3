//! The URDF read back with an XML parser and walked joint by joint as URDF
//! defines it (child = parent · origin · rotation about the axis): every
//! frame lands where the model's own kinematics put it.

use std::collections::HashMap;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use vservo_model::urdf::{HEAD_JOINTS, PREFIX, urdf};
use vservo_model::{Gaze, JOINT_NAMES, RobotModel};
use vservo_schemas::Preset;

struct Joint {
    parent: String,
    origin: Isometry3<f64>,
    axis: Option<Unit<Vector3<f64>>>,
}

fn numbers(s: &str) -> Vec<f64> {
    s.split_whitespace().map(|v| v.parse().unwrap()).collect()
}

fn joints(xml: &str) -> HashMap<String, (String, Joint)> {
    let doc = roxmltree::Document::parse(xml).expect("well-formed XML");
    let robot = doc.root_element();
    assert_eq!(robot.tag_name().name(), "robot");
    let mut by_child = HashMap::new();
    for j in robot.children().filter(|n| n.has_tag_name("joint")) {
        let child = |tag: &str| j.children().find(|n| n.has_tag_name(tag));
        let o = child("origin").unwrap();
        let xyz = numbers(o.attribute("xyz").unwrap());
        let rpy = numbers(o.attribute("rpy").unwrap());
        let origin = Isometry3::from_parts(
            Translation3::new(xyz[0], xyz[1], xyz[2]),
            UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
        );
        let axis = (j.attribute("type") == Some("revolute")).then(|| {
            let a = numbers(child("axis").unwrap().attribute("xyz").unwrap());
            Unit::new_normalize(Vector3::new(a[0], a[1], a[2]))
        });
        let name = j.attribute("name").unwrap().to_string();
        let parent = child("parent")
            .unwrap()
            .attribute("link")
            .unwrap()
            .to_string();
        let c = child("child")
            .unwrap()
            .attribute("link")
            .unwrap()
            .to_string();
        by_child.insert(
            c,
            (
                name,
                Joint {
                    parent,
                    origin,
                    axis,
                },
            ),
        );
    }
    by_child
}

/// A link's pose in the root W, for joint values by name.
fn pose(
    tree: &HashMap<String, (String, Joint)>,
    link: &str,
    q: &HashMap<&str, f64>,
) -> Isometry3<f64> {
    match tree.get(link) {
        None => {
            assert_eq!(link, "W", "only W is a root");
            Isometry3::identity()
        }
        Some((name, j)) => {
            let turn = j.axis.map_or(UnitQuaternion::identity(), |a| {
                UnitQuaternion::from_axis_angle(&a, q[name.as_str()])
            });
            pose(tree, &j.parent, q) * j.origin * turn
        }
    }
}

#[test]
fn every_frame_of_the_urdf_is_where_the_model_puts_it() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for preset in [Preset::Table1, Preset::Occlusion] {
        let mut model = RobotModel::believed(&preset.scenario());
        // Joint offsets, as a calibration may carry.
        for l in &mut model.arm.links {
            l.offset = rng.random_range(-0.2..0.2);
        }
        let tree = joints(&urdf(&model));
        for _ in 0..50 {
            let q: [f64; 6] = std::array::from_fn(|i| {
                let [lo, hi] = model.arm.links[i].qlim;
                rng.random_range(lo..hi)
            });
            let gaze = Gaze {
                pan: rng.random_range(-1.0..1.0),
                tilt: rng.random_range(-1.0..1.0),
            };
            let mut values: HashMap<&str, f64> = JOINT_NAMES.iter().copied().zip(q).collect();
            values.insert(HEAD_JOINTS[0], gaze.pan);
            values.insert(HEAD_JOINTS[1], gaze.tilt);
            let w_h_e = model.b_h_w_prior.inverse() * model.arm.fk(&q);
            let w_h_c = gaze.w_h_c();
            let cameras = model.rig.cameras();
            for (link, want) in [
                ("B", model.b_h_w_prior.inverse()),
                ("E", w_h_e),
                ("G", w_h_e * model.e_h_g),
                ("C", w_h_c),
                ("L", w_h_c * cameras[0].c_h_cam),
                ("R", w_h_c * cameras[1].c_h_cam),
            ] {
                let got = pose(&tree, &format!("{PREFIX}{link}"), &values);
                let d = got.inverse() * want;
                assert!(
                    d.translation.vector.norm() < 1e-8 && d.rotation.angle() < 1e-9,
                    "{link} at q {q:?}, gaze {gaze:?}: off by {d}"
                );
            }
        }
    }
}

#[test]
fn the_checked_in_urdf_is_current() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/urdf/vservo.urdf");
    let want = urdf(&RobotModel::believed(&Preset::Table1.scenario()));
    if std::env::var_os("VSERVO_UPDATE_URDF").is_some() {
        std::fs::create_dir_all(concat!(env!("CARGO_MANIFEST_DIR"), "/urdf")).unwrap();
        std::fs::write(path, &want).unwrap();
    }
    let have = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        have == want,
        "{path} is not what `vservo urdf` prints; run VSERVO_UPDATE_URDF=1 cargo test -p vservo-model --test urdf"
    );
}
