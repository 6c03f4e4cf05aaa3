//! The control service: per frame, the estimate and the object into the tool
//! screw for the arm and the gaze for the head. With no fresh estimate it
//! sends a zero screw marked stale.

use anyhow::{Context, Result};
use nalgebra::Point3;
use vservo_bus::zenoh::Session;
use vservo_bus::{Inbox, Incoming, dropped, put};
use vservo_model::{FRAME_DT_S, Gaze, RobotModel};
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;

use crate::{
    Clearing, Dodging, Presenting, Relooking, Searching, Settling, gaze_point, gaze_step,
    scaled_grasp, servo,
};

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Control;
/// An estimate this many frames behind the images, or this many frames
/// without any measurement behind it, is stale.
const STALE_FRAMES: u64 = 3;

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

/// What the task's checks found of a frame's filter.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Judged {
    frame: u64,
    /// One camera may carry its claim (`Status.settled`).
    settled: bool,
    /// And its calibration had settled (`Status.steady`).
    steady: bool,
}

/// The control service's logic for one task, fed by the bus: each frame's
/// estimate and object in, that frame's head command and screw out.
pub struct Control {
    keys: TaskKeys,
    config: vservo_schemas::config::ControlConfig,
    clock: Clock,
    e_h_g: nalgebra::Isometry3<f64>,
    /// The cameras and LED model as believed, which say where the gripper
    /// can be seen.
    model: RobotModel,
    /// EOL never looks for the gripper.
    sees_gripper: bool,
    settling: Settling,
    clearing: Clearing,
    searching: Searching,
    dodging: Dodging,
    presenting: Presenting,
    relooking: Relooking,
    /// The last frame had a target to servo to.
    targeted: bool,
    estimate: Option<Estimate>,
    object: Option<ObjectObservation>,
    /// The newest frame the task's checks have judged (its status).
    judged: Option<Judged>,
    first_frame: Option<u64>,
    done_through: Option<u64>,
    unmeasured: u64,
}

impl Control {
    /// Fails only on a calibration that is not a robot's.
    pub fn new(spec: &TaskSpec) -> Result<Control> {
        let model = RobotModel::of_task(spec).context("the task's calibration")?;
        Ok(Control {
            keys: TaskKeys::new(&spec.id),
            config: spec.control,
            clock: spec.clock,
            e_h_g: model.e_h_g,
            model,
            sees_gripper: spec.controller != Controller::Eol,
            settling: Settling::default(),
            clearing: Clearing::default(),
            searching: Searching::default(),
            dodging: Dodging::default(),
            presenting: Presenting::default(),
            relooking: Relooking::default(),
            targeted: false,
            estimate: None,
            object: None,
            judged: None,
            first_frame: None,
            done_through: None,
            unmeasured: 0,
        })
    }

