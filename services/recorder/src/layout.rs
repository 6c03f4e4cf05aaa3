//! How samples become channels: one per Zenoh key with its schema, and
//! the derived Foxglove ones (`/tf`, `/scene`, the cameras' images, LEDs
//! and calibration, `/status`).

use std::collections::{BTreeMap, HashMap, VecDeque};

use anyhow::{Context, Result};
use bytes::Bytes;
use foxglove::Encode;
use foxglove::messages::{
    CameraCalibration, CircleAnnotation, Color, CubePrimitive, FrameTransform, FrameTransforms,
    ImageAnnotations, Point2, Pose, Quaternion, RawImage, SceneEntity, SceneUpdate,
    SpherePrimitive, TextAnnotation, Timestamp, Vector3,
};
use nalgebra::Isometry3;
use serde::Deserialize;
use vservo_schemas::codec::{self, IMAGE_SCHEMA};
use vservo_schemas::keys::task_of;
use vservo_schemas::messages::{
    ControlScrew, Estimate, GroundTruth, ImageHeader, KinematicPose, LedMeasurement, TaskSpec,
};
use vservo_schemas::scenario::CameraSide;

use crate::*;

/// How samples become channels (a channel per key, and the derived Foxglove
/// ones), over any sink.
pub struct Layout<S: Sink> {
    pub(crate) sink: S,
    channels: HashMap<String, (u32, u32)>,
    json_schemas: HashMap<&'static str, serde_json::Value>,
    pub(crate) messages: u64,
    /// The true cameras, for `/tf` and the calibrations.
    cameras: [vservo_model::Camera; 2],
    /// Live, where tasks run at once: the one task the derived channels
    /// show. None: every sample's (a recording holds one task).
    follow: Option<Follow>,
    /// Reused for every derived Foxglove message.
    scratch: Vec<u8>,
    /// `MAX_CHANNELS` reached (warned once).
    full: bool,
}

/// Channels a layout opens at most: a task has some thirty, a live view
/// thirty a task it shows; keys no service owns would otherwise let any peer
/// grow the channel table and the file's summary without end.
pub const MAX_CHANNELS: usize = 4096;

/// Which task a live view's derived channels show: one from its start to
/// its result (or to a silence of `QUIET_NS`), then whichever task speaks
/// next.
#[derive(Default)]
struct Follow {
    task: Option<String>,
    /// When the followed task last spoke (receive time, ns).
    last: u64,
    heads: Heads,
}

/// A followed task silent this long (its supervisor gone) gives way.
const QUIET_NS: u64 = 5_000_000_000;

/// The most tasks a live view keeps the cameras of.
const LIVE_TASKS: usize = 64;

/// The true cameras of the tasks announced, at most `LIVE_TASKS`, the
/// oldest giving way.
#[derive(Default)]
pub(crate) struct Heads {
    order: VecDeque<String>,
    cameras: HashMap<String, [vservo_model::Camera; 2]>,
}

impl Heads {
    /// Takes a task's spec; returns a task that gave way for it.
    pub(crate) fn announce(&mut self, task: &str, spec: &TaskSpec) -> Option<String> {
        let cameras = vservo_model::StereoRig::from_setup(&spec.scenario.head).cameras();
        if self.cameras.insert(task.to_string(), cameras).is_some() {
            return None;
        }
        self.order.push_back(task.to_string());
        (self.order.len() > LIVE_TASKS).then(|| {
            let oldest = self.order.pop_front().expect("over the bound");
            self.cameras.remove(&oldest);
            oldest
        })
    }

    pub(crate) fn get(&self, task: &str) -> Option<&[vservo_model::Camera; 2]> {
        self.cameras.get(task)
    }

    pub(crate) fn remove(&mut self, task: &str) {
        self.cameras.remove(task);
        self.order.retain(|t| t != task);
    }
}

/// The derived channel of frame transforms for Foxglove's 3D panel.
pub const TF_TOPIC: &str = "/tf";
/// The gripper's LEDs and body (true and estimated) and the target's markers.
pub const SCENE_TOPIC: &str = "/scene";
/// The task's status under a name that does not hold its id.
pub const STATUS_TOPIC: &str = "/status";

#[derive(Deserialize)]
pub(crate) struct SimTime {
    t: Option<f64>,
}

