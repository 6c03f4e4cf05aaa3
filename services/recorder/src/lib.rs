//! The recorder (contract, "Recording"): one MCAP file per task with every
//! message of the task, a channel per Zenoh key carrying its schema
//! (jsonschema for JSON messages), log time = receive time, publish time =
//! sim time, per-channel sequence numbers, zstd chunks, summary and index,
//! and a metadata record with the task. Derived channels make the file
//! Foxglove-ready: `/tf` (FrameTransforms), and per camera `/camera/<side>/image`
//! (RawImage), `/status` (the task's status, for plots), `/camera/<side>/leds` (ImageAnnotations of the detected LEDs)
//! and `/camera/<side>/calibration` (CameraCalibration of the true camera).
//! The same layout serves a live view over Foxglove's WebSocket (`live`).

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use bytes::Bytes;
use foxglove::Encode;
use foxglove::messages::{
    CameraCalibration, CircleAnnotation, Color, ImageAnnotations, Point2, RawImage, TextAnnotation,
    Timestamp,
};
use mcap::records::MessageHeader;
use serde::Deserialize;
use vservo_bus::zenoh::Session;
use vservo_schemas::codec::Message;
use vservo_schemas::codec::{self, IMAGE_SCHEMA};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{
    Estimate, FrameTransform, FrameTransforms, GroundTruth, ImageHeader, LedMeasurement, Recorded,
    TaskSpec,
};
use vservo_schemas::scenario::CameraSide;

pub mod live;

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Record;
/// A task that sends nothing for this long has died; its file is finished.
pub const IDLE: Duration = Duration::from_secs(60);

/// After the result, samples still arriving within this are kept.
const DRAIN: Duration = Duration::from_millis(200);

/// Set on SIGINT/SIGTERM: every open recording finishes its file.
static STOPPING: AtomicBool = AtomicBool::new(false);
/// Recordings still open.
static OPEN: AtomicUsize = AtomicUsize::new(0);

/// Finishes every open recording (summary and index written) and waits up
/// to `timeout` for them; returns how many were still open.
pub fn finish_all(timeout: Duration) -> usize {
    STOPPING.store(true, Ordering::SeqCst);
    let deadline = std::time::Instant::now() + timeout;
    while OPEN.load(Ordering::SeqCst) > 0 && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    OPEN.load(Ordering::SeqCst)
}
/// Chunks this large are compressed and indexed; a crash loses at most one.
const CHUNK_BYTES: u64 = 4 << 20;
/// What a recorder's queue holds before it drops: a compressor seconds behind
/// a realtime task.
const QUEUE_BYTES: usize = 1 << 30;

/// One sample as it arrived.
pub struct Sample {
    pub key: String,
    /// The schema name of the Zenoh encoding (`vservo.Estimate`, `vservo.Image`).
    pub schema: Option<String>,
    pub payload: Bytes,
    /// Receive time, ns since the Unix epoch.
    pub log_time: u64,
}

/// A channel's schema: name, encoding (`jsonschema`, `protobuf`) and text.
pub struct SchemaDef<'a> {
    pub name: &'a str,
    pub encoding: &'a str,
    pub data: &'a [u8],
}

/// Where the channels go: an MCAP file, or Foxglove's live WebSocket.
pub trait Sink {
    /// Declares `topic`, once; returns its id for `log`.
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<SchemaDef>,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u32>;
    fn log(
        &mut self,
        channel: u32,
        sequence: u32,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()>;
}

/// An MCAP file's writer, with its schemas by name.
pub struct McapSink {
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<String, u16>,
}

impl Sink for McapSink {
    fn channel(
        &mut self,
        topic: &str,
        schema: Option<SchemaDef>,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u32> {
        let schema_id = match schema {
            Some(s) => match self.schemas.get(s.name) {
                Some(id) => *id,
                None => {
                    let id = self.writer.add_schema(s.name, s.encoding, s.data)?;
                    self.schemas.insert(s.name.to_string(), id);
                    id
                }
            },
            // Images and anything unknown go in without a schema.
            None => 0,
        };
        let id = self
            .writer
            .add_channel(schema_id, topic, message_encoding, metadata)?;
        Ok(id.into())
    }

    fn log(
        &mut self,
        channel: u32,
        sequence: u32,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        let channel_id = u16::try_from(channel).context("more channels than MCAP can hold")?;
        self.writer.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence,
                log_time,
                publish_time,
            },
            payload,
        )?;
        Ok(())
    }
}

