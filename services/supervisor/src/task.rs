//! The supervisor's logic for one task, a plain struct fed by the bus:
//! each message (or a quiet interval) in, a status to publish or the end
//! of the task out. Tested without Zenoh.

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use anyhow::{Context, Result};
use nalgebra::{Point2, Point3};
use vservo_bus::{Incoming, dropped};
use vservo_geometry::similarity_fit;
use vservo_model::{Camera, FRAME_DT_S, Gaze, RobotModel, StereoRig};
use vservo_schemas::CameraSide;
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;
use vservo_vision::triangulate;

use crate::checks::SETTLED_FRAMES;
use crate::*;

/// One frame's inputs.
#[derive(Default, Clone)]
struct Pending {
    truth: Option<GroundTruth>,
    estimate: Option<Estimate>,
    object: Option<ObjectObservation>,
    leds: [Option<LedMeasurement>; 2],
    screw: Option<ControlScrew>,
}

impl Pending {
    fn missing(&self) -> Vec<&'static str> {
        let mut m = Vec::new();
        for (have, what) in [
            (self.truth.is_some(), "ground truth from sim"),
            (
                self.leds.iter().all(Option::is_some),
                "LED measurements from vision",
            ),
            (self.object.is_some(), "object from vision"),
            (self.estimate.is_some(), "estimate from fusion"),
            (self.screw.is_some(), "screw from control"),
        ] {
            if !have {
                m.push(what);
            }
        }
        m
    }
}

/// What the supervisor makes of a message, or of a quiet interval.
#[derive(Debug)]
pub enum Step {
    /// Nothing to say yet.
    Wait,
    /// A frame completed: its status, the task going on.
    Status(Status),
    /// The task ended: its last status.
    End(Status),
}

pub struct Supervisor {
    spec: TaskSpec,
    keys: TaskKeys,
    /// Frames whose inputs are still arriving.
    pending: BTreeMap<u64, Pending>,
    /// Services whose liveliness token went, and when: a Fault they sent
    /// first (it may arrive after the token's removal) names the cause.
    gone: Vec<(String, Instant)>,
    last_estimate: Option<u64>,
    last_progress: Instant,
    /// Frames in a row whose estimate had no measurement.
    unmeasured: u64,
    /// The calibrated rig, and its cameras at the verge the estimator
    /// believes (the calibrated one but for `hybrid-verge`), through which
    /// vision reconstructs the target too.
    rig: StereoRig,
    cams: [Camera; 2],
    e_g: [Point3<f64>; 6],
    /// The last frames' reconstructions; None where the cameras could not measure.
    measured: VecDeque<Option<Points>>,
    /// This frame's LEDs seen by both cameras lay nearly on a line.
    thin: bool,
    last: Option<Status>,
    k1: Option<f64>,
    frames: u64,
    checks: Checks,
    /// Frames in a row that the controller claimed convergence while a check doubted it.
    doubted: u32,
    /// Frames that the controller claimed convergence which the cameras
    /// could not measure, since they last did: the head turning to find
    /// the gripper interrupts the claim, and must not restart the count.
    unconfirmed: u32,
    /// Frames in a row without an object frame from vision.
    targetless: u32,
    progress: Progress,
    /// The last frame whose estimate agreed with the cameras' measurement.
    agreed_frame: Option<u64>,
}

