//! The vision service: the autonomous initialisation (through the sim's
//! capture queryable), then per frame the LEDs of each image, associated with
//! the LEDs the latest estimate predicts, and the target markers.

use std::time::Duration;

use anyhow::{Context, Result};
use image::RgbImage;
use nalgebra::{Isometry3, Point3, Translation3};
use vservo_bus::zenoh::Session;
use vservo_bus::{Inbox, Incoming, dropped, put, query_blocking};
use vservo_geometry::so3;
use vservo_model::{Camera, Gaze, LED_COUNT, RobotModel, StereoRig};
use vservo_schemas::CameraSide;
use vservo_schemas::codec::{decode_image, decode_pair};
use vservo_schemas::keys::{Capture, TaskKeys, Topic};
use vservo_schemas::messages::*;

use statrs::distribution::{ChiSquared, ContinuousCDF};

use crate::{
    Candidate, Detector, GripperBelief, Initialisation, Matcher, ObjectTracker, Roi, StereoSource,
    initialise, project_led,
};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Vision;
/// Margin of the LED region of interest around the predictions (px).
const ROI_MARGIN_PX: f64 = 30.0;

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

/// The initialisation's images, one capture query per frame.
struct Captures {
    session: Session,
    key: Topic<Capture>,
    images: [RgbImage; 2],
    gaze: [f64; 2],
    failure: Option<anyhow::Error>,
}

impl Captures {
    fn capture_with(&mut self, gaze: Option<[f64; 2]>, lit: [bool; LED_COUNT]) -> Result<()> {
        let bytes = query_blocking(
            &self.session,
            &self.key,
            &CaptureRequest { gaze, lit },
            Duration::from_secs(10),
        )?;
        for (k, (header, rgb)) in decode_pair(&bytes)?.into_iter().enumerate() {
            self.images[k] = RgbImage::from_raw(header.width, header.height, rgb.to_vec())
                .context("capture image size")?;
            self.gaze = header.gaze;
        }
        Ok(())
    }
}

impl StereoSource for Captures {
    fn capture(&mut self, gaze: Gaze, lit: [bool; LED_COUNT]) -> [&RgbImage; 2] {
        if self.failure.is_none()
            && let Err(e) = self.capture_with(Some([gaze.pan, gaze.tilt]), lit)
        {
            self.failure = Some(e);
        }
        [&self.images[0], &self.images[1]]
    }
}

/// Runs the initialisation where the head looks now; no scan, so a gripper
/// out of view is left to the kinematics and the prior hand-eye transform.
/// The target is first seen in the start view, before the head turns to the
/// gripper (which may then hide a marker).
fn initialisation(
    session: Session,
    keys: &TaskKeys,
    rig: StereoRig,
    e_g: [Point3<f64>; LED_COUNT],
    tracker: &mut ObjectTracker,
) -> Result<InitResult> {
    let mut source = Captures {
        session,
        key: keys.capture(),
        images: [RgbImage::new(1, 1), RgbImage::new(1, 1)],
        gaze: [0.0; 2],
        failure: None,
    };
    source.capture_with(None, [false; LED_COUNT])?;
    let start = Gaze {
        pan: source.gaze[0],
        tilt: source.gaze[1],
    };
    let start_images = source.images.clone();
    let outcome = initialise(&mut source, &rig, &e_g, start, false);
    if let Some(e) = source.failure.take() {
        return Err(e.context("the initialisation's capture failed"));
    }
    // The arm holds still through the initialisation, so the gripper it
    // finds is where it was in the start view.
    let gripper = outcome.as_ref().ok().map(|init| GripperBelief {
        w_h_e: init.w_h_e,
        k1: init.k1,
    });
    tracker.observe(
        [&start_images[0], &start_images[1]],
        &rig.cameras(),
        &start.w_h_c(),
        gripper.as_ref(),
    );
    Ok(match outcome {
        Ok(init) => found(&init, 0, 0.0, 0, None, "gripper found"),
        Err(e) => InitResult {
            frame: 0,
            t: 0.0,
            gaze: source.gaze,
            found: false,
            w_h_e: None,
            k1: None,
            rms_px: None,
            frames: 0,
            message: e.to_string(),
            epoch: 0,
            camera_correction: None,
            fit_covariance: Vec::new(),
            carried_on: false,
        },
    })
}

/// The initialisation again, mid-task, from where the head looks now: the
/// world holds still while the LEDs are lit one by one. Through the cameras
/// as `correction` (δν, δf) has them, which the estimator then carries on;
/// without, through the calibrated rig, as at the start.
#[allow(clippy::too_many_arguments)]
fn reinitialisation(
    session: Session,
    keys: &TaskKeys,
    rig: StereoRig,
    e_g: [Point3<f64>; LED_COUNT],
    correction: Option<(f64, f64)>,
    gaze: [f64; 2],
    frame: u64,
    t: f64,
    epoch: u32,
) -> Result<Result<InitResult, String>> {
    let rig = correction.map_or(rig, |c| rig.corrected_by(c));
    let mut source = Captures {
        session,
        key: keys.capture(),
        images: [RgbImage::new(1, 1), RgbImage::new(1, 1)],
        gaze,
        failure: None,
    };
    let start = Gaze {
        pan: gaze[0],
        tilt: gaze[1],
    };
    let outcome = initialise(&mut source, &rig, &e_g, start, false);
    if let Some(e) = source.failure.take() {
        return Err(e.context("the re-initialisation's capture failed"));
    }
    Ok(outcome
        .map(|init| {
            let what = format!("gripper found again at frame {frame}");
            found(&init, frame, t, epoch, correction, &what)
        })
        .map_err(|e| e.to_string()))
}

/// The message of an initialisation that found the gripper.
fn found(
    init: &Initialisation,
    frame: u64,
    t: f64,
    epoch: u32,
    correction: Option<(f64, f64)>,
    what: &str,
) -> InitResult {
    InitResult {
        frame,
        t,
        gaze: [init.gaze.pan, init.gaze.tilt],
        found: true,
        w_h_e: Some(Pose::from(&init.w_h_e)),
        k1: Some(init.k1),
        rms_px: Some(init.rms_px),
        frames: init.frames,
        message: format!("{what}; eq. 5 fit {:.3} px RMS", init.rms_px),
        epoch,
        camera_correction: correction.map(|(v, f)| [v, f]),
        fit_covariance: init
            .covariance
            .map(|c| InitResult::fit_covariance_of(&c))
            .unwrap_or_default(),
        carried_on: false,
    }
}