/// How samples become channels (a channel per key, and the derived Foxglove
/// ones), over any sink.
pub struct Layout<S: Sink> {
    sink: S,
    channels: HashMap<String, (u32, u32)>,
    json_schemas: HashMap<&'static str, serde_json::Value>,
    messages: u64,
    /// The true cameras, for `/tf` and the calibrations.
    cameras: [vservo_sim::Camera; 2],
    /// Reused for every derived Foxglove message.
    scratch: Vec<u8>,
}

impl Sample {
    /// What it takes of a queue's budget.
    pub fn cost(&self) -> usize {
        vservo_bus::Budget::cost(&self.key, self.payload.len())
    }

    /// A Zenoh sample as it arrives, stamped with the time now.
    pub fn received(sample: &vservo_bus::zenoh::sample::Sample) -> Sample {
        Sample {
            key: sample.key_expr().as_str().to_string(),
            schema: schema_of(&sample.encoding().to_string()),
            payload: Bytes::from(sample.payload().to_bytes().into_owned()),
            log_time: now_ns(),
        }
    }
}

/// An open MCAP file of one task.
pub struct Recording {
    layout: Layout<McapSink>,
    path: PathBuf,
}

/// The derived channel of frame transforms for Foxglove's 3D panel.
pub const TF_TOPIC: &str = "/tf";
/// The task's status under a name that does not hold its id.
pub const STATUS_TOPIC: &str = "/status";

#[derive(Deserialize)]
struct SimTime {
    t: Option<f64>,
}

/// The schema part of a Zenoh encoding, `application/json;vservo.Status`.
fn schema_of(encoding: &str) -> Option<String> {
    encoding
        .split_once(';')
        .map(|(_, s)| s.to_string())
        .filter(|s| !s.is_empty())
}

pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Recording {
    pub fn create(path: &Path, spec: &TaskSpec) -> Result<Recording> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the recordings folder {}", dir.display()))?;
        }
        let file = File::create(path)
            .with_context(|| format!("creating the recording {}", path.display()))?;
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            .profile("")
            .library(concat!("vservo ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .context("starting the MCAP file")?;
        let metadata = [
            ("task_id", spec.id.clone()),
            ("controller", spec.controller.name().to_string()),
            ("seed", spec.seed.to_string()),
            (
                "clock",
                serde_json::to_string(&spec.clock)?
                    .trim_matches('"')
                    .to_string(),
            ),
            ("scenario", serde_json::to_string(&spec.scenario)?),
            ("vservo_version", env!("CARGO_PKG_VERSION").to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        writer.write_metadata(&mcap::records::Metadata {
            name: "vservo.task".into(),
            metadata,
        })?;
        let sink = McapSink {
            writer,
            schemas: HashMap::new(),
        };
        Ok(Recording {
            layout: Layout::new(sink, &spec.scenario.head),
            path: path.to_path_buf(),
        })
    }

    /// Writes one sample (and what it derives).
    pub fn write(&mut self, s: &Sample) -> Result<()> {
        self.layout.write(s)
    }

    /// Writes the summary and index, and closes the file.
    pub fn finish(mut self) -> Result<Recorded> {
        self.layout
            .sink
            .writer
            .finish()
            .context("finishing the MCAP file")?;
        Ok(self.recorded(None))
    }

    fn recorded(&self, error: Option<String>) -> Recorded {
        Recorded {
            path: self.path.display().to_string(),
            messages: self.layout.messages,
            bytes: std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0),
            error,
        }
    }
}

/// A task's recording that stops writing at its first failure (a full disk)
/// and says so when finished: the task goes on without it, and the file keeps
/// its complete chunks.
struct Guarded {
    rec: Recording,
    broken: Option<String>,
}

impl Guarded {
    fn write(&mut self, s: &Sample) {
        let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Record);
        if self.broken.is_some() {
            return;
        }
        if let Err(e) = self.rec.write(s) {
            tracing::error!(path = %self.rec.path.display(), "the recording stops here: {e:#}");
            self.broken = Some(format!("{e:#}"));
        }
    }

    fn finish(self) -> Recorded {
        let Guarded { rec, broken } = self;
        if let Some(e) = broken {
            return rec.recorded(Some(e));
        }
        let path = rec.path.clone();
        let messages = rec.layout.messages;
        rec.finish().unwrap_or_else(|e| Recorded {
            path: path.display().to_string(),
            messages,
            bytes: std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0),
            error: Some(format!("{e:#}")),
        })
    }
}