impl Supervisor {
    /// The supervisor of `spec`'s task, its clock started at `now`.
    pub fn new(spec: TaskSpec, now: Instant) -> Result<Supervisor> {
        let model = RobotModel::of_task(&spec).context("the task's calibration")?;
        Ok(Supervisor {
            checks: Checks::new(spec.controller, &spec.filter),
            keys: TaskKeys::new(&spec.id),
            pending: BTreeMap::new(),
            gone: Vec::new(),
            last_estimate: None,
            last_progress: now,
            unmeasured: 0,
            rig: model.rig,
            cams: model.rig.cameras(),
            e_g: model.e_g,
            spec,
            measured: VecDeque::new(),
            thin: false,
            last: None,
            k1: None,
            frames: 0,
            doubted: 0,
            unconfirmed: 0,
            targetless: 0,
            progress: Progress::default(),
            agreed_frame: None,
        })
    }

    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    /// One wake of the task: a message that came, or `None` when none did
    /// for a while, at `now`.
    pub fn on(&mut self, msg: Option<&Incoming>, now: Instant) -> Step {
        if let Some((service, _)) = self
            .gone
            .iter()
            .find(|(_, at)| now.duration_since(*at) >= SERVICE_GONE_GRACE)
        {
            return Step::End(self.ended(
                TaskState::Failed,
                Some(format!(
                    "the {service} service stopped during the task, or the link to it went down (its liveliness token went away); the arm was stopped"
                )),
            ));
        }
        if let Some(msg) = msg {
            if let Some(service) = self.keys.alive_service(&msg.key) {
                if service != NAME && self.spec.services.contains(&service) {
                    tracing::warn!(task = %self.spec.id, service = %service, "its liveliness token went away");
                    self.gone.push((service.to_string(), now));
                }
                return Step::Wait;
            }
            if msg.ends_task(&self.keys) {
                return Step::End(self.ended(TaskState::Cancelled, Some("cancelled".into())));
            }
            if msg.key == self.keys.fault() {
                match msg.decode::<Fault>() {
                    Ok(f) => {
                        return Step::End(self.ended(
                            TaskState::Failed,
                            Some(format!("{}: {}", f.service, f.message)),
                        ));
                    }
                    Err(e) => dropped(&msg.key, &e),
                }
            }
            if msg.key == self.keys.init() {
                match msg.decode::<InitResult>() {
                    // The filter carries on: its history is still its own.
                    Ok(init) if init.carried_on => {}
                    Ok(init) => {
                        self.checks.initialised(
                            init.found,
                            init.epoch,
                            init.camera_correction.is_some(),
                        );
                        // An agreement vouched for the estimate a doubt's
                        // fresh start replaced.
                        if init.found && init.epoch > 0 && init.camera_correction.is_none() {
                            self.agreed_frame = None;
                        }
                        if init.found && init.epoch > 0 {
                            self.progress.reinitialised();
                        }
                    }
                    Err(e) => dropped(&msg.key, &e),
                }
            }
            self.take(msg);
            // Frames far ahead never complete (a forger's): the map keeps the
            // nearest, so that no peer can grow it without end.
            while self.pending.len() > PENDING_FRAMES {
                self.pending.pop_last();
            }
        }
        // Frames complete in order; in realtime an incomplete older frame
        // is dropped once a newer one completes.
        let complete = self
            .pending
            .iter()
            .find(|(_, p)| p.missing().is_empty())
            .map(|(f, _)| *f);
        if let Some(frame) = complete {
            let p = self.pending.remove(&frame).expect("present");
            self.pending.retain(|f, _| *f > frame);
            self.last_progress = now;
            let status = self.status(&p);
            tracing::debug!(
                task = %self.spec.id, frame, gating = %status.gating, visible = ?status.visible,
                e_t_mm = ?status.e_t_mm, true_e_t_mm = ?status.true_e_t_mm, error_m = ?p.screw.as_ref().and_then(|s| s.error_m),
                "status"
            );
            self.last = Some(status.clone());
            if status.state.is_final() {
                return Step::End(status);
            }
            self.unmeasured = if status.gating == Gating::None {
                self.unmeasured + 1
            } else {
                0
            };
            if self.unmeasured >= LOST_FRAMES {
                let reason = format!(
                    "lost the gripper: no LED or kinematic measurement for {LOST_FRAMES} frames \
                     (since t = {:.2} s); the arm was stopped",
                    status.t - (LOST_FRAMES - 1) as f64 * FRAME_DT_S
                );
                return Step::End(self.ended(TaskState::Failed, Some(reason)));
            }
            return Step::Status(status);
        }
        // Realtime: the newest truth shows how far the estimates lag.
        let newest_truth = self
            .pending
            .iter()
            .rev()
            .find_map(|(f, p)| p.truth.as_ref().map(|_| *f));
        if self.spec.clock != Clock::Lockstep
            && let Some(t) = newest_truth
            && let Some(last) = self.last_estimate
            && t > last.saturating_add(REALTIME_LAG_FRAMES)
        {
            let reason = format!(
                "no estimate from fusion since frame {last} ({} frames behind); the arm was stopped",
                t - last
            );
            return Step::End(self.ended(TaskState::Failed, Some(reason)));
        }
        // The first frame waits for the initialisation too.
        let patience = if self.last.is_some() {
            STALL
        } else {
            STALL * 6
        };
        if now.duration_since(self.last_progress) > patience {
            let (frame, missing) = self
                .pending
                .iter()
                .next()
                .map(|(f, p)| (*f, p.missing().join(", ")))
                .unwrap_or((self.frames + 1, "message at all".into()));
            let reason = format!(
                "stalled at frame {frame} for {patience:?}: no {missing} (are the services running?)"
            );
            return Step::End(self.ended(TaskState::Failed, Some(reason)));
        }
        Step::Wait
    }

    /// This frame's stereo reconstructions, or why the cameras could not
    /// measure. G3 and G5: the LED model fitted, with free scale, to the LEDs
    /// both cameras saw (three at least) and only if they fit its shape; A and
    /// B: this frame's triangulations. Never the estimator's belief.
    fn reconstruct(&mut self, p: &Pending) -> Result<Points, String> {
        self.thin = false;
        let [l, r] = [&p.leds[0], &p.leds[1]].map(|m| m.as_ref().expect("complete"));
        for m in [l, r] {
            let n = m.leds.iter().flatten().count();
            if n < 3 {
                return Err(format!("the {} camera sees {n} LEDs", m.side.name()));
            }
        }
        let w_h_c = Gaze {
            pan: l.gaze[0],
            tilt: l.gaze[1],
        }
        .w_h_c();
        // Fixed arrays: nothing allocated per frame.
        let (mut model, mut seen, mut n) = ([Point3::origin(); 6], [Point3::origin(); 6], 0);
        for (i, (a, b)) in l.leds.iter().zip(&r.leds).enumerate() {
            if let (Some(a), Some(b)) = (a, b)
                && let Some(x) = triangulate(
                    &self.cams[0],
                    &self.cams[1],
                    &w_h_c,
                    &Point2::from(*a),
                    &Point2::from(*b),
                )
            {
                (model[n], seen[n]) = (self.e_g[i], x);
                n += 1;
            }
        }
        if n < 3 {
            return Err(format!("only {n} LEDs are seen by both cameras"));
        }
        let Some((scale, w_h_e)) = similarity_fit(&model[..n], &seen[..n]) else {
            return Err("the LEDs seen by both cameras are collinear".into());
        };
        let rms = (model[..n]
            .iter()
            .zip(&seen[..n])
            .map(|(m, x)| (w_h_e * Point3::from(m.coords * scale) - x).norm_squared())
            .sum::<f64>()
            / n as f64)
            .sqrt();
        if rms > SHAPE_TOLERANCE_M {
            return Err(format!(
                "the LEDs' triangulations do not fit the gripper's shape ({:.1} mm RMS)",
                rms * 1e3
            ));
        }
        let lever = grasp_lever(&model[..n], &(self.e_g[4] - self.e_g[2]));
        self.thin = lever < MIN_LEVER_M;
        if self.thin {
            return Err(format!(
                "the {n} LEDs both cameras see lie nearly on a line: they fix the grasp line's direction with a lever of {:.0} mm",
                lever * 1e3
            ));
        }
        let led = |i: usize| w_h_e * Point3::from(self.e_g[i].coords * scale);
        // The target is still: its markers as the cameras last saw them
        // whole (the gripper shades them near the grasp), through today's
        // cameras. O's origin is A and its y points to B.
        let object = p.object.as_ref();
        let w_h_o = object
            .and_then(|o| o.w_h_o)
            .and_then(|o| o.isometry())
            .ok_or("the target's markers have not both been seen whole by both cameras")?;
        if let Some(far) = seen_far(object) {
            return Err(far);
        }
        let a = w_h_o * Point3::origin();
        let b = w_h_o * Point3::new(0.0, 1.0, 0.0);
        Ok([led(2), led(4), a, b])
    }