/// When to run the initialisation again: the gripper should be in view but
/// a camera does not find it, the task's checks doubt the estimate, or the
/// gripper comes into both cameras' view for the first time.
#[derive(Debug, Clone, Default)]
struct Recovery {
    /// Frames in a row that a camera found fewer than 3 LEDs where the
    /// prediction has both cameras measure `EXPECTED_LEDS` (`Camera::leds_seen`).
    unseen: u32,
    /// Both cameras see at least 3 LEDs this frame.
    in_view: bool,
    /// Statuses in a row that carried a doubt.
    doubted: u32,
    /// The last status found the filter steady in stereo.
    steady: bool,
    /// No attempt before this frame; the wait doubles after each failure
    /// (0 before the first attempt).
    next_frame: u64,
    wait: u64,
    found_once: bool,
}

/// Why the gripper is looked for again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Cause {
    /// The cameras lost it: the cameras' corrections still hold.
    Lost,
    /// The task's checks doubt the estimate, its corrections too.
    Doubted,
    /// No initialisation has found the gripper, and both cameras now see
    /// LEDs where the kinematics through the uncalibrated hand-eye prior
    /// put them: identified by lighting them one by one, not by that
    /// prediction (a first stereo update on LEDs matched to it took K1
    /// through 0: campaign seed 271828's s0012 and s0029), and afresh, as
    /// at the start: keeping the corrections learnt through the prior
    /// before, seed 777's s0040 converged 5.4 mm truly off.
    FirstSight,
}

/// LEDs the prediction must have each camera measure for fewer than 3
/// found to mean a lost gripper: one spare, for an LED at the edge of its
/// cone or of the body's shade. Seed 99's s0122: at its goal the left camera
/// saw the LED pattern edge on, two LEDs in reach where the prediction had
/// three; each seek restarted the filter, and one camera could never carry it.
const EXPECTED_LEDS: usize = 4;

/// Frames of a missing gripper, or of doubt, before re-initialising.
const UNSEEN_FRAMES: u32 = 5;
const DOUBTED_FRAMES: u32 = 10;
/// The first wait after an attempt (frames), and the longest.
const RETRY_FRAMES: u64 = 25;
const MAX_RETRY_FRAMES: u64 = 200;

impl Recovery {
    fn observe(&mut self, expected: [usize; 2], found: [usize; 2]) {
        let expected = expected.iter().all(|&n| n >= EXPECTED_LEDS);
        self.unseen = if expected && found.iter().any(|&n| n < 3) {
            self.unseen + 1
        } else {
            0
        };
        self.in_view = found.iter().all(|&n| n >= 3);
    }

    /// Whether to re-initialise at `frame`, and why. EOL keeps the
    /// hand-eye transform of its first successful initialisation.
    fn due(&self, frame: u64, controller: Controller) -> Option<Cause> {
        if controller == Controller::Eol && self.found_once {
            return None;
        }
        // A doubt waits `RETRY_FRAMES` after the last attempt, not the
        // doubled wait: the checks see what a camera's view does not (a task
        // stalled on one camera's view of the gripper whose other camera saw
        // its LEDs but matched none to the uncalibrated prediction, seed
        // 20261215's s0118, waited 8 s for the next attempt).
        let last_attempt = self.next_frame - self.wait;
        let retried = self.wait == 0 || frame >= last_attempt.saturating_add(RETRY_FRAMES);
        if self.doubted >= DOUBTED_FRAMES && retried {
            return Some(Cause::Doubted);
        }
        // Every wait is RETRY_FRAMES at least, so a doubt was judged above.
        if frame < self.next_frame {
            return None;
        }
        if !self.found_once && self.in_view {
            Some(Cause::FirstSight)
        } else {
            (self.unseen >= UNSEEN_FRAMES).then_some(Cause::Lost)
        }
    }

    fn attempted(&mut self, frame: u64, found: bool) {
        self.wait = match found {
            true => RETRY_FRAMES,
            false => (self.wait * 2).clamp(RETRY_FRAMES, MAX_RETRY_FRAMES),
        };
        self.next_frame = frame.saturating_add(self.wait);
        self.found_once |= found;
        self.unseen = 0;
        self.doubted = 0;
    }
}

/// Where the LEDs should be: a pose and scale, with the velocity to carry
/// it to the image's time.
#[derive(Clone, Copy)]
struct Prediction {
    frame: Option<u64>,
    t: f64,
    w_h_e: Isometry3<f64>,
    velocity: Twist,
    k1: f64,
    /// The estimate's covariance of (ᵂp_E, ᵂθ_E, K1); none for an
    /// initialisation's.
    covariance: Option<PoseScaleCovariance>,
}

/// The share of re-initialisations of a gripper where the estimate has it
/// that are taken for one: the χ² quantile its distance is held to.
const AGREEMENT_COVERAGE: f64 = 0.99;

impl Prediction {
    /// Where an initialisation found the gripper, held still.
    fn of_init(init: &InitResult, frame: Option<u64>) -> Option<Prediction> {
        init.w_h_e
            .and_then(|p| p.isometry())
            .map(|w_h_e| Prediction {
                frame,
                t: init.t,
                w_h_e,
                velocity: Twist::default(),
                k1: init.k1.unwrap_or(1.0),
                covariance: None,
            })
    }

    /// Whether a re-initialisation found the gripper where this prediction
    /// has it: their difference in (ᵂp_E, ᵂθ_E, K1) inside the χ² quantile
    /// of `AGREEMENT_COVERAGE` under both covariances. The pose held still
    /// through the re-initialisation, at the time of its frame.
    fn agrees_with(&self, init: &InitResult) -> bool {
        let (Some(p), Some(fit), Some(k1)) = (self.covariance, init.fit_covariance(), init.k1)
        else {
            return false;
        };
        let Some(w_h_e) = init.w_h_e.and_then(|p| p.isometry()) else {
            return false;
        };
        let here = self.at(init.t);
        let dp = w_h_e.translation.vector - here.translation.vector;
        let dtheta = so3::log(&(w_h_e.rotation * here.rotation.inverse()));
        let d = nalgebra::SVector::<f64, 7>::from_iterator(
            dp.iter()
                .chain(dtheta.iter())
                .copied()
                .chain([k1 - self.k1]),
        );
        let bound = ChiSquared::new(7.0)
            .expect("7 degrees of freedom")
            .inverse_cdf(AGREEMENT_COVERAGE);
        (p + fit)
            .try_inverse()
            .is_some_and(|s| (d.transpose() * s * d)[0] <= bound)
    }

    fn at(&self, t: f64) -> Isometry3<f64> {
        let dt = (t - self.t).clamp(0.0, 0.5);
        let v = nalgebra::Vector3::from(self.velocity.v) * dt;
        let w = nalgebra::Vector3::from(self.velocity.omega) * dt;
        Isometry3::from_parts(
            Translation3::from(self.w_h_e.translation.vector + v),
            so3::exp(&w) * self.w_h_e.rotation,
        )
    }
}

