//! The fusion service: per frame, the two cameras' LED measurements and the
//! kinematic pose into the task's estimator (hybrid, ECL or EOL), published on
//! `fusion/estimate`; the same key is a queryable that answers with the
//! latest estimate and its covariance.

use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use nalgebra::{Isometry3, Point2};
use vservo_bus::zenoh::{Session, Wait};
use vservo_bus::{Inbox, Incoming, dropped, put};
use vservo_model::{Gaze, LED_COUNT, RobotModel, StereoRig};
use vservo_schemas::CameraSide;
use vservo_schemas::check::Check;
use vservo_schemas::codec::{Message, encode};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;
use vservo_vision::CameraView;

use crate::model::{Reading, hand_eye_from, pose_from_kinematics};
use crate::{Eol, Filter, Measurements, Start, State, StereoGeometry, Variant, start_config};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Fusion;

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

enum Estimator {
    Filter(Box<Filter>),
    Eol(Eol),
}

/// One frame's inputs as they arrive.
#[derive(Default)]
struct Pending {
    leds: [Option<LedMeasurement>; 2],
    kinematics: Option<KinematicPose>,
}

impl Pending {
    /// The frame all three inputs agree on.
    fn complete(&self) -> Option<u64> {
        let [Some(l), Some(r)] = &self.leds else {
            return None;
        };
        let k = self.kinematics.as_ref()?;
        (l.frame == r.frame && r.frame == k.frame).then_some(k.frame)
    }

    fn take(&mut self, msg: &Incoming, keys: &TaskKeys) {
        if msg.key == keys.kinematics() {
            match msg.decode::<KinematicPose>() {
                Ok(k) => self.kinematics = Some(k),
                Err(e) => dropped(&msg.key, &e),
            }
        } else {
            match msg.decode::<LedMeasurement>() {
                Ok(m) => {
                    let k = m.side as usize;
                    self.leds[k] = Some(m);
                }
                Err(e) => dropped(&msg.key, &e),
            }
        }
    }
}

fn view_of(rig: &StereoRig, gaze: [f64; 2]) -> [CameraView; 2] {
    let w_h_c = Gaze {
        pan: gaze[0],
        tilt: gaze[1],
    }
    .w_h_c();
    rig.cameras().map(|c| CameraView::new(&c, &w_h_c))
}

/// The first estimate: from the initialisation when it found the gripper
/// (ᴮH_W = ᴮH_E (ᵂH_E)⁻¹), else from the kinematics through the prior.
fn start(
    spec: &TaskSpec,
    prior: &Isometry3<f64>,
    init: &InitResult,
    b_h_e: &Isometry3<f64>,
) -> Result<Estimator> {
    let prior = *prior;
    let variant = match spec.controller {
        Controller::Eol => None,
        Controller::Hybrid => Some(Variant::Hybrid),
        Controller::HybridVerge => Some(Variant::HybridVerge),
        Controller::Ecl => Some(Variant::Ecl),
    };
    let reading = |k1: f64| variant.map_or(Reading::Metric, |v| v.reading(k1));
    let found = init.w_h_e.and_then(|p| p.isometry());
    let (state, config) = match found {
        Some(w_h_e) => {
            let k1 = init.k1.unwrap_or(1.0);
            let [verge, focal] = init.camera_correction.unwrap_or_default();
            let state = State {
                w_h_e,
                velocity: Default::default(),
                b_h_w: hand_eye_from(&w_h_e, b_h_e, reading(k1)),
                k1,
                verge,
                focal,
            };
            let start = Start::Fit {
                corrected: init.camera_correction.is_some(),
            };
            let config = variant.map_or(spec.filter, |v| start_config(&spec.filter, v, start));
            (state, config)
        }
        None => {
            if spec.controller == Controller::Ecl {
                bail!("ECL needs the gripper in view: {}", init.message);
            }
            let config =
                variant.map_or(spec.filter, |v| start_config(&spec.filter, v, Start::Prior));
            let state = State {
                w_h_e: pose_from_kinematics(&prior, b_h_e, reading(1.0)),
                velocity: Default::default(),
                b_h_w: prior,
                k1: 1.0,
                verge: 0.0,
                focal: 0.0,
            };
            (state, config)
        }
    };
    Ok(match variant {
        None => Estimator::Eol(Eol { b_h_w: state.b_h_w }),
        Some(v) => {
            let mut filter = Filter::new(v, config, state)?;
            filter.tie_camera_at_first_stereo();
            Estimator::Filter(Box::new(filter))
        }
    })
}