    fn status(&mut self, p: &Pending) -> Status {
        let truth = p.truth.as_ref().expect("complete");
        let estimate = p.estimate.as_ref().expect("complete");
        self.cams = self
            .rig
            .corrected_by(estimate.camera_correction())
            .cameras();
        let visible = [0, 1].map(|k| {
            p.leds[k]
                .as_ref()
                .map_or(0, |m| m.leds.iter().flatten().count())
        });
        let now = self.reconstruct(p);
        match &now {
            Ok(points) => self.agreement(estimate, points),
            // ECL's estimate is its fit to these very images: where both
            // cameras see the gripper and still cannot confirm it, nothing
            // carries its last agreement on. Seed 99's s0035: the last
            // stereo measurement 5.5 s old, 138 frames of LEDs nearly on a
            // line since, then one camera covered; ECL converged on that
            // one camera 4.4 mm and 0.075 rad truly off.
            Err(_)
                if self.spec.controller == Controller::Ecl && visible.iter().all(|&n| n >= 3) =>
            {
                self.agreed_frame = None
            }
            Err(_) => {}
        }
        self.measured.push_back(now.as_ref().ok().copied());
        if self.measured.len() > AVERAGED_FRAMES {
            self.measured.pop_front();
        }
        // The frames of the window that the cameras measured, and only
        // while they measure now.
        let measured = match &now {
            Ok(_) => errors(self.measured.iter().flatten()),
            Err(_) => None,
        };
        let true_points = [truth.g3, truth.g5, truth.a, truth.b].map(|v| v.point());
        let (true_t, true_theta) = (
            e_t(&true_points[0], &true_points[1], &true_points[2]),
            e_theta(
                &true_points[0],
                &true_points[1],
                &true_points[2],
                &true_points[3],
            ),
        );
        let screw = p.screw.as_ref().expect("complete");
        self.checks.observe(estimate);
        // A converged claim stands only when the checks agree and the
        // cameras confirm it now.
        let checked = screw
            .converged
            .then(|| self.checks.doubt(truth.frame, measured))
            .flatten();
        let unconfirmed = match &now {
            Err(why) if screw.converged && checked.is_none() => self
                .vouched(estimate, p.object.as_ref(), visible)
                .err()
                .map(|not| format!("the cameras cannot confirm it: {why}; {not}")),
            _ => None,
        };
        self.doubted = if checked.is_some() {
            self.doubted + 1
        } else {
            0
        };
        // While the head looks for the view that would confirm a claim,
        // the claim waits for it.
        self.unconfirmed = match (&now, &unconfirmed) {
            (Ok(_), _) => 0,
            (Err(_), Some(_)) if !screw.searching => self.unconfirmed + 1,
            (Err(_), _) => self.unconfirmed,
        };
        let failed = match (&checked, &unconfirmed) {
            (Some(doubt), _) if self.doubted >= DOUBT_FRAMES => Some((doubt, self.doubted)),
            (_, Some(doubt)) if self.unconfirmed >= UNCONFIRMED_FRAMES => {
                Some((doubt, self.unconfirmed))
            }
            _ => None,
        };
        // Judged only for a claim: it formats why.
        let calibrating = screw
            .converged
            .then(|| self.checks.calibrating(estimate))
            .flatten();
        let stalled = self.progress.observe(screw);
        let (state, error) = if screw.converged
            && checked.is_none()
            && unconfirmed.is_none()
            && calibrating.is_none()
        {
            (TaskState::Converged, None)
        } else if let Some((doubt, frames)) = failed {
            (
                TaskState::Failed,
                Some(format!(
                    "the controller settled on its estimate for {frames} frames, but {doubt}"
                )),
            )
        } else if let Some(why) = self.checks.given_up(checked.as_ref()) {
            (TaskState::Failed, Some(why))
        } else if let Some(missing) = self.targetless(p) {
            (TaskState::Failed, Some(missing))
        } else if let Some(Stall::Failed(why)) = &stalled {
            (
                TaskState::Failed,
                Some(held(why.clone(), truth, now.as_ref().err(), None)),
            )
        } else if truth.t >= self.spec.scenario.max_time_s {
            (
                TaskState::TimedOut,
                Some(timed_out(
                    truth,
                    screw,
                    now.as_ref().err(),
                    calibrating.as_ref(),
                )),
            )
        } else {
            (TaskState::Running, None)
        };
        self.k1 = estimate.k1;
        self.frames = truth.frame;
        Status {
            frame: truth.frame,
            t: truth.t,
            state,
            e_t_mm: measured.map(|m| m.0 * 1e3),
            e_theta_rad: measured.map(|m| m.1),
            true_e_t_mm: Some(true_t * 1e3),
            true_e_theta_rad: Some(true_theta),
            k1: estimate.k1,
            visible,
            gating: estimate.gating,
            error,
            measured_by: measured.map(|_| MeasuredBy::Stereo),
            unmeasured_reason: now.err(),
            doubt: screw
                .converged
                .then(|| self.checks.inconsistency())
                .flatten()
                .or(match stalled {
                    Some(Stall::Doubt(why)) => Some(why),
                    _ => None,
                }),
            steady: self.checks.steady(),
            settled: self.checks.settled(),
        }
    }

    /// Notes whether the estimate's grasp LEDs (G3, G5) lie where the
    /// cameras measure them this frame, and their line points the same way.
    fn agreement(&mut self, estimate: &Estimate, points: &Points) {
        let Some(w_h_e) = estimate.w_h_e.isometry() else {
            return;
        };
        let k1 = estimate.k1.unwrap_or(1.0);
        let estimated = [2, 4].map(|i| w_h_e * Point3::from(self.e_g[i].coords * k1));
        if agrees(&estimated, &[points[0], points[1]]) {
            self.agreed_frame = Some(estimate.frame);
        }
    }