struct Frame {
    header: Option<ImageHeader>,
    image: RgbImage,
}

/// Per-frame detection: the cameras as believed, the detectors and the
/// frame's images.
struct Detection {
    cams: [Camera; 2],
    e_g: [nalgebra::Point3<f64>; LED_COUNT],
    detector: Detector,
    matcher: Matcher,
    tracker: ObjectTracker,
    found: Vec<Candidate>,
    frames: [Frame; 2],
    /// The newest frame of any image taken, which bounds a judgement's.
    newest: Option<u64>,
    /// The last frame published, which bounds an image's.
    published: Option<u64>,
    /// Each camera's LEDs of the last frame; the head moves by a few pixels
    /// a frame at most, well inside the matcher's gate.
    last: [Leds; 2],
    /// LEDs the prediction had each camera measure in the last measurement.
    expected: [usize; 2],
    epoch: u32,
}

type Leds = [Option<[f64; 2]>; LED_COUNT];

impl Detection {
    /// Detects in the region around `predicted` and associates.
    fn associate(&mut self, k: usize, predicted: &Leds) -> Leds {
        let mut leds = [None; LED_COUNT];
        let (w, h) = self.frames[k].image.dimensions();
        if let Some(roi) = Roi::around(predicted.iter().flatten().copied(), ROI_MARGIN_PX, w, h) {
            self.detector
                .detect(&self.frames[k].image, Some(roi), &mut self.found);
            // An LED cut by the frame's edge is associated, so nothing else
            // takes its place, but not measured: its centre is pulled inwards
            // (seed 314's s0000: LED 1 a pixel from the top of the left
            // image for 5 s, and δf walked 0.05 to explain it, 10 σ).
            for a in self.matcher.associate(predicted, &self.found) {
                let c = self.found[a.candidate];
                leds[a.led] = (!c.at_edge).then_some([c.x, c.y]);
            }
        }
        leds
    }

    /// The LEDs of camera `k`, where the estimate predicts them, or where
    /// this camera last saw them when that finds more: the measurement (and
    /// the supervisor's e_T) must not depend on the estimator staying right,
    /// nor on its model fitting the images. ECL's rigid, unscaled LED model
    /// predicts a pattern off by the calibration's scale, beyond the
    /// matcher's tolerance: against its prediction alone it kept 3 of the 6
    /// LEDs each camera saw.
    fn leds(&mut self, k: usize, prediction: Option<&Prediction>) -> LedMeasurement {
        let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Detect);
        let header = self.frames[k].header.clone().expect("a complete frame");
        let w_h_c = Gaze {
            pan: header.gaze[0],
            tilt: header.gaze[1],
        }
        .w_h_c();
        let mut leds = [None; LED_COUNT];
        self.found.clear();
        if let Some(p) = prediction {
            let w_h_e = p.at(header.t);
            let c_h_w = w_h_c.inverse();
            let predicted: Leds = std::array::from_fn(|i| {
                project_led(&self.cams[k], &c_h_w, &w_h_e, p.k1, &self.e_g[i])
                    .filter(|uv| self.cams[k].intrinsics.contains(uv))
                    .map(|uv| [uv.x, uv.y])
            });
            self.expected[k] = self.cams[k]
                .leds_seen(&w_h_c, &self.e_g, &w_h_e, p.k1)
                .iter()
                .filter(|&&s| s)
                .count();
            leds = self.associate(k, &predicted);
        } else {
            self.expected[k] = 0;
        }
        let seen = |l: &Leds| l.iter().flatten().count();
        let last = self.last[k];
        let mut candidates = self.found.len();
        if seen(&last) >= 3 && seen(&leds) < seen(&last) {
            self.found.clear();
            let tracked = self.associate(k, &last);
            if seen(&leds) < 3 || seen(&tracked) > seen(&leds) {
                (leds, candidates) = (tracked, self.found.len());
            }
        }
        self.last[k] = leds;
        LedMeasurement {
            frame: header.frame,
            t: header.t,
            side: header.side,
            gaze: header.gaze,
            leds,
            candidates,
            epoch: self.epoch,
        }
    }

    /// `prediction`: where the gripper is, which may shade a marker.
    fn object(&mut self, prediction: Option<&Prediction>) -> ObjectObservation {
        let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Detect);
        let header = self.frames[0].header.clone().expect("a complete frame");
        let w_h_c = Gaze {
            pan: header.gaze[0],
            tilt: header.gaze[1],
        }
        .w_h_c();
        let view = self.tracker.observe(
            [&self.frames[0].image, &self.frames[1].image],
            &self.cams,
            &w_h_c,
            prediction
                .map(|p| GripperBelief {
                    w_h_e: p.at(header.t),
                    k1: p.k1,
                })
                .as_ref(),
        );
        ObjectObservation {
            frame: header.frame,
            t: header.t,
            a: view.a.map(Into::into),
            b: view.b.map(Into::into),
            w_h_o: view.w_h_o.as_ref().map(Pose::from),
            gaze: header.gaze,
            view_gaze_rad: view.view_gaze_rad,
        }
    }

    /// Takes an image into its side's buffer, reusing the allocation.
    fn take_image(&mut self, msg: &Incoming) {
        match decode_image(&msg.bytes()) {
            Ok((header, _)) if !in_frame_window(self.published, header.frame) => dropped(
                &msg.key,
                &format!("an image of frame {}, far ahead", header.frame),
            ),
            Ok((header, rgb)) => {
                let k = header.side as usize;
                let slot = &mut self.frames[k];
                if slot.image.dimensions() != (header.width, header.height) {
                    slot.image = RgbImage::new(header.width, header.height);
                }
                slot.image.copy_from_slice(rgb);
                self.newest = self.newest.max(Some(header.frame));
                slot.header = Some(header);
            }
            Err(e) => dropped(&msg.key, &e),
        }
    }

    /// The frame whose two images are in, if they match.
    fn complete(&self) -> Option<(u64, f64)> {
        match (&self.frames[0].header, &self.frames[1].header) {
            (Some(l), Some(r)) if l.frame == r.frame => Some((l.frame, l.t)),
            _ => None,
        }
    }
}

/// What vision makes of a message.
// Moved once a frame: boxing the large variants would allocate per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Step {
    /// Nothing to publish yet.
    Wait,
    /// A frame's LEDs, left and right, and its target observation.
    Frame([LedMeasurement; 2], ObjectObservation),
    /// The gripper must be sought again before this frame is published:
    /// run the initialisation as asked, and hand its outcome to `sought`.
    Seek(Seek),
}

