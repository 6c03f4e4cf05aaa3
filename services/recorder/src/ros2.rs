//! vservo's messages as ROS 2 topics: the cameras (`sensor_msgs/Image` and
//! `CameraInfo`), `/tf` (`tf2_msgs/TFMessage`), the estimate
//! (`geometry_msgs/PoseWithCovarianceStamped`), the screw
//! (`geometry_msgs/TwistStamped`) and the arm's encoders and the head's gaze
//! (`sensor_msgs/JointState`, the joints of `vservo urdf`), and that URDF
//! (`robot_description`), in CDR with `ros2msg` schemas, over any sink: a ROS 2 bag (`bag`) or
//! rmw_zenoh's keys (`ros2_live`).

use std::collections::{BTreeMap, HashMap};

use anyhow::{Context, Result};
use vservo_schemas::CameraSide;
use vservo_schemas::codec;
use vservo_schemas::keys::task_of;
use vservo_schemas::messages::TaskSpec;
use vservo_schemas::ros2::{self, RosMessage, msg};

use crate::layout::{Decoded, Heads, frame_of, transforms};
use crate::{SchemaDef, Sink};

/// The joints' names in `joint_states`, as in the URDF (`vservo urdf`).
pub use vservo_model::JOINT_NAMES;
pub use vservo_model::urdf::HEAD_JOINTS;

/// Where a task's topics go.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Names {
    /// At the root (`/tf`, `/camera/left/image_raw`): a bag of one task.
    Root,
    /// Under `/vservo/<task>`: a live graph with tasks running at once.
    PerTask,
}

/// Each camera's image and camera_info topics, left then right.
const CAMERA_TOPICS: [(&str, &str); 2] = [
    ("camera/left/image_raw", "camera/left/camera_info"),
    ("camera/right/image_raw", "camera/right/camera_info"),
];

/// The URDF's topic.
const ROBOT_DESCRIPTION: &str = "robot_description";

/// rosbag2's `offered_qos_profiles` (version 9) of a latched topic.
const LATCHED_QOS: &str = "- history: keep_last\n  depth: 1\n  reliability: reliable\n  \
    durability: transient_local\n  deadline:\n    sec: 0\n    nsec: 0\n  lifespan:\n    \
    sec: 0\n    nsec: 0\n  liveliness: automatic\n  liveliness_lease_duration:\n    sec: 0\n    \
    nsec: 0\n  avoid_ros_namespace_conventions: false\n";

/// One channel: its id in the sink and next sequence number.
struct Channel {
    id: u32,
    sequence: u32,
}

/// vservo's samples as ROS 2 messages, written to a sink.
pub struct Ros2Layout<S: Sink> {
    pub sink: S,
    names: Names,
    /// By topic.
    channels: HashMap<String, Channel>,
    /// Each task's true cameras (from its spec), for `camera_info` and `/tf`.
    heads: Heads,
    scratch: Vec<u8>,
    pub messages: u64,
    /// Live, a task's topics close this long after its result: a sample
    /// published before the result may reach the bridge after it (its last
    /// screw among them).
    pub grace: std::time::Duration,
    ending: Vec<(String, std::time::Instant)>,
}

impl<S: Sink> Ros2Layout<S> {
    pub fn new(sink: S, names: Names) -> Self {
        Ros2Layout {
            sink,
            names,
            channels: HashMap::new(),
            heads: Heads::default(),
            scratch: Vec::new(),
            messages: 0,
            grace: std::time::Duration::from_secs(2),
            ending: Vec::new(),
        }
    }

    fn topic(&self, task: &str, name: &str) -> String {
        match self.names {
            Names::Root => format!("/{name}"),
            Names::PerTask => format!("/vservo/{}/{name}", ros2::rmw::name_token(task)),
        }
    }

    fn put<T: RosMessage>(&mut self, task: &str, name: &str, m: &T, time_ns: u64) -> Result<()> {
        let topic = self.topic(task, name);
        if !self.channels.contains_key(&topic) {
            // A latched topic (`robot_description`) is offered transient-local,
            // as rosbag2 records it, so `ros2 bag play` gives it to late joiners.
            let mut metadata = BTreeMap::new();
            if name == ROBOT_DESCRIPTION {
                metadata.insert("offered_qos_profiles".to_string(), LATCHED_QOS.to_string());
            }
            let text = ros2::schema_text(T::TYPE);
            let schema = SchemaDef {
                name: T::TYPE,
                encoding: "ros2msg",
                data: text.as_bytes(),
            };
            let id = self
                .sink
                .channel(&topic, Some(schema), "cdr", &metadata)
                .with_context(|| format!("declaring the ROS 2 topic {topic}"))?;
            self.channels
                .insert(topic.clone(), Channel { id, sequence: 0 });
        }
        let c = self.channels.get_mut(&topic).expect("declared above");
        c.sequence += 1;
        let (id, sequence) = (c.id, c.sequence);
        let mut scratch = std::mem::take(&mut self.scratch);
        ros2::encode(m, &mut scratch);
        let logged = self.sink.log(id, sequence, &scratch, time_ns, time_ns);
        self.scratch = scratch;
        self.messages += 1;
        logged
    }