/// The schema part of a Zenoh encoding, `application/json;vservo.Status`.
pub(crate) fn schema_of(encoding: &str) -> Option<String> {
    encoding
        .split_once(';')
        .map(|(_, s)| s.to_string())
        .filter(|s| !s.is_empty())
}

impl<S: Sink> Layout<S> {
    pub fn new(sink: S, head: &vservo_schemas::HeadSetup) -> Self {
        Layout {
            sink,
            channels: HashMap::new(),
            json_schemas: codec::message_schemas().into_iter().collect(),
            messages: 0,
            cameras: vservo_model::StereoRig::from_setup(head).cameras(),
            follow: None,
            scratch: Vec::new(),
            full: false,
        }
    }

    /// A live view's layout: a channel per key of every task, the derived
    /// channels of one task at a time.
    pub fn live(sink: S) -> Self {
        Layout {
            follow: Some(Follow::default()),
            ..Layout::new(sink, &Default::default())
        }
    }

    /// Whether the derived channels show this sample's task; a live view
    /// follows one task from its start to its result, then whichever task
    /// speaks next.
    fn shows(&mut self, key: &str, payload: &[u8], now: u64) -> bool {
        let Some(follow) = &mut self.follow else {
            return true;
        };
        let Some(task) = task_of(key) else {
            return false;
        };
        if key.ends_with("/task")
            && let Ok(spec) = codec::decode::<TaskSpec>(payload)
        {
            follow.heads.announce(task, &spec);
        }
        let quiet = now.saturating_sub(follow.last) > QUIET_NS;
        if follow.task.as_deref() != Some(task)
            && (follow.task.is_none() || quiet)
            && let Some(cameras) = follow.heads.get(task)
        {
            self.cameras = *cameras;
            follow.task = Some(task.to_string());
        }
        let shown = follow.task.as_deref() == Some(task);
        if shown {
            follow.last = now;
        }
        if key.ends_with("/result") {
            follow.heads.remove(task);
            if shown {
                follow.task = None;
            }
        }
        shown
    }

    /// A known channel's id and next sequence number.
    fn next_of(&mut self, key: &str) -> Option<(u32, u32)> {
        self.channels.get_mut(key).map(|c| {
            c.1 += 1;
            *c
        })
    }

    /// None: the layout has `MAX_CHANNELS` already, and a key past them is
    /// not recorded.
    fn channel(&mut self, key: &str, schema: Option<&str>) -> Result<Option<(u32, u32)>> {
        if let Some(c) = self.next_of(key) {
            return Ok(Some(c));
        }
        if self.channels.len() >= MAX_CHANNELS {
            if !self.full {
                tracing::warn!(%key, "the recording has {MAX_CHANNELS} channels, the most it opens: samples of keys it has no channel for are not recorded");
                self.full = true;
            }
            return Ok(None);
        }
        let name = schema.unwrap_or("");
        let json = self
            .json_schemas
            .get(name)
            .map(serde_json::to_vec)
            .transpose()?;
        let encoding = if json.is_some() {
            "json"
        } else if name == IMAGE_SCHEMA {
            "vservo.image"
        } else {
            "application/octet-stream"
        };
        let mut meta = BTreeMap::new();
        if !name.is_empty() {
            meta.insert("schema".to_string(), name.to_string());
        }
        let schema = json.as_deref().map(|data| SchemaDef {
            name,
            encoding: "jsonschema",
            data,
        });
        let id = self.sink.channel(key, schema, encoding, &meta)?;
        self.channels.insert(key.to_string(), (id, 0));
        Ok(Some((id, 0)))
    }

    fn put(
        &mut self,
        key: &str,
        schema: Option<&str>,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        match self.channel(key, schema)? {
            Some(channel) => self.put_on(channel, payload, log_time, publish_time),
            None => Ok(()),
        }
    }

    fn put_on(
        &mut self,
        (channel, sequence): (u32, u32),
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        self.sink
            .log(channel, sequence, payload, log_time, publish_time)?;
        self.messages += 1;
        Ok(())
    }