/// A re-initialisation to run, from where the head looks at `frame`.
#[derive(Debug)]
pub struct Seek {
    pub frame: u64,
    pub t: f64,
    pub gaze: [f64; 2],
    pub epoch: u32,
    /// The cameras' corrections (δν, δf) it keeps, when the cameras lost
    /// the gripper; none when the task's checks doubted the estimate or
    /// the cameras first see it.
    pub kept: Option<(f64, f64)>,
    leds: [LedMeasurement; 2],
}

/// The vision service's logic for one task, a plain struct fed by the bus:
/// images and estimates in, each frame's LEDs and target out. Tested
/// without Zenoh.
pub struct Vision {
    id: String,
    controller: Controller,
    lockstep: bool,
    keys: TaskKeys,
    rig: StereoRig,
    detection: Detection,
    recovery: Recovery,
    prediction: Option<Prediction>,
    first_frame: Option<u64>,
    /// The newest frame the task's checks have judged (its status).
    judged_through: Option<u64>,
    /// The cameras' corrections (δν, δf) the latest estimate believes.
    correction: (f64, f64),
}

impl Vision {
    /// The task's vision after its initialisation `init`, the target
    /// tracked from the start view by `tracker`.
    pub fn new(
        spec: &TaskSpec,
        model: &RobotModel,
        tracker: ObjectTracker,
        init: &InitResult,
    ) -> Vision {
        Vision {
            id: spec.id.clone(),
            controller: spec.controller,
            lockstep: spec.clock == Clock::Lockstep,
            keys: TaskKeys::new(&spec.id),
            rig: model.rig,
            detection: Detection {
                cams: model.rig.cameras(),
                e_g: model.e_g,
                detector: Detector::default(),
                matcher: Matcher::default(),
                tracker,
                found: Vec::with_capacity(64),
                frames: [0, 1].map(|_| Frame {
                    header: None,
                    image: RgbImage::new(1, 1),
                }),
                newest: None,
                published: None,
                last: [[None; LED_COUNT]; 2],
                expected: [0; 2],
                epoch: 0,
            },
            recovery: Recovery {
                found_once: init.found,
                ..Recovery::default()
            },
            prediction: Prediction::of_init(init, None),
            first_frame: None,
            judged_through: None,
            correction: (0.0, 0.0),
        }
    }

    pub fn on(&mut self, msg: &Incoming) -> Step {
        let keys = &self.keys;
        if msg.key == keys.estimate() {
            match msg.decode::<Estimate>() {
                Ok(e) => match e.w_h_e.isometry() {
                    Some(w_h_e) => {
                        // The LEDs and the target are seen through the
                        // verge and focal length the estimator believes.
                        self.correction = e.camera_correction();
                        self.detection.cams = self.rig.corrected_by(self.correction).cameras();
                        self.prediction = Some(Prediction {
                            frame: Some(e.frame),
                            t: e.t,
                            w_h_e,
                            velocity: e.velocity,
                            k1: e.k1.unwrap_or(1.0),
                            covariance: e.pose_scale_covariance(),
                        })
                    }
                    None => dropped(&msg.key, &"an estimate with a degenerate pose"),
                },
                Err(e) => dropped(&msg.key, &e),
            }
        } else if msg.key == keys.image(CameraSide::Left)
            || msg.key == keys.image(CameraSide::Right)
        {
            self.detection.take_image(msg);
        } else if msg.key == keys.status() {
            match msg.decode::<Status>() {
                Ok(st) if !st.judges_a_frame_near(self.detection.newest) => {
                    dropped(
                        &msg.key,
                        &format!("a status of frame {}, ahead of every image", st.frame),
                    );
                    return Step::Wait;
                }
                Ok(st) if self.judged_through.is_none_or(|f| st.frame > f) => {
                    self.judged_through = Some(st.frame);
                    self.recovery.steady = st.steady;
                    self.recovery.doubted = match st.doubt {
                        Some(_) => self.recovery.doubted + 1,
                        None => 0,
                    }
                }
                Ok(_) => return Step::Wait,
                Err(e) => {
                    dropped(&msg.key, &e);
                    return Step::Wait;
                }
            }
        } else {
            return Step::Wait;
        }
        let Some((frame, _)) = self.detection.complete() else {
            return Step::Wait;
        };
        let first = *self.first_frame.get_or_insert(frame);
        // In lockstep the previous frame's estimate and its judgement come
        // first, so every run associates against the same prediction and
        // seeks the gripper again at the same frame.
        let predicted_through = self.prediction.and_then(|p| p.frame);
        let behind = |through: Option<u64>| through.is_none_or(|f| f.saturating_add(1) < frame);
        if self.lockstep
            && frame > first
            && (behind(predicted_through) || behind(self.judged_through))
        {
            return Step::Wait;
        }
        let leds = [0, 1].map(|k| self.detection.leds(k, self.prediction.as_ref()));
        let seen = leds.each_ref().map(|m| m.leds.iter().flatten().count());
        self.recovery.observe(self.detection.expected, seen);
        match self.recovery.due(frame, self.controller) {
            Some(cause) => {
                tracing::info!(
                    task = %self.id,
                    frame,
                    ?cause,
                    expected = ?self.detection.expected,
                    found = ?seen,
                    "seeking the gripper again"
                );
                Step::Seek(Seek {
                    frame,
                    t: leds[0].t,
                    gaze: leds[0].gaze,
                    epoch: self.detection.epoch + 1,
                    kept: (cause == Cause::Lost).then_some(self.correction),
                    leds,
                })
            }
            None => self.publish(leds),
        }
    }

    /// The outcome of the initialisation `seek` asked for: its result to
    /// publish when it found the gripper, and the frame, measured again
    /// from what it found.
    pub fn sought(
        &mut self,
        seek: Seek,
        outcome: Result<InitResult, String>,
    ) -> (Option<InitResult>, Step) {
        // A gripper lost and found where a steady estimate had it: the
        // cameras only lost sight of its LEDs (turned from one at a goal,
        // seed 4242's s0153), and a restart would throw away the stereo
        // history that lets the other camera carry the estimate on. It is
        // no news: the next attempt waits as after a search that found
        // nothing (the wait doubles, 25 to 200 frames). A young
        // filter's covariance agrees with anything, and its restart costs
        // little (20261215's s0162: K1 2.19 from a 1.5 px fit, restarted at
        // 1.48 a second in, converges 3.5 mm off; carried on, 6.4 mm).
        let carried_on = match &outcome {
            Ok(init) => {
                seek.kept.is_some()
                    && self.recovery.found_once
                    && self.recovery.steady
                    && self.prediction.is_some_and(|p| p.agrees_with(init))
            }
            Err(_) => false,
        };
        self.recovery
            .attempted(seek.frame, outcome.is_ok() && !carried_on);
        match outcome {
            Ok(init) if carried_on => {
                self.detection.last = [[None; LED_COUNT]; 2];
                let leds = [0, 1].map(|k| self.detection.leds(k, self.prediction.as_ref()));
                let init = InitResult {
                    epoch: self.detection.epoch,
                    carried_on: true,
                    message: format!("{}, where the estimate had it: it carries on", init.message),
                    ..init
                };
                (Some(init), self.publish(leds))
            }
            Ok(init) => {
                self.detection.epoch = seek.epoch;
                self.correction = seek.kept.unwrap_or_default();
                self.detection.cams = self.rig.corrected_by(self.correction).cameras();
                self.detection.last = [[None; LED_COUNT]; 2];
                self.prediction = Prediction::of_init(&init, Some(seek.frame));
                let leds = [0, 1].map(|k| self.detection.leds(k, self.prediction.as_ref()));
                (Some(init), self.publish(leds))
            }
            Err(why) => {
                tracing::info!(task = %self.id, frame = seek.frame, "re-initialisation found nothing: {why}");
                (None, self.publish(seek.leds))
            }
        }
    }