    /// Whether an estimate the cameras cannot measure now may still be
    /// trusted, or why not: it settled in stereo, agreed with a stereo
    /// measurement in the last `AGREED_FRAMES`, and now one camera's LEDs
    /// (`CARRY_LEDS` of them) back it, or both cameras' LEDs that lie nearly on a line back a
    /// hybrid estimate, which the kinematics carry. ECL has nothing else:
    /// its estimate is that fit. The gaze rule binds it too: the target it
    /// is aligned with carries another gaze's depth error either way (seed
    /// 424242's s0063: refused in stereo on a target seen 0.37 rad away, one
    /// camera then carried the claim 4.3 mm truly off).
    fn vouched(
        &self,
        estimate: &Estimate,
        object: Option<&ObjectObservation>,
        visible: [usize; 2],
    ) -> Result<(), String> {
        if estimate.gating == Gating::Monocular && visible.iter().all(|&n| n < CARRY_LEDS) {
            return Err(format!(
                "one camera sees only {} LEDs, which fix its pose's depth too loosely to carry the estimate on (it takes {CARRY_LEDS})",
                visible.iter().max().unwrap_or(&0)
            ));
        }
        let carried = estimate.gating == Gating::Monocular
            || (self.thin
                && matches!(
                    self.spec.controller,
                    Controller::Hybrid | Controller::HybridVerge
                ));
        if !carried {
            return Err(match estimate.gating {
                Gating::Stereo => {
                    "both cameras see the gripper, and only their measurement confirms a stereo estimate"
                }
                _ => "no camera sees the 3 LEDs that would carry the estimate on",
            }
            .into());
        }
        if !self.checks.settled() {
            return Err(format!(
                "one camera carries an estimate on only after {:.1} s of consistent stereo, and the filter had {:.2} s",
                f64::from(SETTLED_FRAMES) * FRAME_DT_S,
                f64::from(self.checks.consistent_stereo_frames()) * FRAME_DT_S
            ));
        }
        if let Some(far) = seen_far(object) {
            return Err(far);
        }
        match self.agreed_frame {
            Some(f) if f.saturating_add(AGREED_FRAMES) >= estimate.frame => Ok(()),
            Some(f) => Err(format!(
                "the estimate last agreed with a stereo measurement {:.1} s ago, more than the {:.0} s one camera carries it",
                estimate.frame.saturating_sub(f) as f64 * FRAME_DT_S,
                AGREED_FRAMES as f64 * FRAME_DT_S
            )),
            None => Err(
                "the estimate never agreed with a stereo measurement since the filter last started"
                    .into(),
            ),
        }
    }

    /// Why the task gives up on finding its target, once it has been
    /// missing for `TARGETLESS_FRAMES`.
    fn targetless(&mut self, p: &Pending) -> Option<String> {
        let object = p.object.as_ref().expect("complete");
        self.targetless = match object.w_h_o {
            Some(_) => 0,
            None => self.targetless + 1,
        };
        if self.targetless < TARGETLESS_FRAMES {
            return None;
        }
        let missing: Vec<&str> = [(object.a, "A"), (object.b, "B")]
            .into_iter()
            .filter(|(seen, _)| seen.is_none())
            .map(|(_, name)| name)
            .collect();
        Some(format!(
            "the target was not found in {:.0} s: marker {} not seen whole by both cameras, with the gripper risen clear",
            TARGETLESS_FRAMES as f64 * FRAME_DT_S,
            match missing.as_slice() {
                [] => "A or B".to_string(),
                m => m.join(" and "),
            }
        ))
    }

    /// A status that ends the task for `reason`, carrying the last measurements.
    fn ended(&self, state: TaskState, reason: Option<String>) -> Status {
        let mut s = self
            .last
            .clone()
            .unwrap_or_else(|| Status::unmeasured(self.frames, 0.0, "no frame was measured"));
        s.state = state;
        s.error = reason;
        s
    }

    /// Files a frame's input where its frame waits.
    fn take(&mut self, msg: &Incoming) {
        let (pending, keys) = (&mut self.pending, &self.keys);
        // A frame at or before the last completed one never completes
        // again: filed, a forger's old frames would fill the map and push
        // the next real frame out of it.
        let done = self.last.as_ref().map(|_| self.frames);
        // The frame a message was filed under, if it decoded.
        macro_rules! slot {
            ($t:ty, $field:ident) => {
                match msg.decode::<$t>() {
                    Ok(m) if done.is_some_and(|d| m.frame <= d) => {
                        // Late in realtime, or a forger's: no news either way.
                        tracing::debug!(key = %msg.key, frame = m.frame, "a message of a frame already judged");
                        None
                    }
                    Ok(m) => {
                        let f = m.frame;
                        pending.entry(f).or_default().$field = Some(m);
                        Some(f)
                    }
                    Err(e) => {
                        dropped(&msg.key, &e);
                        None
                    }
                }
            };
        }
        if msg.key == keys.truth() {
            slot!(GroundTruth, truth);
        } else if msg.key == keys.estimate() {
            // Only an estimate of a frame the map may keep shows fusion's
            // progress: one of frame u64::MAX would hide its lag for good.
            if let Some(f) = slot!(Estimate, estimate)
                && f <= self.frames.saturating_add(PENDING_FRAMES as u64)
            {
                self.last_estimate = Some(f);
            }
        } else if msg.key == keys.object() {
            slot!(ObjectObservation, object);
        } else if msg.key == keys.screw() {
            slot!(ControlScrew, screw);
        } else if msg.key == keys.leds(CameraSide::Left) || msg.key == keys.leds(CameraSide::Right)
        {
            match msg.decode::<LedMeasurement>() {
                Ok(m) => {
                    let (f, k) = (m.frame, m.side as usize);
                    pending.entry(f).or_default().leds[k] = Some(m);
                }
                Err(e) => dropped(&msg.key, &e),
            }
        }
    }