impl<S: Sink> Layout<S> {
    pub fn new(sink: S, head: &vservo_schemas::HeadSetup) -> Self {
        Layout {
            sink,
            channels: HashMap::new(),
            json_schemas: codec::message_schemas().into_iter().collect(),
            messages: 0,
            cameras: vservo_sim::StereoRig::from_setup(head).cameras(),
            scratch: Vec::new(),
        }
    }

    /// The true cameras of a (new) task's head.
    pub fn set_head(&mut self, head: &vservo_schemas::HeadSetup) {
        self.cameras = vservo_sim::StereoRig::from_setup(head).cameras();
    }

    /// A known channel's id and next sequence number.
    fn next_of(&mut self, key: &str) -> Option<(u32, u32)> {
        self.channels.get_mut(key).map(|c| {
            c.1 += 1;
            *c
        })
    }

    fn channel(&mut self, key: &str, schema: Option<&str>) -> Result<(u32, u32)> {
        if let Some(c) = self.next_of(key) {
            return Ok(c);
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
        Ok((id, 0))
    }

    fn put(
        &mut self,
        key: &str,
        schema: Option<&str>,
        payload: &[u8],
        log_time: u64,
        publish_time: u64,
    ) -> Result<()> {
        let channel = self.channel(key, schema)?;
        self.put_on(channel, payload, log_time, publish_time)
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
        let image = (s.schema.as_deref() == Some(IMAGE_SCHEMA))
            .then(|| codec::decode_image(&s.payload).ok())
            .flatten();
        let t = if let Some((h, _)) = &image {
            Some(h.t)
        } else {
            serde_json::from_slice::<SimTime>(&s.payload)
                .ok()
                .and_then(|x| x.t)
        };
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
        if let Some(tf) = self.transforms(s) {
            let schema = Some(<FrameTransforms as Message>::SCHEMA);
            self.put(
                TF_TOPIC,
                schema,
                &codec::encode(&tf),
                s.log_time,
                publish_time,
            )?;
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
        if let Some((h, rgb)) = image {
            // The pixels are shared with the sample, not copied.
            let offset = rgb.as_ptr() as usize - s.payload.as_ptr() as usize;
            let data = s.payload.slice(offset..offset + rgb.len());
            self.write_camera(&h, data, s.log_time, publish_time)?;
        } else if s.key.contains("/vision/leds/")
            && let Ok(m) = codec::decode::<LedMeasurement>(&s.payload)
        {
            let topic = format!("/camera/{}/leds", m.side.name());
            self.put_foxglove(&topic, &led_annotations(&m), s.log_time, publish_time)?;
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
        let i = &self.cameras[h.side as usize].intrinsics;
        let k = vec![i.fx, 0.0, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0];
        let calibration = CameraCalibration {
            timestamp,
            frame_id,
            width: i.width,
            height: i.height,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            p: vec![
                i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            k,
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        };
        self.put_foxglove(
            &format!("/camera/{side}/calibration"),
            &calibration,
            log_time,
            publish_time,
        )
    }

    /// The frames a sample places: the true W, B, E, G, O from ground truth;
    /// C, L, R from an image's gaze; the estimated E and B from an estimate.
    fn transforms(&self, s: &Sample) -> Option<FrameTransforms> {
        let tf = |t: f64, child: &str, h: &nalgebra::Isometry3<f64>| {
            FrameTransform::new(t, "W", child, h)
        };
        let transforms = if s.key.ends_with("/sim/truth") {
            let g: GroundTruth = codec::decode(&s.payload).ok()?;
            vec![
                tf(g.t, "B", &g.b_h_w.isometry()?.inverse()),
                tf(g.t, "E", &g.w_h_e.isometry()?),
                tf(g.t, "G", &g.w_h_g.isometry()?),
                tf(g.t, "O", &g.w_h_o.isometry()?),
            ]
        } else if s.key.ends_with("/sim/image/left") {
            let (h, _) = codec::decode_image(&s.payload).ok()?;
            let w_h_c = vservo_sim::Gaze {
                pan: h.gaze[0],
                tilt: h.gaze[1],
            }
            .w_h_c();
            vec![
                tf(h.t, "C", &w_h_c),
                FrameTransform::new(
                    h.t,
                    "C",
                    frame_of(CameraSide::Left),
                    &self.cameras[0].c_h_cam,
                ),
                FrameTransform::new(
                    h.t,
                    "C",
                    frame_of(CameraSide::Right),
                    &self.cameras[1].c_h_cam,
                ),
            ]
        } else if s.key.ends_with("/fusion/estimate") {
            let e: Estimate = codec::decode(&s.payload).ok()?;
            vec![
                tf(e.t, "E_estimated", &e.w_h_e.isometry()?),
                tf(e.t, "B_estimated", &e.b_h_w.isometry()?.inverse()),
            ]
        } else {
            return None;
        };
        Some(FrameTransforms { transforms })
    }
}

/// The camera's frame in `/tf`.
fn frame_of(side: CameraSide) -> &'static str {
    match side {
        CameraSide::Left => "L",
        CameraSide::Right => "R",
    }
}

/// Sim time as a Foxglove timestamp; the same one on an image and its LEDs,
/// so the Image panel pairs them.
fn sim_timestamp(t: f64) -> Timestamp {
    Timestamp::saturating_from_epoch_secs_f64(t)
}

/// The detected LEDs, circled and numbered as in the gripper model.
fn led_annotations(m: &LedMeasurement) -> ImageAnnotations {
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

/// Where a task's recording goes: the path its spec asks for if that lies
/// inside `dir`, else `<dir>/<task_id>.mcap`. A spec comes from any peer, so
/// it never names a file outside the recorder's folder.
pub fn path_of(spec: &TaskSpec, dir: &Path) -> PathBuf {
    let default = dir.join(format!("{}.mcap", spec.id));
    let Some(asked) = spec.recording.as_deref() else {
        return default;
    };
    match inside(Path::new(asked), dir) {
        Some(path) => path,
        None => {
            tracing::warn!(task = %spec.id, asked, "the recording asked for lies outside {}; writing {}", dir.display(), default.display());
            default
        }
    }
}

/// `path` under `dir`, if it names a file there: compared lexically, with no
/// `..`, `.` or root past `dir`, ending `.mcap`.
fn inside(path: &Path, dir: &Path) -> Option<PathBuf> {
    let (path, base) = (
        std::path::absolute(path).ok()?,
        std::path::absolute(dir).ok()?,
    );
    let rest = path.strip_prefix(&base).ok()?;
    let plain = rest
        .components()
        .all(|c| matches!(c, std::path::Component::Normal(_)));
    (plain && rest.extension().is_some_and(|e| e == "mcap")).then(|| dir.join(rest))
}

pub async fn serve(session: Session, dir: PathBuf, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, move |s, spec| {
        let dir = dir.clone();
        run_task(s, spec, dir)
    })
    .await
}

async fn run_task(session: Session, spec: TaskSpec, dir: PathBuf) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let path = path_of(&spec, &dir);
    let (tx, rx) = std::sync::mpsc::channel::<Sample>();
    let budget = vservo_bus::Budget::new("the recorder's queue", QUEUE_BYTES);
    let door = budget.clone();
    let _all = session
        .declare_subscriber(keys.all())
        .callback(move |sample| {
            let cost = vservo_bus::Budget::cost(sample.key_expr().as_str(), sample.payload().len());
            if door.admit(cost) {
                let _ = tx.send(Sample::received(&sample));
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", keys.all()))?;
    let result_key = keys.result();
    let writing = {
        let (spec, path) = (spec.clone(), path.clone());
        // Compression and file writes stay off the async runtime.
        let task_key = keys.task();
        tokio::task::spawn_blocking(move || -> Result<Recorded> {
            let mut rec = Guarded {
                rec: Recording::create(&path, &spec)?,
                broken: None,
            };
            OPEN.fetch_add(1, Ordering::SeqCst);
            let _open = Defer(|| {
                OPEN.fetch_sub(1, Ordering::SeqCst);
            });
            // The announcement that started the recorder comes first.
            rec.write(&Sample {
                key: task_key,
                schema: Some(<TaskSpec as vservo_schemas::codec::Message>::SCHEMA.into()),
                payload: codec::encode(&spec).into(),
                log_time: now_ns(),
            });
            let mut idle = Duration::ZERO;
            let tick = Duration::from_millis(100);
            loop {
                match rx.recv_timeout(tick) {
                    Ok(s) => {
                        budget.release(s.cost());
                        idle = Duration::ZERO;
                        rec.write(&s);
                        // Only a real result ends the file: a peer's garbage
                        // on the key must not cut the task's recording short.
                        if s.key == result_key
                            && codec::decode::<vservo_schemas::messages::TaskResult>(&s.payload)
                                .is_ok()
                        {
                            // A sample published before the result can reach
                            // this subscriber after it: take the stragglers.
                            let until = std::time::Instant::now() + 10 * DRAIN;
                            while let Ok(s) = rx.recv_timeout(DRAIN) {
                                budget.release(s.cost());
                                rec.write(&s);
                                if std::time::Instant::now() > until {
                                    break;
                                }
                            }
                            break;
                        }
                    }
                    Err(_) if STOPPING.load(Ordering::SeqCst) => {
                        tracing::warn!(task = %spec.id, "stopping: closing the recording");
                        break;
                    }
                    Err(_) => {
                        idle += tick;
                        if idle >= IDLE {
                            tracing::warn!(task = %spec.id, "nothing for {IDLE:?}: closing the recording");
                            break;
                        }
                    }
                }
            }
            if budget.dropped() > 0 {
                tracing::warn!(task = %spec.id, dropped = budget.dropped(), "the recording misses messages its queue could not hold");
            }
            Ok(rec.finish())
        })
    };
    vservo_bus::ready(&session, &keys, NAME).await?;
    let recorded = writing.await.context("the recorder's writer panicked")??;
    tracing::info!(task = %spec.id, path = %recorded.path, messages = recorded.messages, "recorded");
    vservo_bus::put(&session, &keys.recorded(), &recorded).await
}

/// Runs its closure when dropped, however the scope ends.
struct Defer<F: FnMut()>(F);

impl<F: FnMut()> Drop for Defer<F> {
    fn drop(&mut self) {
        (self.0)();
    }
}

/// The longest record a reader takes, and the most a chunk may decompress
/// to: a chunk is written at 4 MiB, an image pair is under 2 MiB. A crafted
/// length beyond it is an error, not an allocation.
pub const RECORD_LIMIT: usize = 64 << 20;

/// The most messages a file may hold before its task: the recorder writes the
/// task first, but a subscriber may see a few samples before it.
const BEFORE_TASK: usize = 4096;

/// A recording read as a stream, in file order. Its memory is one chunk and
/// the message at hand, however long the file.
pub struct Reader<R: std::io::Read = BufReader<File>> {
    pub spec: TaskSpec,
    early: std::vec::IntoIter<vservo_bus::Incoming>,
    rest: Stream<R>,
}

/// The file's messages past those already read.
struct Stream<R: std::io::Read> {
    mcap: mcap::io::MessageReader<R>,
    result: Option<vservo_schemas::messages::TaskResult>,
    truncated: Option<String>,
    done: bool,
}

/// Opens a recording and reads up to its task. A file that is not MCAP, or
/// holds no task, is an error; a file cut short later gives its complete part
/// and says so in [`Reader::truncated`].
pub fn open(path: &Path) -> Result<Reader> {
    let file =
        File::open(path).with_context(|| format!("opening the recording {}", path.display()))?;
    read_from(BufReader::new(file), &path.display().to_string())
}

/// `open` over any source of bytes; `name` says which in errors.
pub fn read_from<R: std::io::Read>(mut source: R, name: &str) -> Result<Reader<R>> {
    let mut magic = [0u8; 8];
    if source.read_exact(&mut magic).is_err() || magic != *mcap::MAGIC {
        anyhow::bail!("{name} is not an MCAP file (it does not start with the MCAP magic bytes)");
    }
    let options = mcap::sans_io::LinearReaderOptions::default()
        .with_skip_start_magic(true)
        .with_record_length_limit(RECORD_LIMIT);
    let mut rest = Stream {
        mcap: mcap::io::MessageReader::new_with_options(source, options),
        result: None,
        truncated: None,
        done: false,
    };
    let mut early = Vec::new();
    let spec = loop {
        let Some(msg) = rest.pull() else {
            let why = rest.truncated.map_or(String::new(), |t| format!(": {t}"));
            anyhow::bail!("{name} holds no vservo task{why}");
        };
        let spec = msg.key.ends_with("/task").then(|| msg.decode::<TaskSpec>());
        early.push(msg);
        if let Some(Ok(spec)) = spec {
            break spec;
        }
        if early.len() > BEFORE_TASK {
            anyhow::bail!("{name} holds no vservo task in its first {BEFORE_TASK} messages");
        }
    };
    Ok(Reader {
        spec,
        early: early.into_iter(),
        rest,
    })
}

impl<R: std::io::Read> Reader<R> {
    /// The task's result, once the stream has passed it.
    pub fn result(&self) -> Option<&vservo_schemas::messages::TaskResult> {
        self.rest.result.as_ref()
    }

    /// Why the file ended early, once the stream has reached its end.
    pub fn truncated(&self) -> Option<&str> {
        self.rest.truncated.as_deref()
    }
}

impl<R: std::io::Read> Stream<R> {
    fn pull(&mut self) -> Option<vservo_bus::Incoming> {
        if self.done {
            return None;
        }
        match self.mcap.next() {
            Some(Ok(m)) => {
                let msg = vservo_bus::Incoming {
                    key: m.channel.topic.clone(),
                    payload: m.data.into_owned().into(),
                };
                if msg.key.ends_with("/result")
                    && let Ok(r) = msg.decode()
                {
                    self.result = Some(r);
                }
                Some(msg)
            }
            Some(Err(e)) => {
                self.done = true;
                self.truncated = Some(format!(
                    "the recording ends early ({e}); read what was complete"
                ));
                None
            }
            None => {
                self.done = true;
                None
            }
        }
    }
}

impl<R: std::io::Read> Iterator for Reader<R> {
    type Item = vservo_bus::Incoming;

    fn next(&mut self) -> Option<vservo_bus::Incoming> {
        self.early.next().or_else(|| self.rest.pull())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(recording: Option<&str>) -> TaskSpec {
        TaskSpec {
            id: "t1".into(),
            controller: vservo_schemas::messages::Controller::Hybrid,
            scenario: vservo_schemas::Preset::Table1.scenario(),
            seed: 1,
            clock: vservo_schemas::messages::Clock::Lockstep,
            services: vec![NAME],
            recording: recording.map(String::from),
            worker: None,
            control: Default::default(),
            filter: Default::default(),
        }
    }

    #[test]
    fn a_spec_never_names_a_file_outside_the_folder() {
        let dir = Path::new("/srv/recordings");
        let default = dir.join("t1.mcap");
        for hostile in [
            "/tmp/evil/x.mcap",
            "/srv/recordings/../x.mcap",
            "/srv/recordings/./../../etc/x.mcap",
            "/srv/recordings-other/x.mcap",
            "/srv/recordings/x.sh",
            "x.mcap",
            "",
        ] {
            assert_eq!(path_of(&spec(Some(hostile)), dir), default, "{hostile}");
        }
        assert_eq!(path_of(&spec(None), dir), default);
        assert_eq!(
            path_of(&spec(Some("/srv/recordings/s1-hybrid.attempt0.mcap")), dir),
            dir.join("s1-hybrid.attempt0.mcap")
        );
        let here = std::env::current_dir().unwrap();
        assert_eq!(
            path_of(&spec(Some("recordings/a.mcap")), Path::new("recordings")),
            Path::new("recordings").join("a.mcap"),
            "relative paths are read from {}",
            here.display()
        );
    }

    fn recorded(dir: &Path, status_frames: u64) -> PathBuf {
        use vservo_schemas::codec::{Message, encode};
        let spec = spec(None);
        let keys = vservo_schemas::keys::TaskKeys::new(&spec.id);
        let path = dir.join("t1.mcap");
        let mut rec = Recording::create(&path, &spec).unwrap();
        rec.write(&Sample {
            key: keys.task(),
            schema: Some(TaskSpec::SCHEMA.into()),
            payload: encode(&spec).into(),
            log_time: 1,
        })
        .unwrap();
        // Incompressible payloads, so that the file spans several chunks.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        for frame in 0..status_frames {
            let noise: Vec<u8> = (0..64 * 1024)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    x as u8
                })
                .collect();
            rec.write(&Sample {
                key: format!("vservo/t1/noise/{}", frame % 3),
                schema: None,
                payload: noise.into(),
                log_time: 2 + frame,
            })
            .unwrap();
        }
        rec.finish().unwrap();
        path
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("vservo-reader-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_recording_streams_back_whole_and_a_cut_one_gives_its_complete_part() {
        let dir = scratch("cut");
        let path = recorded(&dir, 200);
        let mut whole = open(&path).unwrap();
        assert_eq!(whole.spec.id, "t1");
        let n = whole.by_ref().count();
        assert_eq!(n, 201);
        assert_eq!(whole.truncated(), None);

        let bytes = std::fs::read(&path).unwrap();
        assert!(
            bytes.len() > 3 * CHUNK_BYTES as usize,
            "{} bytes",
            bytes.len()
        );
        let cut = dir.join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let mut part = open(&cut).unwrap();
        let m = part.by_ref().count();
        assert!((1..n).contains(&m), "{m} of {n} messages");
        assert!(part.truncated().unwrap().contains("ends early"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_recording_whose_task_id_is_a_path_holds_no_task() {
        use vservo_schemas::codec::{Message, encode};
        let dir = scratch("hostile-id");
        let path = dir.join("x.mcap");
        let mut hostile = spec(None);
        hostile.id = "../../etc/evil".into();
        let mut rec = Recording::create(&path, &spec(None)).unwrap();
        rec.write(&Sample {
            key: "vservo/t1/task".into(),
            schema: Some(TaskSpec::SCHEMA.into()),
            payload: encode(&hostile).into(),
            log_time: 1,
        })
        .unwrap();
        rec.finish().unwrap();
        // Analyze and replay name their files by the id: none is taken.
        let e = format!("{:#}", open(&path).err().expect("refused"));
        assert!(e.contains("holds no vservo task"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_crafted_length_is_refused_in_one_line_without_allocating_it() {
        let dir = scratch("crafted");
        // A record (then a chunk) that claims a terabyte, in under 100 bytes.
        for opcode in [0x01u8, 0x06] {
            let mut bytes = mcap::MAGIC.to_vec();
            bytes.push(opcode);
            bytes.extend_from_slice(&(1u64 << 40).to_le_bytes());
            bytes.extend_from_slice(&[0u8; 64]);
            assert!(bytes.len() < 100);
            let path = dir.join(format!("crafted-{opcode}.mcap"));
            std::fs::write(&path, &bytes).unwrap();
            let e = format!("{:#}", open(&path).err().expect("refused"));
            assert!(e.contains("holds no vservo task"), "{e}");
            assert_eq!(e.lines().count(), 1, "{e}");
        }
        let path = dir.join("not.mcap");
        std::fs::write(&path, b"hello").unwrap();
        let e = format!("{:#}", open(&path).err().expect("refused"));
        assert!(e.contains("not an MCAP file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