    fn publish(&mut self, leds: [LedMeasurement; 2]) -> Step {
        let object = self.detection.object(self.prediction.as_ref());
        self.detection.published = Some(object.frame);
        for f in &mut self.detection.frames {
            f.header = None;
        }
        Step::Frame(leds, object)
    }
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let model = RobotModel::of_task(&spec).context("the task's calibration")?;
    let (rig, e_g) = (model.rig, model.e_g);
    let mut inbox = Inbox::listen(
        &session,
        &keys,
        NAME,
        &[
            &keys.start(),
            &keys.image(CameraSide::Left),
            &keys.image(CameraSide::Right),
            &keys.estimate(),
            &keys.status(),
            &keys.cancel(),
        ],
    )
    .await?;

    // Everyone is listening once the supervisor says start.
    loop {
        let Some(msg) = inbox.recv().await else {
            return Ok(());
        };
        if msg.ends_task(&keys) {
            return Ok(());
        }
        if msg.key == keys.start() {
            break;
        }
    }

    let (init, tracker) = {
        let (session, keys) = (session.clone(), keys.clone());
        tokio::task::spawn_blocking(move || {
            let mut tracker = ObjectTracker::for_leds(e_g);
            initialisation(session, &keys, rig, e_g, &mut tracker).map(|init| (init, tracker))
        })
        .await??
    };
    tracing::info!(task = %spec.id, found = init.found, "{}", init.message);
    put(&session, &keys.init(), &init).await?;