fn measurements(pending: &Pending, b_h_e: Isometry3<f64>) -> Measurements {
    let mut z = Measurements {
        b_h_e: Some(b_h_e),
        ..Default::default()
    };
    for (k, m) in pending.leds.iter().enumerate() {
        if let Some(m) = m {
            for i in 0..LED_COUNT {
                z.leds[k][i] = m.leds[i].map(|[u, v]| Point2::new(u, v));
            }
        }
    }
    z
}

fn estimate_of(
    spec: &TaskSpec,
    estimator: &mut Estimator,
    geometry: &StereoGeometry,
    z: &Measurements,
    frame: u64,
    t: f64,
    dt: f64,
) -> Result<Estimate, crate::FusionError> {
    let _t = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Fuse);
    let b_h_e = z.b_h_e.expect("kinematics are part of every frame");
    Ok(match estimator {
        Estimator::Eol(eol) => Estimate {
            frame,
            t,
            controller: spec.controller,
            w_h_e: Pose::from(&eol.w_h_e(&b_h_e)),
            velocity: Twist::default(),
            b_h_w: Pose::from(&eol.b_h_w),
            k1: None,
            verge_correction_rad: None,
            focal_correction: None,
            covariance: Vec::new(),
            gating: Gating::Kinematic,
            leds_used: [0; 2],
            iterations: 0,
            nis: 0.0,
            dof: 0,
        },
        Estimator::Filter(filter) => {
            if dt > 0.0 {
                filter.predict(dt)?;
            }
            let report = filter.update(geometry, z)?;
            let x = filter.state();
            Estimate {
                frame,
                t,
                controller: spec.controller,
                w_h_e: Pose::from(&x.w_h_e),
                velocity: Twist {
                    omega: x.velocity.omega,
                    v: x.velocity.v,
                },
                b_h_w: Pose::from(&x.b_h_w),
                k1: filter.variant().calibrates().then_some(x.k1),
                verge_correction_rad: (filter.variant() == Variant::HybridVerge).then_some(x.verge),
                focal_correction: (filter.variant() == Variant::HybridVerge).then_some(x.focal),
                covariance: filter.covariance().transpose().iter().copied().collect(),
                gating: report.gating,
                leds_used: report.leds_used,
                iterations: report.iterations,
                nis: report.nis,
                dof: report.dof,
            }
        }
    })
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    // The queryable first: anyone may ask as soon as all are ready.
    let latest: Arc<Mutex<Option<Vec<u8>>>> = Arc::default();
    let served = latest.clone();
    let _queryable = session
        .declare_queryable(keys.estimate().as_str())
        .callback(move |query| {
            let bytes = served.lock().expect("estimate lock").clone();
            let _ = match bytes {
                Some(b) => query
                    .reply(query.key_expr().clone(), b)
                    .encoding(
                        vservo_bus::zenoh::bytes::Encoding::APPLICATION_JSON
                            .with_schema(Estimate::SCHEMA),
                    )
                    .wait(),
                None => query.reply_err("no estimate yet").wait(),
            };
        })
        .await
        .map_err(|e| anyhow::anyhow!("declaring the estimate queryable: {e}"))?;
    let mut inbox = Inbox::listen(
        &session,
        &keys,
        NAME,
        &[
            &keys.init(),
            &keys.leds(CameraSide::Left),
            &keys.leds(CameraSide::Right),
            &keys.kinematics(),
            &keys.status(),
            &keys.cancel(),
        ],
    )
    .await?;

    let mut fusion = Fusion::new(spec)?;
    loop {
        let Some(msg) = inbox.next_of_task(&keys).await else {
            return Ok(());
        };
        if let Some(estimate) = fusion.take(&msg)? {
            // An estimate every reader would refuse ends the task here, with
            // its reason, rather than stalling it.
            estimate.check().map_err(|e| {
                anyhow::anyhow!(
                    "the estimate of frame {} is out of range, so the filter cannot go on: {e}",
                    estimate.frame
                )
            })?;
            *latest.lock().expect("estimate lock") = Some(encode(&estimate));
            put(&session, &keys.estimate(), &estimate).await?;
        }
    }
}