    /// Writes a Foxglove message on a derived channel.
    fn put_foxglove<T: Encode>(
        &mut self,
        topic: &str,
        message: &T,
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        let channel = match self.next_of(topic) {
            Some(c) => c,
            None => {
                let schema = T::get_schema().context("a Foxglove message without a schema")?;
                let schema = SchemaDef {
                    name: &schema.name,
                    encoding: &schema.encoding,
                    data: &schema.data,
                };
                let id = self.sink.channel(
                    topic,
                    Some(schema),
                    &T::get_message_encoding(),
                    &Default::default(),
                )?;
                self.channels.insert(topic.to_string(), (id, 0));
                (id, 0)
            }
        };
        let mut scratch = std::mem::take(&mut self.scratch);
        scratch.clear();
        message
            .encode(&mut scratch)
            .map_err(|e| anyhow::anyhow!("encoding {topic}: {e}"))?;
        let written = self.put_on(channel, &scratch, log_time, publish_time);
        self.scratch = scratch;
        written
    }

    /// Writes one sample; publish time is its sim time where it has one.
    pub fn write(&mut self, s: &Sample) -> Result<()> {
        let d = Decoded::of(&s.key, &s.payload);
        let t = d.t().or_else(|| {
            serde_json::from_slice::<SimTime>(&s.payload)
                .ok()
                .and_then(|x| x.t)
        });
        let publish_time = t
            .filter(|t| t.is_finite() && *t >= 0.0)
            .map_or(s.log_time, |t| (t * 1e9) as u64);
        self.put(
            &s.key,
            s.schema.as_deref(),
            &s.payload,
            s.log_time,
            publish_time,
        )?;
        if !self.shows(&s.key, &s.payload, s.log_time) {
            return Ok(());
        }
        if let Some(placed) = transforms(&d, &self.cameras) {
            let tf = FrameTransforms {
                transforms: placed.iter().map(Placed::foxglove).collect(),
            };
            self.put_foxglove(TF_TOPIC, &tf, s.log_time, publish_time)?;
        }
        if let Some(scene) = scene(&d) {
            self.put_foxglove(SCENE_TOPIC, &scene, s.log_time, publish_time)?;
        }
        if s.key.ends_with("/status") {
            // Under a fixed name too, so a layout's plots work for any task.
            self.put(
                STATUS_TOPIC,
                s.schema.as_deref(),
                &s.payload,
                s.log_time,
                publish_time,
            )?;
        }
        match d {
            Decoded::Image(h, rgb) => {
                // The pixels are shared with the sample, not copied.
                let offset = rgb.as_ptr() as usize - s.payload.as_ptr() as usize;
                let data = s.payload.slice(offset..offset + rgb.len());
                self.write_camera(&h, data, s.log_time, publish_time)?;
            }
            Decoded::Leds(m) => {
                let topic = format!("/camera/{}/leds", m.side.name());
                self.put_foxglove(&topic, &led_annotations(&m), s.log_time, publish_time)?;
            }
            _ => {}
        }
        Ok(())
    }

    /// An image as Foxglove's RawImage, with its true camera's calibration.
    fn write_camera(
        &mut self,
        h: &ImageHeader,
        data: Bytes,
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        let side = h.side.name();
        let frame_id = frame_of(h.side).to_string();
        let timestamp = Some(sim_timestamp(h.t));
        let image = RawImage {
            timestamp,
            frame_id: frame_id.clone(),
            width: h.width,
            height: h.height,
            encoding: "rgb8".into(),
            step: 3 * h.width,
            data,
        };
        self.put_foxglove(
            &format!("/camera/{side}/image"),
            &image,
            log_time,
            publish_time,
        )?;
        // The same calibration as ROS 2's camera_info.
        let info = crate::ros2::camera_info(&self.cameras[h.side as usize], Default::default());
        let calibration = CameraCalibration {
            timestamp,
            frame_id,
            width: info.width,
            height: info.height,
            distortion_model: info.distortion_model,
            d: info.d,
            k: info.k.to_vec(),
            r: info.r.to_vec(),
            p: info.p.to_vec(),
        };
        self.put_foxglove(
            &format!("/camera/{side}/calibration"),
            &calibration,
            log_time,
            publish_time,
        )
    }
}

/// A task's sample as the derived channels read it, decoded once.
pub(crate) enum Decoded<'a> {
    Truth(GroundTruth),
    Image(ImageHeader, &'a [u8]),
    Estimate(Estimate),
    Leds(LedMeasurement),
    Screw(ControlScrew),
    Kinematics(KinematicPose),
    /// Any other key, or a payload that does not decode.
    Other,
}