    pub fn result(&self, status: &Status) -> TaskResult {
        TaskResult {
            id: self.spec.id.clone(),
            controller: self.spec.controller,
            seed: self.spec.seed,
            state: status.state,
            sim_time_s: status.t,
            frames: status.frame,
            e_t_mm: status.e_t_mm,
            e_theta_rad: status.e_theta_rad,
            true_e_t_mm: status.true_e_t_mm,
            true_e_theta_rad: status.true_e_theta_rad,
            k1: self.k1,
            recording: self.spec.recording.clone(),
            error: status.error.clone(),
            measured_by: status.measured_by,
            unmeasured_reason: status.unmeasured_reason.clone(),
        }
    }
}

/// The gaze rule: why a target seen whole only from gazes farther than
/// `VIEW_GAZE_RAD` from the head's cannot confirm a grasp.
fn seen_far(object: Option<&ObjectObservation>) -> Option<String> {
    object
        .and_then(|o| o.view_gaze_rad)
        .filter(|&a| a > VIEW_GAZE_RAD)
        .map(|away| format!(
            "the target was seen whole from gazes {away:.2} rad away on average, and the cameras' depth error turns with the head"
        ))
}

/// Why a task ran out of time: what the controller still saw, and what
/// held the arm back.
fn timed_out(
    truth: &GroundTruth,
    screw: &ControlScrew,
    unmeasured: Option<&String>,
    calibrating: Option<&String>,
) -> String {
    let t = truth.t;
    let why = match (screw.error_m, screw.error_rad) {
        (Some(m), Some(r)) => format!(
            "timed out after {t:.2} s with the controller's error still {:.1} mm and {r:.3} rad",
            m * 1e3
        ),
        _ if screw.stale => format!("timed out after {t:.2} s with no estimate to servo on"),
        _ => format!("timed out after {t:.2} s without a target to servo to"),
    };
    held(why, truth, unmeasured, calibrating)
}

/// `why`, with what the cameras could not measure, what of the calibration
/// still moved and what held the arm back.
fn held(
    why: String,
    truth: &GroundTruth,
    unmeasured: Option<&String>,
    calibrating: Option<&String>,
) -> String {
    let why = match unmeasured {
        Some(blind) => format!("{why}; the cameras could not measure it: {blind}"),
        None => why,
    };
    let why = match calibrating {
        Some(moving) => format!("{why}; {moving}"),
        None => why,
    };
    match &truth.saturation {
        Some(held) => format!("{why}; the arm was held back: {held}"),
        None => why,
    }
}

