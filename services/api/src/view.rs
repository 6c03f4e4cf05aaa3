//! What the dashboard draws of a task: the latest stereo images, the LEDs the
//! vision service detected in them, and the gripper as the latest estimate
//! places it (eq. 15 through the calibrated cameras), as in the paper's
//! Fig. 6 and 7.

use std::sync::{Arc, Mutex};

use nalgebra::Point3;
use serde::Serialize;
use utoipa::ToSchema;
use vservo_bus::zenoh::Session;
use vservo_bus::zenoh::bytes::ZBytes;
use vservo_bus::zenoh::pubsub::Subscriber;
use vservo_model::{Gaze, LED_COUNT, RobotModel, StereoRig};
use vservo_schemas::codec;
use vservo_schemas::keys::{TaskKeys, Topic};
use vservo_schemas::messages::{Estimate, LedMeasurement};
use vservo_schemas::scenario::CameraSide;

/// The latest payload of each, per camera (left, right): kept as Zenoh
/// delivered it (shared, not copied) and decoded only when asked for.
#[derive(Default)]
struct Latest {
    images: [Option<ZBytes>; 2],
    leds: [Option<ZBytes>; 2],
    estimate: Option<ZBytes>,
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
    pub side: CameraSide,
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

impl View {
    pub fn new(model: &RobotModel) -> Self {
        Self {
            latest: Arc::default(),
            rig: model.rig,
            e_g: model.e_g,
        }
    }

    /// Follows the task's images, LED measurements and estimates until the
    /// returned subscribers are dropped.
    pub async fn follow(
        &self,
        session: &Session,
        keys: &TaskKeys,
    ) -> anyhow::Result<Vec<Subscriber<()>>> {
        let mut subscribers = Vec::new();
        for side in [CameraSide::Left, CameraSide::Right] {
            let k = side as usize;
            subscribers.push(
                self.keep(session, keys.image(side), move |l| &mut l.images[k])
                    .await?,
            );
            subscribers.push(
                self.keep(session, keys.leds(side), move |l| &mut l.leds[k])
                    .await?,
            );
        }
        subscribers.push(
            self.keep(session, keys.estimate(), |l| &mut l.estimate)
                .await?,
        );
        Ok(subscribers)
    }

    /// Keeps the latest payload of `key` in `slot`.
    async fn keep<T>(
        &self,
        session: &Session,
        key: Topic<T>,
        slot: impl Fn(&mut Latest) -> &mut Option<ZBytes> + Send + Sync + 'static,
    ) -> anyhow::Result<Subscriber<()>> {
        let latest = self.latest.clone();
        session
            .declare_subscriber(key.as_str())
            .callback(move |sample| {
                *slot(&mut latest.lock().expect("view")) = Some(sample.payload().clone());
            })
            .await
            .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))
    }

    /// The latest image of one camera as PNG, and its frame number.
    pub fn png(&self, side: CameraSide) -> Option<(u64, Vec<u8>)> {
        let payload = self.latest.lock().expect("view").images[side as usize].clone()?;
        let bytes = payload.to_bytes();
        let (h, rgb) = codec::decode_image(&bytes).ok()?;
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
        let estimate = latest
            .estimate
            .as_ref()
            .and_then(|b| codec::decode::<Estimate>(&b.to_bytes()).ok())
            .and_then(|e| {
                let correction = e.camera_correction();
                Some((e.w_h_e.isometry()?, e.k1.unwrap_or(1.0), correction))
            });
        let cameras = [CameraSide::Left, CameraSide::Right]
            .into_iter()
            .filter_map(|side| {
                let k = side as usize;
                let image = latest.images[k].as_ref()?.to_bytes();
                let (h, _) = codec::decode_image(&image).ok()?;
                let c_h_w = Gaze {
                    pan: h.gaze[0],
                    tilt: h.gaze[1],
                }
                .w_h_c()
                .inverse();
                let estimated = match estimate {
                    Some((w_h_e, k1, correction)) => self
                        .e_g
                        .iter()
                        .map(|g| {
                            let camera = self.rig.corrected_by(correction).camera(side);
                            vservo_vision::model::project_led(&camera, &c_h_w, &w_h_e, k1, g)
                                .map(|p| [p.x, p.y])
                        })
                        .collect(),
                    None => vec![None; LED_COUNT],
                };
                let detected = latest.leds[k]
                    .as_ref()
                    .and_then(|b| codec::decode::<LedMeasurement>(&b.to_bytes()).ok())
                    .map_or(vec![None; LED_COUNT], |m| m.leds.to_vec());
                Some(CameraOverlay {
                    side,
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