/// One task's fusion, message by message: the service runs it live and
/// `vservo replay` over a recording, so both give the same estimates.
pub struct Fusion {
    spec: TaskSpec,
    keys: TaskKeys,
    model: RobotModel,
    init: Option<InitResult>,
    /// The initialisation the estimator started from.
    epoch: Option<u32>,
    estimator: Option<Estimator>,
    pending: Pending,
    last_t: Option<f64>,
}

impl Fusion {
    /// Fails only on a calibration that is not a robot's.
    pub fn new(spec: TaskSpec) -> Result<Fusion> {
        Ok(Fusion {
            keys: TaskKeys::new(&spec.id),
            model: RobotModel::of_task(&spec).context("the task's calibration")?,
            spec,
            init: None,
            epoch: None,
            estimator: None,
            pending: Pending::default(),
            last_t: None,
        })
    }

    /// Takes one message of the task (others are ignored); returns the
    /// estimate of the frame it completes. Errors only when the task cannot
    /// go on (ECL without the gripper in view).
    pub fn take(&mut self, msg: &Incoming) -> Result<Option<Estimate>> {
        let keys = &self.keys;
        let inputs: [String; 3] = [
            keys.kinematics().into(),
            keys.leds(CameraSide::Left).into(),
            keys.leds(CameraSide::Right).into(),
        ];
        if msg.key == keys.init() {
            match msg.decode::<InitResult>() {
                // The gripper found where the estimate had it: nothing to restart.
                Ok(i) if i.carried_on => {}
                // A re-initialisation only counts when it found the gripper,
                // and epochs count up one at a time from the start's 0: one
                // of epoch u32::MAX would shut every real one out.
                Ok(i)
                    if self.init.as_ref().map_or(i.epoch == 0, |old| {
                        i.found && Some(i.epoch) == old.epoch.checked_add(1)
                    }) =>
                {
                    self.init = Some(i)
                }
                Ok(i) => dropped(
                    &msg.key,
                    &format!("an initialisation of epoch {}, not the next one", i.epoch),
                ),
                Err(e) => dropped(&msg.key, &e),
            }
        } else if inputs.contains(&msg.key) {
            self.pending.take(msg, keys);
        } else {
            return Ok(None);
        }
        let Some(frame) = self.pending.complete() else {
            return Ok(None);
        };
        let Some(init) = &self.init else {
            return Ok(None);
        };
        // LEDs associated after a re-initialisation wait for it.
        let epoch = self.pending.leds.iter().flatten().map(|m| m.epoch).max();
        if epoch.is_some_and(|e| e > init.epoch) {
            return Ok(None);
        }
        let pending = std::mem::take(&mut self.pending);
        let kin = pending.kinematics.clone().expect("complete");
        let Some(b_h_e) = kin.b_h_e.isometry() else {
            dropped(&keys.kinematics(), &"a degenerate kinematic pose");
            return Ok(None);
        };
        let earlier = if self.epoch != Some(init.epoch) {
            self.epoch = Some(init.epoch);
            self.estimator.take()
        } else {
            None
        };
        let estimator = match &mut self.estimator {
            Some(e) => e,
            None => {
                let mut fresh = start(&self.spec, &self.model.b_h_w_prior, init, &b_h_e)?;
                if init.camera_correction.is_some()
                    && let (Estimator::Filter(new), Some(Estimator::Filter(old))) =
                        (&mut fresh, &earlier)
                {
                    new.carry_camera_variance(old);
                }
                self.estimator.insert(fresh)
            }
        };
        let gaze = pending.leds[0].as_ref().expect("complete").gaze;
        let geometry = StereoGeometry {
            cameras: view_of(&self.model.rig, gaze),
            e_g: self.model.e_g,
        };
        let z = measurements(&pending, b_h_e);
        let dt = self.last_t.map_or(0.0, |t| kin.t - t);
        match estimate_of(&self.spec, estimator, &geometry, &z, frame, kin.t, dt) {
            Ok(estimate) => {
                self.last_t = Some(kin.t);
                Ok(Some(estimate))
            }
            Err(e) => {
                tracing::warn!(task = %self.spec.id, frame, "frame rejected: {e}");
                Ok(None)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{POS, SCALE};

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

    fn init(epoch: u32, camera_correction: Option<[f64; 2]>) -> InitResult {
        InitResult {
            frame: 100,
            t: 4.0,
            gaze: [0.1, 0.3],
            found: true,
            w_h_e: Some(Pose::from(&Isometry3::translation(0.05, 0.3, 0.55))),
            k1: Some(0.9),
            rms_px: Some(0.3),
            frames: 12,
            message: "gripper found again".into(),
            epoch,
            camera_correction,
            fit_covariance: Vec::new(),
            carried_on: false,
        }
    }

    fn camera_of(e: &Estimator) -> (f64, f64) {
        match e {
            Estimator::Filter(f) => (f.state().verge, f.state().focal),
            Estimator::Eol(_) => panic!("a filter"),
        }
    }

    /// Epochs count up one at a time from the start's: one far ahead, a
    /// peer's, would shut out every real re-initialisation after it.
    #[test]
    fn an_initialisation_of_an_epoch_not_next_is_dropped() {
        let mut fusion = Fusion::new(spec()).unwrap();
        let take = |fusion: &mut Fusion, i: &InitResult| {
            let msg = Incoming {
                key: TaskKeys::new("t1").init().into(),
                payload: encode(i).into(),
            };
            fusion.take(&msg).unwrap();
            fusion.init.as_ref().map(|i| i.epoch)
        };
        assert_eq!(take(&mut fusion, &init(u32::MAX, None)), None);
        assert_eq!(take(&mut fusion, &init(0, None)), Some(0));
        assert_eq!(take(&mut fusion, &init(u32::MAX, None)), Some(0));
        assert_eq!(take(&mut fusion, &init(2, None)), Some(0));
        assert_eq!(take(&mut fusion, &init(1, None)), Some(1));
        assert_eq!(take(&mut fusion, &init(1, None)), Some(1));
    }

    #[test]
    fn a_restart_that_kept_the_cameras_starts_from_their_corrections() {
        let b_h_e = Isometry3::translation(0.4, 0.1, 0.3);
        let prior = RobotModel::believed(&spec().scenario).b_h_w_prior;
        let fresh = start(&spec(), &prior, &init(1, None), &b_h_e).unwrap();
        assert_eq!(camera_of(&fresh), (0.0, 0.0));
        let kept = start(&spec(), &prior, &init(1, Some([-0.04, 0.012])), &b_h_e).unwrap();
        assert_eq!(camera_of(&kept), (-0.04, 0.012));
    }

    fn sigmas(e: &Estimator) -> (f64, f64) {
        match e {
            Estimator::Filter(f) => {
                let p = f.covariance();
                (p[(POS, POS)].sqrt(), p[(SCALE, SCALE)].sqrt())
            }
            Estimator::Eol(_) => panic!("a filter"),
        }
    }

    /// A fit through cameras hybrid-verge doubts is as uncertain as their
    /// verge makes it; through corrected cameras, or for the paper's
    /// filter, which takes the cameras as calibrated, as configured.
    #[test]
    fn a_start_fitted_through_uncorrected_cameras_is_held_loosely_by_hybrid_verge() {
        let b_h_e = Isometry3::translation(0.4, 0.1, 0.3);
        let prior = RobotModel::believed(&spec().scenario).b_h_w_prior;
        let configured = spec().filter.initial_sigma;
        let uncorrected = start(&spec(), &prior, &init(0, None), &b_h_e).unwrap();
        assert_eq!(sigmas(&uncorrected), (0.05, 0.3));
        let corrected = start(&spec(), &prior, &init(1, Some([-0.04, 0.012])), &b_h_e).unwrap();
        let plain = TaskSpec {
            controller: Controller::Hybrid,
            ..spec()
        };
        let hybrid = start(&plain, &prior, &init(0, None), &b_h_e).unwrap();
        for e in [corrected, hybrid] {
            let (pos, k1) = sigmas(&e);
            assert!((pos - configured[0]).abs() < 1e-12 && (k1 - configured[6]).abs() < 1e-12);
        }
    }
}