    /// Writes what one of a task's samples says in ROS 2 terms, stamped
    /// with its sim time; a sample ROS 2 has no message for writes nothing.
    pub fn write(&mut self, key: &str, payload: &[u8]) -> Result<()> {
        let Some(task) = task_of(key).map(str::to_string) else {
            return Ok(());
        };
        self.close_ended();
        if key.ends_with("/task") {
            let Ok(spec) = codec::decode::<TaskSpec>(payload) else {
                return Ok(());
            };
            // A recording may hold its task twice (announced, then heard).
            let new = self.heads.get(&task).is_none();
            // Tasks that never end (their peer gone) give way.
            if let Some(oldest) = self.heads.announce(&task, &spec) {
                self.end(&oldest);
            }
            // The robot as the task's services believe it, for RViz and Foxglove.
            if new && let Ok(model) = vservo_model::RobotModel::of_task(&spec) {
                let urdf = msg::Text {
                    data: vservo_model::urdf::urdf(&model),
                };
                self.put(&task, ROBOT_DESCRIPTION, &urdf, 0)?;
            }
            return Ok(());
        }
        if key.ends_with("/result") {
            // A bag is one task's: nothing closes, and a sample recorded
            // after the result is in it all the same.
            if self.names == Names::PerTask {
                self.ending.push((task, std::time::Instant::now()));
                self.close_ended();
            }
            return Ok(());
        }
        let Some(cameras) = self.heads.get(&task).copied() else {
            return Ok(());
        };
        let d = Decoded::of(key, payload);
        if let Some(placed) = transforms(&d, &cameras) {
            let t = placed.first().map_or(0.0, |p| p.t);
            let m = msg::TfMessage {
                transforms: placed
                    .iter()
                    .map(|p| msg::TransformStamped {
                        header: msg::Header::at(p.t, p.parent),
                        child_frame_id: p.child.to_string(),
                        transform: (&p.parent_h_child).into(),
                    })
                    .collect(),
            };
            self.put(&task, "tf", &m, ns(t))?;
        }
        match d {
            Decoded::Image(h, rgb) => {
                let (image_topic, info_topic) = CAMERA_TOPICS[h.side as usize];
                let header = msg::Header::at(h.t, frame_of(h.side));
                let image = msg::Image {
                    header: header.clone(),
                    height: h.height,
                    width: h.width,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: 3 * h.width,
                    data: msg::Bytes(rgb.to_vec()),
                };
                self.put(&task, image_topic, &image, ns(h.t))?;
                let info = camera_info(&cameras[h.side as usize], header);
                self.put(&task, info_topic, &info, ns(h.t))?;
                if h.side == CameraSide::Left {
                    // The head's joints, where this image was taken from.
                    let m = msg::JointState::positions(h.t, &HEAD_JOINTS, &h.gaze);
                    self.put(&task, "joint_states", &m, ns(h.t))?;
                }
            }
            Decoded::Estimate(e) => {
                let mut covariance = [0.0; 36];
                // The filter's state starts with position, then rotation, as ROS's does.
                if e.covariance.len() == 21 * 21 {
                    for r in 0..6 {
                        for c in 0..6 {
                            covariance[6 * r + c] = e.covariance[21 * r + c];
                        }
                    }
                }
                let m = msg::PoseWithCovarianceStamped {
                    header: msg::Header::at(e.t, "W"),
                    pose: msg::PoseWithCovariance {
                        pose: (&e.w_h_e).into(),
                        covariance: msg::Fixed(covariance),
                    },
                };
                self.put(&task, "estimate", &m, ns(e.t))?;
            }
            Decoded::Screw(s) => {
                let v = |a: [f64; 3]| msg::Vector3 {
                    x: a[0],
                    y: a[1],
                    z: a[2],
                };
                let m = msg::TwistStamped {
                    header: msg::Header::at(s.t, "E"),
                    twist: msg::Twist {
                        linear: v(s.e_screw.v),
                        angular: v(s.e_screw.omega),
                    },
                };
                self.put(&task, "screw", &m, ns(s.t))?;
            }
            Decoded::Kinematics(k) => {
                let m = msg::JointState::positions(k.t, &JOINT_NAMES, &k.encoders_rad);
                self.put(&task, "joint_states", &m, ns(k.t))?;
            }
            _ => {}
        }
        Ok(())
    }

    /// Closes the tasks whose result is older than the grace.
    fn close_ended(&mut self) {
        let grace = self.grace;
        let (over, waiting): (Vec<_>, Vec<_>) = std::mem::take(&mut self.ending)
            .into_iter()
            .partition(|(_, at)| at.elapsed() >= grace);
        self.ending = waiting;
        for (task, _) in over {
            self.end(&task);
        }
    }

    /// A task ended: its topics go (live, their publishers and tokens).
    fn end(&mut self, task: &str) {
        self.heads.remove(task);
        if self.names == Names::PerTask {
            let prefix = self.topic(task, "");
            let gone: Vec<String> = self
                .channels
                .keys()
                .filter(|t| t.starts_with(&prefix))
                .cloned()
                .collect();
            for topic in gone {
                if let Some(c) = self.channels.remove(&topic) {
                    self.sink.close(c.id);
                }
            }
        }
    }
}

/// Sim time (s) as ns, the bag's log and publish time.
fn ns(t: f64) -> u64 {
    (t.max(0.0) * 1e9) as u64
}

/// A camera as ROS's pinhole `camera_info`: no distortion, P = K [I | 0].
pub(crate) fn camera_info(camera: &vservo_model::Camera, header: msg::Header) -> msg::CameraInfo {
    let i = &camera.intrinsics;
    msg::CameraInfo {
        header,
        height: i.height,
        width: i.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        binning_x: 0,
        binning_y: 0,
        roi: Default::default(),
    }
}