    /// Takes one message of the task (others are ignored); returns the head
    /// command and screw of the frame it completes.
    pub fn on(&mut self, msg: &Incoming) -> Option<(HeadCommand, ControlScrew)> {
        let config = &self.config;
        if msg.key == self.keys.estimate() {
            match msg.decode::<Estimate>() {
                Ok(e) if !in_frame_window(self.done_through, e.frame) => dropped(
                    &msg.key,
                    &format!("an estimate of frame {}, far ahead", e.frame),
                ),
                // The codec's check has refused a K1 at or below 0.
                Ok(e) if e.w_h_e.isometry().is_some() => self.estimate = Some(e),
                Ok(_) => dropped(&msg.key, &"an estimate with a degenerate pose"),
                Err(e) => dropped(&msg.key, &e),
            }
        } else if msg.key == self.keys.object() {
            match msg.decode::<ObjectObservation>() {
                Ok(o) if !in_frame_window(self.done_through, o.frame) => dropped(
                    &msg.key,
                    &format!("a target observation of frame {}, far ahead", o.frame),
                ),
                Ok(o) => self.object = Some(o),
                Err(e) => dropped(&msg.key, &e),
            }
        } else if msg.key == self.keys.status() {
            let newest = [
                self.object.as_ref().map(|o| o.frame),
                self.estimate.as_ref().map(|e| e.frame),
            ]
            .into_iter()
            .flatten()
            .max();
            match msg.decode::<Status>() {
                Ok(st) if !st.judges_a_frame_near(newest) => dropped(
                    &msg.key,
                    &format!("a status of frame {}, ahead of every input", st.frame),
                ),
                Ok(st) if self.judged.is_none_or(|j| st.frame > j.frame) => {
                    self.judged = Some(Judged {
                        frame: st.frame,
                        settled: st.settled,
                        steady: st.steady,
                    });
                }
                Ok(_) => {}
                Err(e) => dropped(&msg.key, &e),
            }
        }
        let obs = self.object.as_ref()?;
        let frame = obs.frame;
        if self.done_through.is_some_and(|d| d >= frame) {
            return None;
        }
        // Lockstep: the frame before's judgement first, as vision waits for it.
        let first = *self.first_frame.get_or_insert(frame);
        if self.clock == Clock::Lockstep
            && frame > first
            && self
                .judged
                .is_none_or(|j| j.frame.saturating_add(1) < frame)
        {
            return None;
        }
        let judged = self.judged;
        let settled = judged.is_some_and(|j| j.settled);
        let steady = judged.is_some_and(|j| j.steady);
        let current = self.estimate.as_ref().filter(|e| e.frame == frame);
        let stale = self
            .estimate
            .as_ref()
            .is_none_or(|e| e.frame.saturating_add(STALE_FRAMES) < frame);
        // Lockstep: wait for this frame's estimate; realtime: go on without it.
        if current.is_none() && !(self.clock == Clock::Realtime && stale) {
            return None;
        }
        if let Some(e) = current {
            self.unmeasured = if e.gating == Gating::None {
                self.unmeasured + 1
            } else {
                0
            };
        }
        // A filter running on its motion model alone drifts: stop the arm.
        let current = current.filter(|_| self.unmeasured <= STALE_FRAMES);
        let gaze_now = obs.gaze;
        let e_h_g = &self.e_h_g;
        let timer = vservo_bus::stage::Timer::start(vservo_bus::stage::Stage::Control);
        let w_h_o = obs.w_h_o.and_then(|p| p.isometry());
        // A target lost once found was dropped as shaded: the gripper near
        // it rises clear again, as at the start (a campaign scene's arm
        // waited 16 s beside the target it hid).
        if self.targeted && w_h_o.is_none() {
            self.clearing = Clearing::default();
        }
        self.targeted = w_h_o.is_some();
        let (screw, head) = match (current, w_h_o) {
            (Some(e), Some(w_h_o)) => {
                let w_h_e = e.w_h_e.isometry().expect("checked");
                let k1 = e.k1.unwrap_or(1.0);
                // EOL, blind to the gripper, has nothing to calibrate.
                let waypoint = self.sees_gripper.then(|| {
                    let stereo = e.gating == Gating::Stereo;
                    let (rig, e_g) = (&self.model.rig, &self.model.e_g);
                    self.presenting
                        .waypoint(rig, e_g, e_h_g, k1, &w_h_o, stereo)
                });
                // A target seen only from far gazes is looked at again from
                // above, where the gripper does not shade it; for a claim the
                // cameras may yet confirm: seen in stereo now, or settled in
                // stereo for one camera to carry. One camera that never
                // settled confirms nothing however fresh the views (seed
                // 8675309's s0102, the left camera's LEDs under an occluder
                // from 0.4 s: looking again until the time limit, it timed
                // out risen, 42 mm truly off).
                let goal = servo(config, &w_h_e, e_h_g, k1, &w_h_o);
                let confirmable = e.gating == Gating::Stereo || settled;
                let near = goal.error_m < config.gaze_switch_m
                    && !self.dodging.searching(config)
                    && confirmable;
                let waypoint = waypoint
                    .flatten()
                    .or_else(|| self.relooking.waypoint(&w_h_o, obs.view_gaze_rad, near));
                let c = match &waypoint {
                    Some(w) => servo(config, &w_h_e, e_h_g, k1, w),
                    None => goal,
                };
                let converged = match waypoint {
                    Some(_) => {
                        self.settling = Settling::default();
                        false
                    }
                    None => self.settling.update(config, &c),
                };
                let grasp = w_h_e * scaled_grasp(e_h_g, k1) * Point3::origin();
                let look = gaze_point(config, &(w_h_o * Point3::origin()), Some(&grasp), c.error_m);
                let blind = self.sees_gripper
                    && c.error_m < config.gaze_switch_m
                    && e.gating != Gating::Stereo;
                // One camera may carry a settled filter's grasp: the far
                // turns would only shake its estimate while it does.
                let offset = self.dodging.step(config, blind, !settled, !steady);
                let target = Gaze::looking_at(&look);
                let target = [target.pan + offset[0], target.tilt + offset[1]];
                let s = c.e_screw;
                (
                    ControlScrew {
                        frame,
                        t: obs.t,
                        e_screw: Twist {
                            omega: s.omega,
                            v: s.v,
                        },
                        error_m: Some(c.error_m),
                        error_rad: Some(c.error_rad),
                        converged,
                        stale: false,
                        searching: self.dodging.searching(config),
                    },
                    gaze_step(config, gaze_now, target, FRAME_DT_S),
                )
            }
            // No target yet: the gripper may be hiding a marker, so it
            // rises clear of the target on its estimate, for a while, and
            // the head turns back to the workspace (the initialisation may
            // have turned it to a gripper far from the target).
            (Some(e), None) => {
                let w_h_e = e.w_h_e.isometry().expect("checked");
                let lift = self.clearing.step(config);
                (
                    ControlScrew {
                        frame,
                        t: obs.t,
                        e_screw: Twist {
                            omega: [0.0; 3],
                            v: (w_h_e.rotation.inverse() * lift).into(),
                        },
                        error_m: None,
                        error_rad: None,
                        converged: false,
                        stale: false,
                        searching: false,
                    },
                    {
                        let home = Gaze::looking_at(&Point3::from(config.home_w_m));
                        let look = self.searching.step(config);
                        let target = [home.pan + look[0], home.tilt + look[1]];
                        gaze_step(config, gaze_now, target, FRAME_DT_S)
                    },
                )
            }
            (None, _) => (
                ControlScrew {
                    frame,
                    t: obs.t,
                    e_screw: Twist::default(),
                    error_m: None,
                    error_rad: None,
                    converged: false,
                    stale: true,
                    searching: false,
                },
                gaze_now,
            ),
        };
        drop(timer);
        self.done_through = Some(frame);
        Some((HeadCommand { frame, gaze: head }, screw))
    }
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let mut control = Control::new(&spec)?;
    let mut inbox = Inbox::listen(
        &session,
        &keys,
        NAME,
        &[
            &keys.estimate(),
            &keys.object(),
            &keys.status(),
            &keys.cancel(),
        ],
    )
    .await?;
    // Statuses too: the lockstep waits for each frame's judgement.
    while let Some(msg) = inbox.recv().await {
        if msg.ends_task(&keys) {
            break;
        }
        if let Some((head, screw)) = control.on(&msg) {
            put(&session, &keys.head(), &head).await?;
            put(&session, &keys.screw(), &screw).await?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use vservo_schemas::codec::encode;

    fn spec(clock: Clock) -> TaskSpec {
        TaskSpec {
            id: "t1".into(),
            controller: Controller::Hybrid,
            scenario: vservo_schemas::Preset::Table1.scenario(),
            seed: 1,
            clock,
            services: vec![NAME],
            recording: None,
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
        }
    }

    fn estimate(frame: u64, w_h_e: &Isometry3<f64>) -> Incoming {
        let e = Estimate {
            frame,
            t: frame as f64 * FRAME_DT_S,
            controller: Controller::Hybrid,
            w_h_e: Pose::from(w_h_e),
            velocity: Twist::default(),
            b_h_w: Pose::from(&Isometry3::identity()),
            k1: Some(1.0),
            verge_correction_rad: None,
            focal_correction: None,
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

    fn object(frame: u64, w_h_o: Option<&Isometry3<f64>>) -> Incoming {
        let o = ObjectObservation {
            frame,
            t: frame as f64 * FRAME_DT_S,
            a: None,
            b: None,
            w_h_o: w_h_o.map(Pose::from),
            gaze: [0.0, 0.3],
            view_gaze_rad: Some(0.0),
        };
        Incoming {
            key: TaskKeys::new("t1").object().into(),
            payload: encode(&o).into(),
        }
    }

    /// The supervisor's judgement of `frame`.
    fn judged(frame: u64, settled: bool) -> Incoming {
        let st = Status {
            steady: settled,
            settled,
            ..Status::unmeasured(frame, frame as f64 * FRAME_DT_S, "a test's")
        };
        Incoming {
            key: TaskKeys::new("t1").status().into(),
            payload: encode(&st).into(),
        }
    }

    #[test]
    fn lockstep_waits_for_the_frame_befores_judgement() {
        let mut c = Control::new(&spec(Clock::Lockstep)).unwrap();
        let w_h_e = Isometry3::translation(0.0, 0.3, 0.6);
        c.on(&object(4, None));
        assert!(c.on(&estimate(4, &w_h_e)).is_some(), "the first frame goes");
        c.on(&object(5, None));
        assert!(
            c.on(&estimate(5, &w_h_e)).is_none(),
            "frame 4 not judged yet"
        );
        // An old judgement, or garbage, does not release it.
        assert!(c.on(&judged(3, true)).is_none());
        let garbage = Incoming {
            key: TaskKeys::new("t1").status().into(),
            payload: b"[]".to_vec().into(),
        };
        assert!(c.on(&garbage).is_none());
        let (head, screw) = c.on(&judged(4, true)).expect("frame 5 completes");
        assert_eq!((head.frame, screw.frame), (5, 5));
        // A peer's judgement of the last frame there can be overflows nothing.
        let last = Status::unmeasured(u64::MAX, 0.0, "a peer's");
        let last = Incoming {
            key: TaskKeys::new("t1").status().into(),
            payload: encode(&last).into(),
        };
        assert!(c.on(&last).is_none());
        // Nor is it kept as a judgement: frame 6 waits for frame 5's.
        c.on(&object(6, None));
        assert!(c.on(&estimate(6, &w_h_e)).is_none());
        assert!(c.on(&judged(5, false)).is_some());
        // Inputs of that frame neither vouch for such a status nor stand for
        // the next real frame: frame 7 is answered, and waits for 6's judgement.
        assert!(c.on(&object(u64::MAX, None)).is_none());
        assert!(c.on(&estimate(u64::MAX, &w_h_e)).is_none());
        assert!(c.on(&last).is_none());
        c.on(&object(7, None));
        assert!(c.on(&estimate(7, &w_h_e)).is_none());
        let (head, _) = c.on(&judged(6, false)).expect("frame 7 completes");
        assert_eq!(head.frame, 7);
        // Realtime goes on without it.
        let mut c = Control::new(&spec(Clock::Realtime)).unwrap();
        c.on(&object(4, None));
        c.on(&estimate(4, &w_h_e));
        c.on(&object(5, None));
        assert!(c.on(&estimate(5, &w_h_e)).is_some());
    }

    #[test]
    fn a_frame_completes_with_its_estimate_and_object_and_screws_towards_the_target() {
        let mut c = Control::new(&spec(Clock::Lockstep)).unwrap();
        let e_h_g = RobotModel::believed(&spec(Clock::Lockstep).scenario).e_h_g;
        let w_h_o = Isometry3::from_parts(
            Translation3::new(0.05, 0.3, 0.6),
            UnitQuaternion::from_euler_angles(1.2, 0.1, 0.3),
        );
        // The grasp frame 30 mm short of the target, along W's x.
        let w_h_e = Isometry3::translation(-0.03, 0.0, 0.0) * w_h_o * e_h_g.inverse();
        assert!(
            c.on(&object(7, Some(&w_h_o))).is_none(),
            "lockstep waits for the estimate"
        );
        let (head, screw) = c.on(&estimate(7, &w_h_e)).expect("frame 7 completes");
        assert_eq!((head.frame, screw.frame), (7, 7));
        assert!(!screw.stale && !screw.converged);
        assert!((screw.error_m.unwrap() - 0.03).abs() < 1e-9, "{screw:?}");
        // The grasp moves towards +x in W: the screw's v, in E, turned to W.
        let v = w_h_e.rotation * nalgebra::Vector3::from(screw.e_screw.v);
        assert!(
            v.x > 0.0 && v.x.abs() > 10.0 * v.y.abs().max(v.z.abs()),
            "{v}"
        );
        // A frame is answered once.
        assert!(c.on(&estimate(7, &w_h_e)).is_none());
        // Garbage on a key is dropped, and nothing moves.
        let garbage = Incoming {
            key: TaskKeys::new("t1").estimate().into(),
            payload: b"{not json".to_vec().into(),
        };
        assert!(c.on(&garbage).is_none());
    }

    #[test]
    fn with_no_target_the_gripper_rises_and_with_no_estimate_the_screw_is_stale() {
        let mut c = Control::new(&spec(Clock::Realtime)).unwrap();
        let w_h_e = Isometry3::translation(0.0, 0.3, 0.6);
        c.on(&estimate(3, &w_h_e));
        let (_, screw) = c.on(&object(3, None)).expect("frame 3 completes");
        // W's y points down: rising is −y.
        let v = w_h_e.rotation * nalgebra::Vector3::from(screw.e_screw.v);
        assert!(v.y < 0.0 && !screw.stale, "{v}");
        // Realtime, the estimate 10 frames old: a stale zero screw.
        let (_, screw) = c.on(&object(13, None)).expect("realtime goes on");
        assert!(screw.stale && screw.e_screw.v == [0.0; 3]);
    }

    #[test]
    fn a_target_lost_once_found_lifts_the_gripper_clear_again() {
        let mut c = Control::new(&spec(Clock::Lockstep)).unwrap();
        let w_h_e = Isometry3::translation(0.0, 0.3, 0.6);
        let w_h_o = Isometry3::translation(0.05, 0.3, 0.6);
        let rising = |c: &mut Control, frame: u64, target: Option<&Isometry3<f64>>| {
            c.on(&judged(frame.saturating_sub(1), false));
            c.on(&object(frame, target));
            let (_, screw) = c.on(&estimate(frame, &w_h_e)).expect("completes");
            (w_h_e.rotation * nalgebra::Vector3::from(screw.e_screw.v)).y < 0.0
        };
        // No target at the start: the gripper rises its clearance, then stops.
        let frames = (0..100).filter(|&f| rising(&mut c, f, None)).count() as u64;
        let config = crate::ControlConfig::default();
        let clear = (config.clear_height_m / (config.clear_speed_m_s * FRAME_DT_S)).ceil() as u64;
        assert_eq!(frames, clear);
        // Found, then dropped: it rises its clearance again.
        c.on(&judged(99, false));
        c.on(&object(100, Some(&w_h_o)));
        c.on(&estimate(100, &w_h_e));
        let again = (101..200).filter(|&f| rising(&mut c, f, None)).count() as u64;
        assert_eq!(again, clear);
    }
}