/// The statuses a task's recorded messages give, frame by frame, computed
/// by the same code as the live supervisor; so e_T and e_θ come from the
/// recording alone. Frames that never completed are left out.
pub fn statuses_of(
    spec: &TaskSpec,
    messages: impl IntoIterator<Item = Incoming>,
) -> Result<Vec<Status>> {
    let mut sup = Supervisor::new(spec.clone(), Instant::now())?;
    let mut inits = Vec::new();
    for msg in messages {
        if msg.key == sup.keys.init()
            && let Ok(init) = msg.decode::<InitResult>()
            && !init.carried_on
        {
            inits.push(init);
        }
        sup.take(&msg);
    }
    // Each initialisation counts from its frame on, as it does live (it
    // comes before that frame's estimate).
    let mut inits = inits.into_iter().peekable();
    Ok(std::mem::take(&mut sup.pending)
        .into_iter()
        .filter(|(_, p)| p.missing().is_empty())
        .map(|(frame, p)| {
            while let Some(init) = inits.next_if(|i| i.frame <= frame) {
                sup.checks
                    .initialised(init.found, init.epoch, init.camera_correction.is_some());
            }
            let s = sup.status(&p);
            sup.last = Some(s.clone());
            s
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};
    use std::time::Duration;
    use vservo_schemas::codec::encode;

    fn spec() -> TaskSpec {
        TaskSpec {
            id: "t1".into(),
            controller: Controller::Hybrid,
            scenario: vservo_schemas::Preset::Table1.scenario(),
            seed: 1,
            clock: Clock::Lockstep,
            services: TASK_SERVICES.to_vec(),
            recording: None,
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
        }
    }

    fn incoming<T: vservo_schemas::codec::Message>(key: impl Into<String>, m: &T) -> Incoming {
        Incoming {
            key: key.into(),
            payload: encode(m).into(),
        }
    }

    /// One frame's inputs as the pipeline sends them: the gripper at
    /// `w_h_e`, the target at `w_h_o`, seen through the believed cameras
    /// (so the cameras are exact), the estimate on the truth.
    fn frame(frame: u64, w_h_e: &Isometry3<f64>, w_h_o: &Isometry3<f64>) -> Vec<Incoming> {
        let keys = TaskKeys::new("t1");
        let model = RobotModel::of_task(&spec()).unwrap();
        let t = frame as f64 * FRAME_DT_S;
        let a = w_h_o * Point3::origin();
        let gaze = Gaze::looking_at(&a);
        let w_h_c = gaze.w_h_c();
        let led = |i: usize| w_h_e * model.e_g[i];
        let leds = [CameraSide::Left, CameraSide::Right].map(|side| LedMeasurement {
            frame,
            t,
            side,
            gaze: [gaze.pan, gaze.tilt],
            leds: std::array::from_fn(|i| {
                let uv = model.rig.camera(side).project_w(&w_h_c, &led(i)).unwrap();
                Some([uv.x, uv.y])
            }),
            candidates: 6,
            epoch: 0,
        });
        let truth = GroundTruth {
            frame,
            t,
            w_h_e: Pose::from(w_h_e),
            w_h_g: Pose::from(&(w_h_e * model.e_h_g)),
            w_h_o: Pose::from(w_h_o),
            b_h_w: Pose::from(&Isometry3::identity()),
            g3: led(2).into(),
            g5: led(4).into(),
            a: a.into(),
            b: (w_h_o * Point3::new(0.0, 1.0, 0.0)).into(),
            visible: [[true; 6]; 2],
            joints_rad: [0.0; 6],
            arm_stopped: false,
            max_joint_speed: 0.0,
            saturation: None,
        };
        let estimate = Estimate {
            frame,
            t,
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
        let object = ObjectObservation {
            frame,
            t,
            a: Some(a.into()),
            b: Some(truth.b),
            w_h_o: Some(Pose::from(w_h_o)),
            gaze: [gaze.pan, gaze.tilt],
            view_gaze_rad: Some(0.0),
        };
        let screw = ControlScrew {
            frame,
            t,
            e_screw: Twist::default(),
            error_m: Some(0.03),
            error_rad: Some(0.0),
            converged: false,
            stale: false,
            searching: false,
        };
        vec![
            incoming(keys.truth(), &truth),
            incoming(keys.leds(CameraSide::Left), &leds[0]),
            incoming(keys.leds(CameraSide::Right), &leds[1]),
            incoming(keys.object(), &object),
            incoming(keys.estimate(), &estimate),
            incoming(keys.screw(), &screw),
        ]
    }

    fn scene() -> (Isometry3<f64>, Isometry3<f64>) {
        let w_h_o = Isometry3::from_parts(
            Translation3::new(0.05, 0.3, 0.6),
            UnitQuaternion::from_euler_angles(1.2, 0.1, 0.3),
        );
        let e_h_g = RobotModel::of_task(&spec()).unwrap().e_h_g;
        // The grasp frame 30 mm short of the target along W's x, turned 0.1 rad.
        let w_h_e = Isometry3::translation(-0.03, 0.0, 0.0)
            * w_h_o
            * Isometry3::rotation(nalgebra::Vector3::z() * 0.1)
            * e_h_g.inverse();
        (w_h_e, w_h_o)
    }

    #[test]
    fn a_frame_completes_with_its_last_input_and_the_cameras_measure_eqs_17_and_18() {
        let t0 = Instant::now();
        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let (w_h_e, w_h_o) = scene();
        let mut inputs = frame(1, &w_h_e, &w_h_o);
        // Inputs in any order; garbage on a key is dropped on the way.
        inputs.reverse();
        let last = inputs.pop().unwrap();
        for msg in &inputs {
            assert!(matches!(sup.on(Some(msg), t0), Step::Wait));
        }
        let garbage = Incoming {
            key: TaskKeys::new("t1").estimate().into(),
            payload: b"{not json".to_vec().into(),
        };
        assert!(matches!(sup.on(Some(&garbage), t0), Step::Wait));
        let Step::Status(s) = sup.on(Some(&last), t0) else {
            panic!("frame 1 completes")
        };
        assert_eq!((s.frame, s.state), (1, TaskState::Running));
        assert_eq!(s.measured_by, Some(MeasuredBy::Stereo), "{s:?}");
        let (measured, truth) = (s.e_t_mm.unwrap(), s.true_e_t_mm.unwrap());
        assert!(truth > 10.0, "{truth}");
        assert!(
            (measured - truth).abs() < 1e-6,
            "{measured} against {truth}"
        );
        let (measured, truth) = (s.e_theta_rad.unwrap(), s.true_e_theta_rad.unwrap());
        assert!(
            (measured - truth).abs() < 1e-9 && truth > 0.05,
            "{measured}, {truth}"
        );
        assert_eq!(s.visible, [6, 6]);
        // A frame is answered once.
        assert!(matches!(sup.on(Some(&last), t0), Step::Wait));
    }

    /// The status of the scene's first frame, its inputs changed by `edit`.
    fn status_of_edited_frame(edit: impl FnOnce(&mut [Incoming])) -> Status {
        let t0 = Instant::now();
        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let (w_h_e, w_h_o) = scene();
        let mut inputs = frame(1, &w_h_e, &w_h_o);
        edit(&mut inputs);
        let status = inputs.iter().map(|m| sup.on(Some(m), t0)).last().unwrap();
        let Step::Status(s) = status else {
            panic!("{status:?}")
        };
        s
    }

    /// Frames already judged, or far ahead, however many a peer sends, keep
    /// no real frame from completing.
    #[test]
    fn a_flood_of_old_and_far_frames_leaves_the_next_frame_to_complete() {
        let t0 = Instant::now();
        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let (w_h_e, w_h_o) = scene();
        let completes = |sup: &mut Supervisor, inputs: Vec<Incoming>| {
            inputs
                .iter()
                .map(|m| sup.on(Some(m), t0))
                .any(|s| matches!(s, Step::Status(_)))
        };
        assert!(completes(&mut sup, frame(300, &w_h_e, &w_h_o)));
        let screw: ControlScrew = frame(300, &w_h_e, &w_h_o)[5].decode().unwrap();
        let keys = TaskKeys::new("t1");
        for f in (0..=300).chain(5000..5300) {
            let forged = incoming(
                keys.screw(),
                &ControlScrew {
                    frame: f,
                    ..screw.clone()
                },
            );
            assert!(matches!(sup.on(Some(&forged), t0), Step::Wait));
        }
        assert!(sup.pending.len() <= PENDING_FRAMES);
        assert!(completes(&mut sup, frame(301, &w_h_e, &w_h_o)));
    }

    #[test]
    fn a_camera_that_sees_too_few_leds_leaves_the_measurement_null_with_why() {
        let s = status_of_edited_frame(|inputs| {
            let mut left: LedMeasurement = inputs[1].decode().unwrap();
            left.leds[..4].fill(None);
            inputs[1] = incoming(TaskKeys::new("t1").leds(CameraSide::Left), &left);
        });
        assert_eq!((s.e_t_mm, s.measured_by), (None, None));
        assert_eq!(
            s.unmeasured_reason.as_deref(),
            Some("the left camera sees 2 LEDs")
        );
        assert!(s.true_e_t_mm.is_some());
    }

    /// The gaze rule: a target seen whole only from gazes far from the
    /// head's carries another gaze's depth error, so it confirms nothing
    /// (its campaign scene, seed 31415's s0008, converges truly since its
    /// gripper is identified at first sight, and no longer reaches it).
    #[test]
    fn a_target_seen_from_gazes_far_from_the_heads_leaves_the_measurement_null_with_why() {
        let s = status_of_edited_frame(|inputs| {
            let mut object: ObjectObservation = inputs[3].decode().unwrap();
            object.view_gaze_rad = Some(VIEW_GAZE_RAD + 0.05);
            inputs[3] = incoming(TaskKeys::new("t1").object(), &object);
        });
        assert_eq!((s.e_t_mm, s.measured_by), (None, None));
        assert!(
            s.unmeasured_reason.as_deref().is_some_and(
                |w| w.contains(&format!("{:.2} rad away on average", VIEW_GAZE_RAD + 0.05))
            ),
            "{s:?}"
        );
    }

    /// `spec()` with `controller`; `frames` frames of the scene, each with
    /// `lit` LEDs in the left and right images and the screw's claim.
    fn run(controller: Controller, frames: &[([bool; 6], [bool; 6], bool)]) -> Vec<Status> {
        let frames: Vec<_> = frames.iter().map(|&(l, r, c)| (l, r, c, false)).collect();
        run_searching(controller, &frames)
    }

    /// As [`run`], with whether the controller is searching for a view.
    fn run_searching(
        controller: Controller,
        frames: &[([bool; 6], [bool; 6], bool, bool)],
    ) -> Vec<Status> {
        run_seen(controller, frames, |_, _| {})
    }

    /// As [`run_searching`], each frame's target observation changed by
    /// `seen` (given the frame's index).
    fn run_seen(
        controller: Controller,
        frames: &[([bool; 6], [bool; 6], bool, bool)],
        seen: impl Fn(usize, &mut ObjectObservation),
    ) -> Vec<Status> {
        let t0 = Instant::now();
        let spec = TaskSpec {
            controller,
            ..spec()
        };
        let mut sup = Supervisor::new(spec, t0).unwrap();
        let (w_h_e, w_h_o) = scene();
        let keys = TaskKeys::new("t1");
        let mut statuses = Vec::new();
        for (n, (left, right, converged, searching)) in frames.iter().enumerate() {
            let mut inputs = frame(n as u64 + 1, &w_h_e, &w_h_o);
            for (k, lit) in [(1, left), (2, right)] {
                let mut m: LedMeasurement = inputs[k].decode().unwrap();
                for (led, on) in m.leds.iter_mut().zip(lit) {
                    if !on {
                        *led = None;
                    }
                }
                inputs[k] = incoming(keys.leds(m.side), &m);
            }
            let mut object: ObjectObservation = inputs[3].decode().unwrap();
            seen(n, &mut object);
            inputs[3] = incoming(keys.object(), &object);
            let mut e: Estimate = inputs[4].decode().unwrap();
            e.controller = controller;
            e.gating = match (left.contains(&true), right.contains(&true)) {
                (true, true) => Gating::Stereo,
                (false, false) => Gating::Kinematic,
                _ => Gating::Monocular,
            };
            inputs[4] = incoming(keys.estimate(), &e);
            let mut screw: ControlScrew = inputs[5].decode().unwrap();
            screw.converged = *converged;
            screw.searching = *searching;
            inputs[5] = incoming(keys.screw(), &screw);
            for msg in &inputs {
                match sup.on(Some(msg), t0) {
                    Step::Status(s) | Step::End(s) => statuses.push(s),
                    Step::Wait => {}
                }
            }
        }
        statuses
    }

    #[test]
    fn one_camera_carries_an_agreement_for_ecl_only_while_nothing_in_stereo_since_gainsaid_it() {
        let all = [true; 6];
        // G2, G5 and G6 lie nearly on a line: seen, they confirm nothing.
        let thin = [false, true, false, false, true, true];
        let none = [false; 6];
        let settled = crate::checks::SETTLED_FRAMES as usize;
        let mut frames = vec![(all, all, false); settled];
        frames.push((all, none, true));
        let carried = run(Controller::Ecl, &frames);
        assert_eq!(
            carried.last().unwrap().state,
            TaskState::Converged,
            "{:?}",
            carried.last()
        );
        // The same, with frames between where both cameras saw LEDs on a line.
        frames.truncate(settled);
        frames.extend([(thin, thin, false); 10]);
        frames.push((all, none, true));
        let lapsed = run(Controller::Ecl, &frames);
        let last = lapsed.last().unwrap();
        assert_eq!(last.state, TaskState::Running, "{last:?}");
        assert_eq!(
            last.unmeasured_reason.as_deref(),
            Some("the right camera sees 0 LEDs")
        );
        // The hybrid's kinematics carry it through such frames.
        let hybrid = run(Controller::Hybrid, &frames);
        assert_eq!(hybrid.last().unwrap().state, TaskState::Converged);
    }

    #[test]
    fn an_unconfirmed_claim_fails_saying_why_one_camera_could_not_carry_it() {
        let (all, none) = ([true; 6], [false; 6]);
        let unconfirmed = UNCONFIRMED_FRAMES as usize;
        let error = |frames: &[([bool; 6], [bool; 6], bool)]| {
            let last = run(Controller::HybridVerge, frames).pop().unwrap();
            assert_eq!(last.state, TaskState::Failed, "{last:?}");
            last.error.unwrap()
        };
        let settled = SETTLED_FRAMES as usize;
        let cases = [
            // A second of stereo, then the right camera blind under the claim.
            (
                vec![(all, all, false, 25), (all, none, true, unconfirmed)],
                "the cameras cannot confirm it: the right camera sees 0 LEDs; one camera carries an estimate on only after 3.0 s of consistent stereo, and the filter had 1.00 s",
            ),
            // Settled and agreed, then blind longer than the agreement lasts.
            (
                vec![
                    (all, all, false, settled),
                    (all, none, false, AGREED_FRAMES as usize),
                    (all, none, true, unconfirmed),
                ],
                "the estimate last agreed with a stereo measurement 15.0 s ago, more than the 10 s one camera carries it",
            ),
            // Settled and agreed, then one camera with three LEDs.
            (
                vec![
                    (all, all, false, settled),
                    (
                        [true, true, true, false, false, false],
                        none,
                        true,
                        unconfirmed,
                    ),
                ],
                "one camera sees only 3 LEDs, which fix its pose's depth too loosely to carry the estimate on (it takes 4)",
            ),
            // Neither camera sees 3 LEDs: nothing carries the estimate.
            (
                vec![(all, all, false, settled), (none, none, true, unconfirmed)],
                "no camera sees the 3 LEDs that would carry the estimate on",
            ),
        ];
        for (spans, says) in cases {
            let frames: Vec<_> = spans
                .iter()
                .flat_map(|&(l, r, claim, n)| std::iter::repeat_n((l, r, claim), n))
                .collect();
            let e = error(&frames);
            assert!(e.ends_with(says), "{e}");
        }
    }

    /// The gaze rule binds a claim one camera carries: settled and agreed
    /// in stereo, then the target's view turned far from the head's gaze
    /// (seed 424242's s0063), the claim is not confirmed and fails.
    #[test]
    fn one_camera_carries_no_claim_on_a_target_seen_from_far_gazes() {
        let (all, none) = ([true; 6], [false; 6]);
        let settled = SETTLED_FRAMES as usize;
        let frames: Vec<_> = std::iter::repeat_n((all, all, false, false), settled)
            .chain(std::iter::repeat_n(
                (all, none, true, false),
                UNCONFIRMED_FRAMES as usize,
            ))
            .collect();
        let near = run_seen(Controller::HybridVerge, &frames, |_, _| {});
        assert_eq!(near.last().unwrap().state, TaskState::Converged);
        let far = run_seen(Controller::HybridVerge, &frames, |n, o| {
            if n >= settled {
                o.view_gaze_rad = Some(VIEW_GAZE_RAD + 0.07);
            }
        });
        assert!(
            far.iter().all(|s| s.state != TaskState::Converged),
            "{:?}",
            far.iter().find(|s| s.state == TaskState::Converged)
        );
        let last = far.last().unwrap();
        assert_eq!(last.state, TaskState::Failed, "{last:?}");
        let error = last.error.as_deref().unwrap();
        assert!(
            error.ends_with(&format!(
                "the target was seen whole from gazes {:.2} rad away on average, and the cameras' depth error turns with the head",
                VIEW_GAZE_RAD + 0.07
            )),
            "{error}"
        );
    }

    #[test]
    fn an_unconfirmed_claim_waits_while_the_head_searches_for_a_view() {
        let (all, none) = ([true; 6], [false; 6]);
        let unconfirmed = UNCONFIRMED_FRAMES as usize;
        let span = |l, r, claim, searching, n| std::iter::repeat_n((l, r, claim, searching), n);
        // A second of stereo, then the right camera blind under the claim
        // through three times the frames a claim has, searching; then the
        // round over, the claim has its frames to be confirmed, no more.
        let last = |after: usize| {
            let frames: Vec<_> = span(all, all, false, false, 25)
                .chain(span(all, none, true, true, 3 * unconfirmed))
                .chain(span(all, none, true, false, after))
                .collect();
            run_searching(Controller::HybridVerge, &frames)
                .pop()
                .unwrap()
        };
        for after in [0, unconfirmed - 1] {
            let s = last(after);
            assert_eq!(s.state, TaskState::Running, "{after}: {s:?}");
        }
        let s = last(unconfirmed);
        assert_eq!(s.state, TaskState::Failed, "{s:?}");
        let error = s.error.as_deref().unwrap();
        assert!(error.contains("the cameras cannot confirm it"), "{error}");
    }

    #[test]
    fn a_fault_a_cancel_a_service_gone_and_a_stall_each_end_the_task_saying_why() {
        let keys = TaskKeys::new("t1");
        let t0 = Instant::now();
        let ended = |step: Step| match step {
            Step::End(s) => (s.state, s.error.unwrap_or_default()),
            other => panic!("{other:?}"),
        };
        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let fault = Fault {
            service: "vision".into(),
            message: "no camera".into(),
        };
        assert_eq!(
            ended(sup.on(Some(&incoming(keys.fault(), &fault)), t0)),
            (TaskState::Failed, "vision: no camera".into())
        );

        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let cancel = incoming(
            keys.cancel(),
            &Ready {
                service: "api".into(),
            },
        );
        assert_eq!(
            ended(sup.on(Some(&cancel), t0)),
            (TaskState::Cancelled, "cancelled".into())
        );

        // A service's token going waits a grace for its Fault, then fails.
        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let gone = Incoming {
            key: keys.alive(Service::Fusion),
            payload: Vec::new().into(),
        };
        assert!(matches!(sup.on(Some(&gone), t0), Step::Wait));
        assert!(matches!(
            sup.on(None, t0 + SERVICE_GONE_GRACE / 2),
            Step::Wait
        ));
        let (state, why) = ended(sup.on(None, t0 + SERVICE_GONE_GRACE));
        assert_eq!(state, TaskState::Failed);
        assert!(why.starts_with("the fusion service stopped"), "{why}");

        // A frame that never completes: stalled, naming what never came.
        let mut sup = Supervisor::new(spec(), t0).unwrap();
        let (w_h_e, w_h_o) = scene();
        for msg in &frame(1, &w_h_e, &w_h_o)[..5] {
            assert!(matches!(sup.on(Some(msg), t0), Step::Wait));
        }
        assert!(matches!(sup.on(None, t0 + STALL * 6), Step::Wait));
        let (state, why) = ended(sup.on(None, t0 + STALL * 6 + Duration::from_millis(1)));
        assert_eq!(state, TaskState::Failed);
        assert_eq!(
            why,
            "stalled at frame 1 for 30s: no screw from control (are the services running?)"
        );
    }
}
