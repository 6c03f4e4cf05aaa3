//! What the dashboard draws of a task: the latest stereo images, the LEDs the
//! vision service detected in them, and the gripper as the latest estimate
//! places it (eq. 15 through the calibrated cameras), as in the paper's
//! Fig. 6 and 7.

use std::sync::{Arc, Mutex};

use axum::body::Bytes;
use nalgebra::Point3;
use serde::Serialize;
use utoipa::ToSchema;
use vservo_bus::zenoh::Session;
use vservo_schemas::codec;
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::{Estimate, ImageHeader, LedMeasurement, TaskSpec};
use vservo_schemas::scenario::CameraSide;
use vservo_sim::{Gaze, Gripper, LED_COUNT, StereoRig};

/// The latest of each, per camera (left, right).
#[derive(Default)]
struct Latest {
    images: [Option<(ImageHeader, Bytes)>; 2],
    leds: [Option<LedMeasurement>; 2],
    estimate: Option<Estimate>,
}

/// One task's view, filled by Zenoh callbacks while the task runs.
#[derive(Clone)]
pub struct View {
    latest: Arc<Mutex<Latest>>,
    rig: StereoRig,
    e_g: [Point3<f64>; LED_COUNT],
}

/// One camera's overlay: pixel positions (pixel centres at integers).
#[derive(Serialize, ToSchema)]
pub struct CameraOverlay {
    pub side: String,
    pub frame: u64,
    pub t: f64,
    pub width: u32,
    pub height: u32,
    /// The LEDs the vision service associated, by LED; null where unseen.
    pub detected: Vec<Option<[f64; 2]>>,
    /// Where the latest estimate puts each LED; null behind the camera.
    pub estimated: Vec<Option<[f64; 2]>>,
}

#[derive(Serialize, ToSchema)]
pub struct Overlay {
    pub cameras: Vec<CameraOverlay>,
}

fn index(side: CameraSide) -> usize {
    match side {
        CameraSide::Left => 0,
        CameraSide::Right => 1,
    }
}

impl View {
    pub fn new(spec: &TaskSpec) -> Self {
        Self {
            latest: Arc::default(),
            rig: StereoRig::from_setup(&spec.scenario.head).calibrated(&spec.scenario.camera_error),
            e_g: Gripper::default().e_g(),
        }
    }

    /// Follows the task's images, LED measurements and estimates until the
    /// returned subscribers are dropped.
    pub async fn follow(
        &self,
        session: &Session,
        keys: &TaskKeys,
    ) -> anyhow::Result<Vec<vservo_bus::zenoh::pubsub::Subscriber<()>>> {
        let mut subscribers = Vec::new();
        for side in [CameraSide::Left, CameraSide::Right] {
            let k = index(side);
            let latest = self.latest.clone();
            subscribers.push(
                declare(session, keys.image(side), move |bytes| {
                    if let Ok((h, _)) = codec::decode_image(&bytes) {
                        latest.lock().expect("view").images[k] = Some((h, bytes));
                    }
                })
                .await?,
            );
            let latest = self.latest.clone();
            subscribers.push(
                declare(session, keys.leds(side), move |bytes| {
                    if let Ok(m) = codec::decode::<LedMeasurement>(&bytes) {
                        latest.lock().expect("view").leds[k] = Some(m);
                    }
                })
                .await?,
            );
        }
        let latest = self.latest.clone();
        subscribers.push(
            declare(session, keys.estimate(), move |bytes| {
                if let Ok(e) = codec::decode::<Estimate>(&bytes) {
                    latest.lock().expect("view").estimate = Some(e);
                }
            })
            .await?,
        );
        Ok(subscribers)
    }

    /// The latest image of one camera as PNG, and its frame number.
    pub fn png(&self, side: CameraSide) -> Option<(u64, Vec<u8>)> {
        let (h, bytes) = self.latest.lock().expect("view").images[index(side)].clone()?;
        let (_, rgb) = codec::decode_image(&bytes).ok()?;
        let mut png = Vec::new();
        let encoder = image::codecs::png::PngEncoder::new_with_quality(
            &mut png,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::NoFilter,
        );
        image::ImageEncoder::write_image(
            encoder,
            rgb,
            h.width,
            h.height,
            image::ExtendedColorType::Rgb8,
        )
        .ok()?;
        Some((h.frame, png))
    }

    pub fn overlay(&self) -> Overlay {
        let latest = self.latest.lock().expect("view");
        let cameras = [CameraSide::Left, CameraSide::Right]
            .into_iter()
            .filter_map(|side| {
                let k = index(side);
                let (h, _) = latest.images[k].as_ref()?;
                let c_h_w = Gaze {
                    pan: h.gaze[0],
                    tilt: h.gaze[1],
                }
                .w_h_c()
                .inverse();
                let camera = self.rig.camera(side);
                let estimated = match latest
                    .estimate
                    .as_ref()
                    .and_then(|e| Some((e.w_h_e.isometry()?, e.k1.unwrap_or(1.0))))
                {
                    Some((w_h_e, k1)) => self
                        .e_g
                        .iter()
                        .map(|g| {
                            vservo_vision::model::project_led(&camera, &c_h_w, &w_h_e, k1, g)
                                .map(|p| [p.x, p.y])
                        })
                        .collect(),
                    None => vec![None; LED_COUNT],
                };
                let detected = latest.leds[k]
                    .as_ref()
                    .map_or(vec![None; LED_COUNT], |m| m.leds.to_vec());
                Some(CameraOverlay {
                    side: format!("{side:?}").to_lowercase(),
                    frame: h.frame,
                    t: h.t,
                    width: h.width,
                    height: h.height,
                    detected,
                    estimated,
                })
            })
            .collect();
        Overlay { cameras }
    }
}

async fn declare(
    session: &Session,
    key: String,
    on: impl Fn(Bytes) + Send + Sync + 'static,
) -> anyhow::Result<vservo_bus::zenoh::pubsub::Subscriber<()>> {
    session
        .declare_subscriber(&key)
        .callback(move |sample| on(Bytes::from(sample.payload().to_bytes().into_owned())))
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))
}