    let mut vision = Vision::new(&spec, &model, tracker, &init);
    loop {
        // Not `next_of_task`: the task's statuses carry its checks' doubts.
        let Some(msg) = inbox.recv().await else {
            return Ok(());
        };
        if msg.ends_task(&keys) {
            return Ok(());
        }
        let step = match vision.on(&msg) {
            Step::Seek(seek) => {
                let (s, k) = (session.clone(), keys.clone());
                let (kept, gaze, frame, t, epoch) =
                    (seek.kept, seek.gaze, seek.frame, seek.t, seek.epoch);
                let outcome = tokio::task::spawn_blocking(move || {
                    reinitialisation(s, &k, rig, e_g, kept, gaze, frame, t, epoch)
                })
                .await??;
                let (init, step) = vision.sought(seek, outcome);
                if let Some(init) = init {
                    tracing::info!(task = %spec.id, frame = init.frame, "{}", init.message);
                    put(&session, &keys.init(), &init).await?;
                }
                step
            }
            step => step,
        };
        if let Step::Frame(leds, object) = step {
            for m in leds.iter() {
                put(&session, &keys.leds(m.side), m).await?;
            }
            put(&session, &keys.object(), &object).await?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;
    use vservo_schemas::codec::{encode, encode_image};

    fn spec() -> TaskSpec {
        TaskSpec {
            id: "t1".into(),
            controller: Controller::HybridVerge,
            scenario: vservo_schemas::Preset::Table1.scenario(),
            seed: 1,
            clock: Clock::Lockstep,
            services: vec![NAME],
            recording: None,
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
        }
    }

    /// The gripper 20 mm above the table1 target, in its grasp's turn; the
    /// head looking at marker A.
    fn scene(model: &RobotModel) -> (Isometry3<f64>, Gaze) {
        let target = &spec().scenario.target;
        let a = Point3::from(target.a_w_m);
        let b = a + nalgebra::Vector3::from(target.b_minus_a_m);
        let w_h_o = vservo_model::target::object_frame(&a, &b);
        let w_h_e = Isometry3::translation(0.0, -0.02, 0.0) * w_h_o * model.e_h_g.inverse();
        (w_h_e, Gaze::looking_at(&a))
    }

    /// An image of the LEDs `lit` where the believed camera `side` sees
    /// them: red Gaussian spots on black, at sub-pixel centres.
    fn image(
        frame: u64,
        side: CameraSide,
        w_h_e: &Isometry3<f64>,
        gaze: Gaze,
        lit: [bool; LED_COUNT],
    ) -> (Incoming, [Point2<f64>; LED_COUNT]) {
        let model = RobotModel::of_task(&spec()).unwrap();
        let cam = model.rig.camera(side);
        let uv = model
            .e_g
            .map(|e| cam.project_w(&gaze.w_h_c(), &(w_h_e * e)).unwrap());
        let (w, h) = (cam.intrinsics.width, cam.intrinsics.height);
        let mut img = RgbImage::new(w, h);
        for (p, _) in uv.iter().zip(lit).filter(|(_, on)| *on) {
            for y in (p.y as u32).saturating_sub(4)..(p.y as u32 + 5).min(h) {
                for x in (p.x as u32).saturating_sub(4)..(p.x as u32 + 5).min(w) {
                    let r2 = (x as f64 - p.x).powi(2) + (y as f64 - p.y).powi(2);
                    let v = (255.0 * (-r2 / (2.0 * 1.3f64.powi(2))).exp()) as u8;
                    let px = img.get_pixel_mut(x, y);
                    px.0[0] = px.0[0].max(v);
                }
            }
        }
        let header = ImageHeader {
            frame,
            t: frame as f64 * vservo_model::FRAME_DT_S,
            side,
            width: w,
            height: h,
            gaze: [gaze.pan, gaze.tilt],
            lit: [true; LED_COUNT],
        };
        let mut bytes = Vec::new();
        encode_image(&header, img.as_raw(), &mut bytes);
        let msg = Incoming {
            key: TaskKeys::new("t1").image(side).into(),
            payload: bytes.into(),
        };
        (msg, uv)
    }

    fn estimate(frame: u64, w_h_e: &Isometry3<f64>) -> Incoming {
        let e = Estimate {
            frame,
            t: frame as f64 * vservo_model::FRAME_DT_S,
            controller: Controller::HybridVerge,
            w_h_e: Pose::from(w_h_e),
            velocity: Twist::default(),
            b_h_w: Pose::from(&Isometry3::identity()),
            k1: Some(1.0),
            verge_correction_rad: Some(0.0),
            focal_correction: Some(0.0),
            covariance: Vec::new(),
            gating: Gating::Stereo,
            leds_used: [6, 6],
            iterations: 1,
            nis: 20.0,
            dof: 24,
        };
        Incoming {
            key: TaskKeys::new("t1").estimate().into(),
            payload: encode(&e).into(),
        }
    }

    /// The supervisor's judgement of `frame`, doubting it or not.
    fn status(frame: u64, doubt: Option<&str>) -> Incoming {
        judged(frame, doubt, false)
    }

    /// A judgement that may find the filter steady in stereo.
    fn judged(frame: u64, doubt: Option<&str>, steady: bool) -> Incoming {
        let st = Status {
            doubt: doubt.map(String::from),
            steady,
            settled: steady,
            ..Status::unmeasured(frame, frame as f64 * vservo_model::FRAME_DT_S, "a test's")
        };
        Incoming {
            key: TaskKeys::new("t1").status().into(),
            payload: encode(&st).into(),
        }
    }

    fn vision(w_h_e: &Isometry3<f64>) -> Vision {
        let model = RobotModel::of_task(&spec()).unwrap();
        let init = InitResult {
            frame: 0,
            t: 0.0,
            gaze: [0.0; 2],
            found: true,
            w_h_e: Some(Pose::from(w_h_e)),
            k1: Some(1.0),
            rms_px: Some(0.1),
            frames: 7,
            message: "gripper found".into(),
            epoch: 0,
            camera_correction: None,
            fit_covariance: Vec::new(),
            carried_on: false,
        };
        Vision::new(&spec(), &model, ObjectTracker::for_leds(model.e_g), &init)
    }

    #[test]
    fn a_doubt_retries_25_frames_after_the_last_attempt_however_long_the_wait_has_grown() {
        let mut r = Recovery::default();
        // Four attempts that found nothing: the wait has doubled to 200 frames.
        for frame in [0, 25, 75, 175] {
            r.attempted(frame, false);
        }
        assert_eq!(r.next_frame, 375);
        r.unseen = UNSEEN_FRAMES;
        assert_eq!(
            r.due(374, Controller::HybridVerge),
            None,
            "a lost gripper waits"
        );
        assert_eq!(r.due(375, Controller::HybridVerge), Some(Cause::Lost));
        r.doubted = DOUBTED_FRAMES;
        assert_eq!(r.due(199, Controller::HybridVerge), None);
        assert_eq!(r.due(200, Controller::HybridVerge), Some(Cause::Doubted));
        // EOL keeps the hand-eye transform it found.
        r.attempted(200, true);
        r.doubted = DOUBTED_FRAMES;
        assert_eq!(r.due(400, Controller::Eol), None);
    }

    #[test]
    fn a_frame_of_two_images_gives_each_camera_its_leds_by_identity() {
        let model = RobotModel::of_task(&spec()).unwrap();
        let (w_h_e, gaze) = scene(&model);
        let mut v = vision(&w_h_e);
        let (left, uv_l) = image(1, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]);
        let (right, uv_r) = image(1, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]);
        assert!(
            matches!(v.on(&left), Step::Wait),
            "a frame waits for both images"
        );
        let garbage = Incoming {
            key: TaskKeys::new("t1").image(CameraSide::Right).into(),
            payload: b"not an image".to_vec().into(),
        };
        assert!(matches!(v.on(&garbage), Step::Wait));
        let Step::Frame(leds, object) = v.on(&right) else {
            panic!("frame 1 completes")
        };
        for (m, uv) in leds.iter().zip([uv_l, uv_r]) {
            assert_eq!((m.frame, m.candidates), (1, LED_COUNT));
            for (i, (seen, drawn)) in m.leds.iter().zip(uv).enumerate() {
                let seen = seen.unwrap_or_else(|| panic!("{:?} LED {i} unseen", m.side));
                let off = (Point2::from(seen) - drawn).norm();
                assert!(off < 0.2, "{:?} LED {i}: {off} px off", m.side);
            }
        }
        assert_eq!(object.frame, 1);
        assert!(object.w_h_o.is_none(), "no markers drawn");
        // In lockstep, frame 2 waits for frame 1's estimate and status
        // before it is measured, in whichever order they come.
        let (left, _) = image(2, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]);
        let (right, _) = image(2, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]);
        assert!(matches!(v.on(&left), Step::Wait));
        assert!(matches!(v.on(&right), Step::Wait));
        assert!(matches!(v.on(&estimate(1, &w_h_e)), Step::Wait));
        assert!(matches!(v.on(&status(1, None)), Step::Frame(..)));
        let (left, _) = image(3, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]);
        let (right, _) = image(3, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]);
        v.on(&status(2, None));
        v.on(&left);
        assert!(matches!(v.on(&right), Step::Wait));
        assert!(matches!(v.on(&estimate(2, &w_h_e)), Step::Frame(..)));
        // A peer's judgement of the last frame there can be overflows nothing.
        let last = Incoming {
            key: TaskKeys::new("t1").status().into(),
            payload: encode(&Status::unmeasured(u64::MAX, 0.0, "a peer's")).into(),
        };
        assert!(matches!(v.on(&last), Step::Wait));
        let (left, _) = image(4, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]);
        let (right, _) = image(4, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]);
        v.on(&left);
        v.on(&right);
        // Nor is it kept as a judgement: frame 4 waits for frame 3's.
        assert!(matches!(v.on(&estimate(3, &w_h_e)), Step::Wait));
        assert!(matches!(v.on(&judged(3, None, false)), Step::Frame(..)));
        // Images of that frame do not vouch for such a status either:
        // frame 5 waits for frame 4's judgement.
        for side in [CameraSide::Left, CameraSide::Right] {
            let (far, _) = image(u64::MAX, side, &w_h_e, gaze, [true; LED_COUNT]);
            assert!(matches!(v.on(&far), Step::Wait));
        }
        assert!(matches!(v.on(&last), Step::Wait));
        let (left, _) = image(5, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]);
        let (right, _) = image(5, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]);
        v.on(&left);
        v.on(&right);
        assert!(matches!(v.on(&estimate(4, &w_h_e)), Step::Wait));
        assert!(matches!(v.on(&judged(4, None, false)), Step::Frame(..)));
    }

    /// The task's checks doubting the estimate for `DOUBTED_FRAMES` statuses
    /// send vision to seek the gripper afresh, dropping the cameras'
    /// corrections, which the doubt takes in too. Statuses once reached
    /// vision only in its unit tests: the service's inbox dropped them.
    #[test]
    fn a_doubted_estimate_is_sought_afresh_without_the_cameras() {
        let model = RobotModel::of_task(&spec()).unwrap();
        let (w_h_e, gaze) = scene(&model);
        let mut v = vision(&w_h_e);
        let doubt = Some("the focal-length correction has strayed");
        let mut seek = None;
        for frame in 1..=DOUBTED_FRAMES as u64 + 1 {
            if frame > 1 {
                v.on(&estimate(frame - 1, &w_h_e));
                v.on(&status(frame - 1, doubt));
            }
            v.on(&image(frame, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]).0);
            match v.on(&image(frame, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]).0) {
                Step::Frame(..) if frame <= DOUBTED_FRAMES as u64 => {}
                Step::Seek(s) => seek = Some(s),
                other => panic!("frame {frame}: {other:?}"),
            }
        }
        let seek = seek.expect("sought once DOUBTED_FRAMES statuses doubted");
        assert_eq!(
            (seek.frame, seek.epoch, seek.kept),
            (DOUBTED_FRAMES as u64 + 1, 1, None)
        );
        // A status replayed, or one that does not decode, counts for nothing.
        let mut w = vision(&w_h_e);
        w.on(&status(1, doubt));
        for _ in 0..DOUBTED_FRAMES {
            w.on(&status(1, doubt));
        }
        w.on(&Incoming {
            key: TaskKeys::new("t1").status().into(),
            payload: b"{\"frame\": 2}".to_vec().into(),
        });
        assert_eq!(w.recovery.doubted, 1);
    }

    #[test]
    fn a_prediction_whose_pattern_is_off_in_scale_does_not_cost_the_leds_last_seen() {
        let model = RobotModel::of_task(&spec()).unwrap();
        let (w_h_e, gaze) = scene(&model);
        let mut v = vision(&w_h_e);
        v.on(&image(1, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]).0);
        let Step::Frame(first, _) =
            v.on(&image(1, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]).0)
        else {
            panic!("frame 1 completes")
        };
        assert!(first.iter().all(|m| m.leds.iter().all(Option::is_some)));
        // An estimate at the right place whose LED model is a quarter too
        // small, as a rigid model of a mis-scaled rig is: alone, its
        // pattern keeps fewer LEDs than the images show.
        let mut shrunk: Estimate = estimate(1, &w_h_e).decode().unwrap();
        shrunk.k1 = Some(0.75);
        let shrunk = Incoming {
            key: TaskKeys::new("t1").estimate().into(),
            payload: encode(&shrunk).into(),
        };
        let mut alone = vision(&w_h_e);
        alone.on(&shrunk);
        alone.on(&status(1, None));
        alone.on(&image(2, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]).0);
        let Step::Frame(predicted, _) =
            alone.on(&image(2, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]).0)
        else {
            panic!("frame 2 completes")
        };
        let found = |m: &[LedMeasurement; 2]| m.each_ref().map(|m| m.leds.iter().flatten().count());
        assert!(
            found(&predicted).iter().any(|&n| n < LED_COUNT),
            "{:?}",
            found(&predicted)
        );
        // Tracked from the last frame, every LED stays, each where it is.
        v.on(&shrunk);
        v.on(&status(1, None));
        v.on(&image(2, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]).0);
        let Step::Frame(tracked, _) =
            v.on(&image(2, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]).0)
        else {
            panic!("frame 2 completes")
        };
        assert_eq!(found(&tracked), [LED_COUNT; 2]);
        for (a, b) in tracked.iter().zip(first.iter()) {
            for (p, q) in a.leds.iter().zip(&b.leds) {
                let (p, q) = (p.unwrap(), q.unwrap());
                assert!(
                    (p[0] - q[0]).hypot(p[1] - q[1]) < 0.01,
                    "{p:?} against {q:?}"
                );
            }
        }
    }

    #[test]
    fn a_camera_that_loses_the_gripper_where_it_should_be_seeks_it_keeping_the_cameras() {
        let model = RobotModel::of_task(&spec()).unwrap();
        let (w_h_e, gaze) = scene(&model);
        let mut v = vision(&w_h_e);
        let mut lit = [true; LED_COUNT];
        lit[..4].fill(false);
        let mut seek = None;
        for frame in 1..=UNSEEN_FRAMES as u64 {
            v.on(&estimate(frame - 1, &w_h_e));
            v.on(&status(frame - 1, None));
            v.on(&image(frame, CameraSide::Left, &w_h_e, gaze, lit).0);
            match v.on(&image(frame, CameraSide::Right, &w_h_e, gaze, [true; LED_COUNT]).0) {
                Step::Frame(leds, _) if frame < UNSEEN_FRAMES as u64 => {
                    assert!(leds[0].leds.iter().flatten().count() < 3);
                }
                Step::Seek(s) => seek = Some(s),
                other => panic!("frame {frame}: {other:?}"),
            }
        }
        let seek = seek.expect("sought after UNSEEN_FRAMES frames");
        assert_eq!(
            (seek.frame, seek.epoch, seek.kept),
            (UNSEEN_FRAMES as u64, 1, Some((0.0, 0.0)))
        );
        // Nothing found: the frame goes out as measured, and the next
        // attempt waits.
        let Step::Frame(leds, _) = v.sought(seek, Err("no LED lit".into())).1 else {
            panic!("the frame is published")
        };
        assert_eq!(leds[0].epoch, 0);
        assert_eq!(
            v.recovery
                .due(UNSEEN_FRAMES as u64 + 1, Controller::HybridVerge),
            None
        );
    }

    /// An initialisation that found nothing leaves the LEDs to the
    /// kinematics' prediction; once both cameras see them, they are
    /// identified by lighting, afresh, and then tracked.
    #[test]
    fn a_gripper_first_seen_by_both_cameras_is_identified_by_lighting() {
        let model = RobotModel::of_task(&spec()).unwrap();
        let (w_h_e, gaze) = scene(&model);
        let nothing = InitResult {
            frame: 0,
            t: 0.0,
            gaze: [0.0; 2],
            found: false,
            w_h_e: None,
            k1: None,
            rms_px: None,
            frames: 0,
            message: "no gripper LEDs were found".into(),
            epoch: 0,
            camera_correction: None,
            fit_covariance: Vec::new(),
            carried_on: false,
        };
        let mut v = Vision::new(
            &spec(),
            &model,
            ObjectTracker::for_leds(model.e_g),
            &nothing,
        );
        let frame_of = |v: &mut Vision, frame: u64, right: [bool; LED_COUNT]| {
            v.on(&estimate(frame - 1, &w_h_e));
            v.on(&status(frame - 1, None));
            v.on(&image(frame, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]).0);
            v.on(&image(frame, CameraSide::Right, &w_h_e, gaze, right).0)
        };
        // One camera alone cannot be identified by eq. 5: the frame goes out.
        assert!(matches!(
            frame_of(&mut v, 1, [false; LED_COUNT]),
            Step::Frame(..)
        ));
        let Step::Seek(seek) = frame_of(&mut v, 2, [true; LED_COUNT]) else {
            panic!("both cameras see the gripper: it is sought")
        };
        // Afresh, as at the start: the corrections learnt through the
        // prior before are not kept.
        assert_eq!((seek.frame, seek.epoch, seek.kept), (2, 1, None));
        let init = InitResult {
            found: true,
            w_h_e: Some(Pose::from(&w_h_e)),
            k1: Some(1.0),
            rms_px: Some(0.1),
            frames: 7,
            epoch: 1,
            ..nothing
        };
        let (published, step) = v.sought(seek, Ok(init));
        assert!(published.is_some());
        let Step::Frame(leds, _) = step else {
            panic!("the frame is published")
        };
        assert_eq!(
            leds.each_ref()
                .map(|m| (m.epoch, m.leds.iter().flatten().count())),
            [(1, 6), (1, 6)]
        );
        // Found once: the next frames are tracked, not sought.
        assert!(matches!(
            frame_of(&mut v, 3, [true; LED_COUNT]),
            Step::Frame(..)
        ));
    }

    /// An estimate of `w_h_e` with a diagonal covariance, `sigma` the σ of
    /// position (m), rotation (rad) and K1.
    fn estimate_within(frame: u64, w_h_e: &Isometry3<f64>, sigma: [f64; 3]) -> Incoming {
        use vservo_schemas::messages::covariance::{DIM, POS, ROT, SCALE};
        let mut e: Estimate = estimate(frame, w_h_e).decode().unwrap();
        e.covariance = vec![0.0; DIM * DIM];
        for i in 0..DIM {
            let s = match i {
                _ if (POS..POS + 3).contains(&i) => sigma[0],
                _ if (ROT..ROT + 3).contains(&i) => sigma[1],
                SCALE => sigma[2],
                _ => 1e-3,
            };
            e.covariance[i * DIM + i] = s * s;
        }
        Incoming {
            key: TaskKeys::new("t1").estimate().into(),
            payload: encode(&e).into(),
        }
    }

    /// A gripper the right camera loses, found again by lighting at `found`
    /// (σ 0.3 mm, 3 mrad, 0.002 on K1): the filter carries on when it is
    /// steady and the find agrees with it, else it restarts from the find.
    #[test]
    fn a_lost_gripper_found_where_a_steady_estimate_has_it_carries_the_filter_on() {
        let model = RobotModel::of_task(&spec()).unwrap();
        let (w_h_e, gaze) = scene(&model);
        let sought = |found: Isometry3<f64>, steady: bool| {
            let mut v = vision(&w_h_e);
            let mut frame = 1;
            let seek = loop {
                v.on(&estimate_within(frame - 1, &w_h_e, [1e-3, 0.01, 0.005]));
                v.on(&judged(frame - 1, None, steady));
                v.on(&image(frame, CameraSide::Left, &w_h_e, gaze, [true; LED_COUNT]).0);
                match v.on(&image(frame, CameraSide::Right, &w_h_e, gaze, [false; LED_COUNT]).0) {
                    Step::Seek(seek) => break seek,
                    _ => frame += 1,
                }
            };
            assert_eq!((seek.frame, seek.epoch), (UNSEEN_FRAMES as u64, 1));
            let fit = PoseScaleCovariance::from_diagonal(
                &nalgebra::SVector::<f64, 7>::from_column_slice(&[
                    9e-8, 9e-8, 9e-8, 9e-6, 9e-6, 9e-6, 4e-6,
                ]),
            );
            let init = InitResult {
                frame: seek.frame,
                t: seek.t,
                gaze: seek.gaze,
                found: true,
                w_h_e: Some(Pose::from(&found)),
                k1: Some(1.0),
                rms_px: Some(0.2),
                frames: 7,
                message: "gripper found again".into(),
                epoch: seek.epoch,
                camera_correction: seek.kept.map(|(v, f)| [v, f]),
                fit_covariance: InitResult::fit_covariance_of(&fit),
                carried_on: false,
            };
            let (published, step) = v.sought(seek, Ok(init));
            let Step::Frame(leds, _) = step else {
                panic!("the frame is published")
            };
            let published = published.expect("a find is published");
            assert_eq!(leds[0].epoch, published.epoch);
            (published.carried_on, published.epoch)
        };
        let near = Isometry3::translation(0.0015, 0.0, 0.0) * w_h_e;
        let far = Isometry3::translation(0.006, 0.0, 0.0) * w_h_e;
        // 1.5 mm, inside σ 1 mm and 0.3 mm: the same filter, the same epoch.
        assert_eq!(sought(near, true), (true, 0));
        // 6 mm is not where the estimate has it: a restart from the find.
        assert_eq!(sought(far, true), (false, 1));
        // A filter not steady may agree with anything: restarted.
        assert_eq!(sought(near, false), (false, 1));
    }

    #[test]
    fn a_lost_gripper_is_sought_keeping_the_cameras_and_a_doubt_without() {
        let mut lost = Recovery::default();
        for _ in 0..UNSEEN_FRAMES {
            assert_eq!(lost.due(10, Controller::HybridVerge), None);
            lost.observe([6, 6], [6, 0]);
        }
        assert_eq!(lost.due(10, Controller::HybridVerge), Some(Cause::Lost));
        // Not while the prediction puts the gripper out of an image.
        let mut outside = Recovery::default();
        for _ in 0..2 * UNSEEN_FRAMES {
            outside.observe([6, 2], [6, 0]);
        }
        assert_eq!(outside.due(10, Controller::HybridVerge), None);
        // A doubt outweighs a loss: the corrections are doubted too.
        lost.doubted = DOUBTED_FRAMES;
        assert_eq!(lost.due(10, Controller::HybridVerge), Some(Cause::Doubted));
        lost.attempted(10, true);
        assert_eq!(lost.due(11, Controller::HybridVerge), None);
    }

    #[test]
    fn prediction_carries_the_pose_forward() {
        let p = Prediction {
            frame: Some(1),
            t: 1.0,
            w_h_e: Isometry3::translation(0.0, 0.0, 0.5),
            velocity: Twist {
                omega: [0.0; 3],
                v: [0.1, 0.0, 0.0],
            },
            k1: 1.0,
            covariance: None,
        };
        let at = p.at(1.04);
        assert!((at.translation.vector.x - 0.004).abs() < 1e-12);
    }
}