impl<'a> Decoded<'a> {
    /// The sample on `key`, by what its key holds.
    pub(crate) fn of(key: &str, payload: &'a [u8]) -> Decoded<'a> {
        let d = if key.ends_with("/sim/truth") {
            codec::decode(payload).ok().map(Decoded::Truth)
        } else if key.contains("/sim/image/") {
            codec::decode_image(payload)
                .ok()
                .map(|(h, rgb)| Decoded::Image(h, rgb))
        } else if key.ends_with("/fusion/estimate") {
            codec::decode(payload).ok().map(Decoded::Estimate)
        } else if key.contains("/vision/leds/") {
            codec::decode(payload).ok().map(Decoded::Leds)
        } else if key.ends_with("/control/screw") {
            codec::decode(payload).ok().map(Decoded::Screw)
        } else if key.ends_with("/sim/kinematics") {
            codec::decode(payload).ok().map(Decoded::Kinematics)
        } else {
            None
        };
        d.unwrap_or(Decoded::Other)
    }

    /// Its sim time, where it has one.
    fn t(&self) -> Option<f64> {
        match self {
            Decoded::Truth(m) => Some(m.t),
            Decoded::Image(h, _) => Some(h.t),
            Decoded::Estimate(m) => Some(m.t),
            Decoded::Leds(m) => Some(m.t),
            Decoded::Screw(m) => Some(m.t),
            Decoded::Kinematics(m) => Some(m.t),
            Decoded::Other => None,
        }
    }
}

/// A frame a sample places: its pose in its parent at sim time `t`.
pub(crate) struct Placed {
    pub t: f64,
    pub parent: &'static str,
    pub child: &'static str,
    pub parent_h_child: Isometry3<f64>,
}

impl Placed {
    fn foxglove(&self) -> FrameTransform {
        let pose = foxglove_pose(&self.parent_h_child);
        FrameTransform {
            timestamp: Some(sim_timestamp(self.t)),
            parent_frame_id: self.parent.into(),
            child_frame_id: self.child.into(),
            translation: pose.position,
            rotation: pose.orientation,
        }
    }
}

fn foxglove_pose(h: &Isometry3<f64>) -> Pose {
    let (v, q) = (h.translation.vector, h.rotation);
    Pose {
        position: Some(Vector3 {
            x: v.x,
            y: v.y,
            z: v.z,
        }),
        orientation: Some(Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

/// The frames a sample places: the true W, B, E, G, O from ground truth;
/// C, L, R from an image's gaze; the estimated E and B from an estimate.
pub(crate) fn transforms(d: &Decoded, cameras: &[vservo_model::Camera; 2]) -> Option<Vec<Placed>> {
    let placed = |t, parent, child, parent_h_child| Placed {
        t,
        parent,
        child,
        parent_h_child,
    };
    Some(match d {
        Decoded::Truth(g) => vec![
            placed(g.t, "W", "B", g.b_h_w.exact_isometry()?.inverse()),
            placed(g.t, "W", "E", g.w_h_e.exact_isometry()?),
            placed(g.t, "W", "G", g.w_h_g.exact_isometry()?),
            placed(g.t, "W", "O", g.w_h_o.exact_isometry()?),
        ],
        Decoded::Image(h, _) if h.side == CameraSide::Left => {
            let w_h_c = vservo_model::Gaze {
                pan: h.gaze[0],
                tilt: h.gaze[1],
            }
            .w_h_c();
            vec![
                placed(h.t, "W", "C", w_h_c),
                placed(h.t, "C", frame_of(CameraSide::Left), cameras[0].c_h_cam),
                placed(h.t, "C", frame_of(CameraSide::Right), cameras[1].c_h_cam),
            ]
        }
        Decoded::Estimate(e) => vec![
            placed(e.t, "W", "E_estimated", e.w_h_e.exact_isometry()?),
            placed(e.t, "W", "B_estimated", e.b_h_w.exact_isometry()?.inverse()),
        ],
        _ => return None,
    })
}

/// What Foxglove's 3D panel draws beside the frames: from ground truth, the
/// gripper's body and LEDs on the true E and the target's markers A and B;
/// from an estimate, the LEDs where the estimate puts them (K1 ᴱG on E).
fn scene(d: &Decoded) -> Option<SceneUpdate> {
    let colour = |r, g, b| Some(Color { r, g, b, a: 1.0 });
    let pose = |h: &Isometry3<f64>| Some(foxglove_pose(h));
    let at = |x, y, z| pose(&Isometry3::translation(x, y, z));
    let sphere = |p: Option<Pose>, d: f64, c| SpherePrimitive {
        pose: p,
        size: Some(Vector3 { x: d, y: d, z: d }),
        color: c,
    };
    let gripper = vservo_model::Gripper::default();
    // K1 scales the LED model where the estimate puts it (`State::w_g`).
    let leds = |c, k1: f64| -> Vec<SpherePrimitive> {
        gripper
            .e_g()
            .iter()
            .map(|g| sphere(at(k1 * g.x, k1 * g.y, k1 * g.z), 0.008, c))
            .collect()
    };
    let entity = |t, frame: &str, id: &str| SceneEntity {
        timestamp: Some(sim_timestamp(t)),
        frame_id: frame.into(),
        id: id.into(),
        frame_locked: true,
        ..Default::default()
    };
    let entities = match d {
        Decoded::Truth(g) => {
            let body = gripper
                .body()
                .iter()
                .map(|b| CubePrimitive {
                    pose: pose(&b.e_h_box),
                    size: Some(Vector3 {
                        x: 2.0 * b.half_extents.x,
                        y: 2.0 * b.half_extents.y,
                        z: 2.0 * b.half_extents.z,
                    }),
                    color: Some(Color {
                        r: 0.7,
                        g: 0.7,
                        b: 0.75,
                        a: 0.6,
                    }),
                })
                .collect();
            let markers = [g.a, g.b]
                .iter()
                .map(|m| sphere(at(m.x, m.y, m.z), 0.012, colour(0.1, 0.3, 1.0)))
                .collect();
            vec![
                SceneEntity {
                    spheres: leds(colour(1.0, 0.1, 0.1), 1.0),
                    cubes: body,
                    ..entity(g.t, "E", "gripper")
                },
                SceneEntity {
                    spheres: markers,
                    ..entity(g.t, "W", "target")
                },
            ]
        }
        Decoded::Estimate(e) => vec![SceneEntity {
            spheres: leds(colour(0.1, 1.0, 0.2), e.k1.unwrap_or(1.0)),
            ..entity(e.t, "E_estimated", "gripper_estimated")
        }],
        _ => return None,
    };
    Some(SceneUpdate {
        entities,
        ..Default::default()
    })
}

/// The camera's frame in `/tf`.
pub(crate) fn frame_of(side: CameraSide) -> &'static str {
    match side {
        CameraSide::Left => "L",
        CameraSide::Right => "R",
    }
}

/// Sim time as a Foxglove timestamp; the same one on an image and its LEDs,
/// so the Image panel pairs them.
pub(crate) fn sim_timestamp(t: f64) -> Timestamp {
    Timestamp::saturating_from_epoch_secs_f64(t)
}

/// The detected LEDs, circled and numbered as in the gripper model.
pub(crate) fn led_annotations(m: &LedMeasurement) -> ImageAnnotations {
    let timestamp = Some(sim_timestamp(m.t));
    let green = Some(Color {
        r: 0.1,
        g: 1.0,
        b: 0.2,
        a: 1.0,
    });
    // Foxglove's pixel origin is the corner of the first pixel, ours its centre.
    let at = |p: &[f64; 2], dy: f64| {
        Some(Point2 {
            x: p[0] + 0.5,
            y: p[1] + 0.5 + dy,
        })
    };
    let seen = || {
        m.leds
            .iter()
            .enumerate()
            .filter_map(|(i, p)| p.map(|p| (i, p)))
    };
    ImageAnnotations {
        timestamp,
        circles: seen()
            .map(|(_, p)| CircleAnnotation {
                timestamp,
                position: at(&p, 0.0),
                diameter: 9.0,
                thickness: 1.5,
                outline_color: green,
                ..Default::default()
            })
            .collect(),
        texts: seen()
            .map(|(i, p)| TextAnnotation {
                timestamp,
                position: at(&p, -7.0),
                text: (i + 1).to_string(),
                font_size: 10.0,
                text_color: green,
                ..Default::default()
            })
            .collect(),
        ..Default::default()
    }
}
