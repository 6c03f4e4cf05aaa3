//! The task supervisor: starts a task (announces it until every service is
//! ready), measures it each frame with the paper's e_T and e_θ (eqs. 17 and
//! 18) from stereo reconstructions averaged over ten frames and from the
//! ground truth, and ends it: converged, timed out, failed or cancelled.

use std::collections::{HashSet, VecDeque};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use nalgebra::{Point2, Point3};
use vservo_bus::zenoh::Session;
use vservo_bus::{Inbox, Incoming, dropped, put};
use vservo_geometry::similarity_fit;
use vservo_model::{Camera, FRAME_DT_S, Gaze, RobotModel, StereoRig};
use vservo_schemas::CameraSide;
use vservo_schemas::keys::TaskKeys;
use vservo_schemas::messages::*;
use vservo_vision::triangulate;

pub mod checks;
pub use checks::Checks;

pub const NAME: vservo_schemas::messages::Service = vservo_schemas::messages::Service::Supervisor;
/// The services every task needs, in pipeline order.
pub const TASK_SERVICES: [Service; 5] = [
    Service::Sim,
    Service::Vision,
    Service::Fusion,
    Service::Control,
    Service::Supervisor,
];
/// Reconstructions averaged for e_T and e_θ, as in the paper.
pub const AVERAGED_FRAMES: usize = 10;
/// The LEDs both cameras triangulate must fit the scaled LED model within
/// this RMS (m); a wrong association or a merge with clutter does not.
pub const SHAPE_TOLERANCE_M: f64 = 0.008;
/// The LEDs both cameras triangulate must fix the grasp line's direction:
/// a millimetre of error at each turns it by about 1 mm / lever, and
/// below this lever (m) by more than `CONFIRM_RAD` allows. Every set of
/// three or four LEDs that lies nearly on a line (G2, G5, G6 at 4 mm; G1,
/// G3, G4 at 8 mm, up to G2, G3, G4 at 17 mm) is below it, every other
/// set above 27 mm. A campaign scene's ECL converged 7.2 mm and 0.17 rad
/// off on G1, G3 and G4 through a baseline 1.47 times too long, the
/// cameras measuring 0.8 mm and 0.02 rad.
pub const MIN_LEVER_M: f64 = 0.02;
/// A lockstep task that makes no progress for this long has failed.
pub const STALL: Duration = Duration::from_secs(5);
/// Incomplete frames the live supervisor holds: 10 s at 25 Hz.
const PENDING_FRAMES: usize = 250;
/// A task whose estimate has had no measurement for this many frames (2 s)
/// has lost the gripper.
pub const LOST_FRAMES: u64 = 50;
/// A converged claim that the task's own checks doubt for this many frames
/// (2 s) fails the task, naming the doubt.
pub const DOUBT_FRAMES: u32 = 50;
/// A converged claim that the cameras cannot measure (a camera blind, the
/// LEDs hidden) fails the task after this many frames (5 s): long enough
/// for an occlusion to pass.
pub const UNCONFIRMED_FRAMES: u32 = 125;
/// The estimate agrees with the cameras when its G3 and G5 lie this close
/// to the measured ones (m); one camera's LEDs then carry that agreement
/// for `AGREED_FRAMES` (10 s), as the paper's hybrid filter does through an
/// occlusion, provided the filter had settled in stereo first (without,
/// K1 frozen early let 12 mm pass: a campaign scene blind from 0.9 s).
/// Their line must also agree within `AGREE_RAD`, since e_θ rests on it:
/// two points 4 mm off each could turn it by a tenth of a radian.
pub const AGREE_M: f64 = 0.004;
pub const AGREE_RAD: f64 = 0.02;
pub const AGREED_FRAMES: u64 = 250;
/// A target seen whole from gazes farther than this from the head's, on
/// average (rad), cannot confirm a grasp: the cameras' depth error turns
/// with the head, and the target carries it turned by that angle while the
/// gripper seen now does not. 2 % of depth error at the target's 0.6 m,
/// turned by 0.3 rad, is 3.6 mm. Seed 31415's s0008, its target seen only
/// as the head first turned to it, 0.49 rad away, converged 9.5 mm truly
/// off while the cameras measured 0.4 mm; the other converged tasks on
/// seeds 1 and 31415 rested on views up to 0.30 rad away (one at 0.42) and
/// were right to 2.2 mm.
pub const VIEW_GAZE_RAD: f64 = 0.3;
/// A task that has not found its target in this many frames (16 s), the
/// gripper having risen clear of it and the head having searched round
/// home, fails naming what is missing.
pub const TARGETLESS_FRAMES: u32 = 400;
/// How long the supervisor waits, after a service's token went, for a Fault
/// naming the cause before it fails the task itself.
pub const SERVICE_GONE_GRACE: Duration = Duration::from_secs(1);
/// How long a follower waits for a result after the supervisor's token went.
pub const GONE_GRACE: Duration = Duration::from_millis(500);
/// A realtime task fails when the estimates fall this many frames behind.
pub const REALTIME_LAG_FRAMES: u64 = 12;

/// Eq. 17: e_T = |½(Ĝ3 + Ĝ5) − Â|.
pub fn e_t(g3: &Point3<f64>, g5: &Point3<f64>, a: &Point3<f64>) -> f64 {
    (nalgebra::center(g3, g5) - a).norm()
}

/// Eq. 18: e_θ, the angle between the lines (Â, B̂) and (Ĝ3, Ĝ5).
pub fn e_theta(g3: &Point3<f64>, g5: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let (g, o) = (g5 - g3, b - a);
    (g.dot(&o) / (g.norm() * o.norm())).clamp(-1.0, 1.0).acos()
}

/// Whether estimated grasp LEDs (G3, G5) agree with measured ones: each
/// within `AGREE_M`, their line within `AGREE_RAD`.
pub fn agrees(estimated: &[Point3<f64>; 2], measured: &[Point3<f64>; 2]) -> bool {
    let off = [0, 1].map(|k| (estimated[k] - measured[k]).norm());
    let turned = (estimated[1] - estimated[0]).angle(&(measured[1] - measured[0]));
    off.iter().all(|d| *d < AGREE_M) && turned < AGREE_RAD
}

/// The four reconstructed points of one frame: G3, G5, A, B.
pub type Points = [Point3<f64>; 4];

/// e_T (m) and e_θ (rad) of points averaged over frames.
pub fn errors<'a>(frames: impl Iterator<Item = &'a Points>) -> Option<(f64, f64)> {
    let (mut sum, mut n) = ([nalgebra::Vector3::zeros(); 4], 0usize);
    for p in frames {
        for (s, x) in sum.iter_mut().zip(p) {
            *s += x.coords;
        }
        n += 1;
    }
    if n == 0 {
        return None;
    }
    let [g3, g5, a, b] = sum.map(|s| Point3::from(s / n as f64));
    Some((e_t(&g3, &g5, &a), e_theta(&g3, &g5, &a, &b)))
}

/// How well LEDs at `model` (in E) fix the direction of a line along
/// `line` when fitted: with an error ε at each, the line turns by about
/// ε / lever (m). The fit's rotation error has covariance ε² M⁻¹, M the
/// points' inertia about their centroid; the line turns with the part of it
/// across the line.
pub fn grasp_lever(model: &[Point3<f64>], line: &nalgebra::Vector3<f64>) -> f64 {
    let centroid = model
        .iter()
        .fold(nalgebra::Vector3::zeros(), |s, p| s + p.coords)
        / model.len().max(1) as f64;
    let inertia = model.iter().fold(nalgebra::Matrix3::zeros(), |m, p| {
        let q = p.coords - centroid;
        m + nalgebra::Matrix3::identity() * q.norm_squared() - q * q.transpose()
    });
    let Some(inverse) = inertia.try_inverse() else {
        return 0.0;
    };
    let d = line.normalize();
    let across = nalgebra::Matrix3::identity() - d * d.transpose();
    let spread = (across * inverse * across).trace();
    if spread > 0.0 {
        1.0 / spread.sqrt()
    } else {
        0.0
    }
}

/// Checks a task and announces it until every service it lists is ready.
pub async fn launch(session: &Session, spec: &TaskSpec, timeout: Duration) -> Result<()> {
    RobotModel::of_task(spec).context("the task's calibration")?;
    let keys = TaskKeys::new(&spec.id);
    let mut inbox = Inbox::subscribe(session, &[&keys.ready_all(), &keys.fault()]).await?;
    let mut waiting: HashSet<Service> = spec.services.iter().copied().collect();
    let deadline = Instant::now() + timeout;
    while !waiting.is_empty() {
        if Instant::now() > deadline {
            let mut missing: Vec<_> = waiting.into_iter().map(Service::name).collect();
            missing.sort();
            bail!(
                "services not ready within {timeout:?}: {} (are they running and connected?)",
                missing.join(", ")
            );
        }
        put(session, &keys.task(), spec).await?;
        let until = Instant::now() + Duration::from_millis(200);
        while let Some(msg) = inbox
            .next(until.saturating_duration_since(Instant::now()))
            .await
        {
            if msg.key == keys.fault() {
                if let Ok(f) = msg.decode::<Fault>() {
                    bail!("{} could not start the task: {}", f.service, f.message);
                }
            } else if let Ok(r) = msg.decode::<Ready>()
                && let Some(s) = Service::from_name(&r.service)
            {
                waiting.remove(&s);
                // Start at once, not at the end of the announcement's window.
                if waiting.is_empty() {
                    break;
                }
            }
        }
    }
    put(
        session,
        &keys.start(),
        &Start {
            services: spec.services.clone(),
        },
    )
    .await
}

pub async fn serve(session: Session, placement: vservo_bus::Placement) -> Result<()> {
    vservo_bus::serve(session, NAME, placement, run_task).await
}

/// Runs a task from outside the pipeline: launches it, hands every status to
/// `on_status` and returns the result.
pub async fn follow(
    session: &Session,
    spec: &TaskSpec,
    mut on_status: impl FnMut(&Status),
) -> Result<TaskResult> {
    let keys = TaskKeys::new(&spec.id);
    // The supervisor's token goes when its process does: then no result
    // will come, and the task must not hold its caller forever.
    let mut inbox = Inbox::subscribe_watching(
        session,
        &[&keys.status(), &keys.result()],
        &keys.alive(NAME),
    )
    .await?;
    launch(session, spec, Duration::from_secs(20)).await?;
    loop {
        let msg = inbox.recv().await.context("the Zenoh session closed")?;
        if keys.alive_service(&msg.key).is_some() {
            // The token's removal may overtake the result it follows
            // (declarations travel ahead of data): wait for that first.
            let until = Instant::now() + GONE_GRACE;
            while let Some(msg) = inbox
                .next(until.saturating_duration_since(Instant::now()))
                .await
            {
                if msg.key == keys.result() {
                    if let Ok(r) = msg.decode::<TaskResult>() {
                        return Ok(r);
                    }
                } else if let Ok(s) = msg.decode::<Status>() {
                    on_status(&s);
                }
            }
            // The rest of the pipeline still runs the task: stop it.
            let _ = cancel(session, &spec.id, "follow").await;
            bail!(
                "the {NAME} service stopped during the task, or the link to it went down (its liveliness token went away); the task was cancelled"
            );
        }
        if msg.key == keys.status() {
            match msg.decode::<Status>() {
                Ok(s) => on_status(&s),
                Err(e) => dropped(&msg.key, &e),
            }
        } else {
            match msg.decode::<TaskResult>() {
                Ok(r) => return Ok(r),
                Err(e) => dropped(&msg.key, &e),
            }
        }
    }
}

/// Asks every service of a task to stop; the supervisor ends it `cancelled`.
pub async fn cancel(session: &Session, id: &str, by: &str) -> Result<()> {
    put(
        session,
        &TaskKeys::new(id).cancel(),
        &Ready { service: by.into() },
    )
    .await
}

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

struct Supervisor {
    spec: TaskSpec,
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
    /// The last frame whose estimate agreed with the cameras' measurement.
    agreed_frame: Option<u64>,
}

impl Supervisor {
    fn new(spec: TaskSpec) -> Result<Supervisor> {
        let model = RobotModel::of_task(&spec).context("the task's calibration")?;
        Ok(Supervisor {
            checks: Checks::new(spec.controller, &spec.filter),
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
            agreed_frame: None,
        })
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
        if let Some(away) = object
            .and_then(|o| o.view_gaze_rad)
            .filter(|&a| a > VIEW_GAZE_RAD)
        {
            return Err(format!(
                "the target was seen whole from gazes {away:.2} rad away on average, and the cameras' depth error turns with the head"
            ));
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
        let now = self.reconstruct(p);
        if let Ok(points) = &now {
            self.agreement(estimate, points);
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
            Err(why) if screw.converged && checked.is_none() && !self.vouched(estimate) => {
                Some(format!("the cameras cannot confirm it: {why}"))
            }
            _ => None,
        };
        self.doubted = if checked.is_some() {
            self.doubted + 1
        } else {
            0
        };
        self.unconfirmed = match (&now, &unconfirmed) {
            (Ok(_), _) => 0,
            (Err(_), Some(_)) => self.unconfirmed + 1,
            (Err(_), None) => self.unconfirmed,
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
        } else if let Some(missing) = self.targetless(p) {
            (TaskState::Failed, Some(missing))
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
        let visible = [0, 1].map(|k| {
            p.leds[k]
                .as_ref()
                .map_or(0, |m| m.leds.iter().flatten().count())
        });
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
            doubt: self.checks.inconsistency(),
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
    /// trusted: it settled in stereo, agreed with a stereo measurement in
    /// the last `AGREED_FRAMES`, and now one camera's LEDs back it, or both
    /// cameras' LEDs that lie nearly on a line back a hybrid estimate, which
    /// the kinematics carry. ECL has nothing else: its estimate is that fit.
    fn vouched(&self, estimate: &Estimate) -> bool {
        let carried = estimate.gating == Gating::Monocular
            || (self.thin
                && matches!(
                    self.spec.controller,
                    Controller::Hybrid | Controller::HybridVerge
                ));
        carried
            && self.checks.settled()
            && self
                .agreed_frame
                .is_some_and(|f| f.saturating_add(AGREED_FRAMES) >= estimate.frame)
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
        let mut s = self.last.clone().unwrap_or(Status {
            frame: self.frames,
            t: 0.0,
            state,
            e_t_mm: None,
            e_theta_rad: None,
            true_e_t_mm: None,
            true_e_theta_rad: None,
            k1: None,
            visible: [0; 2],
            gating: Gating::None,
            error: None,
            measured_by: None,
            unmeasured_reason: Some("no frame was measured".into()),
            doubt: None,
        });
        s.state = state;
        s.error = reason;
        s
    }

    fn result(&self, status: &Status) -> TaskResult {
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

fn take(
    pending: &mut std::collections::BTreeMap<u64, Pending>,
    msg: &Incoming,
    keys: &TaskKeys,
) -> Option<u64> {
    macro_rules! slot {
        ($t:ty, $field:ident) => {
            match msg.decode::<$t>() {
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
        slot!(GroundTruth, truth)
    } else if msg.key == keys.estimate() {
        slot!(Estimate, estimate)
    } else if msg.key == keys.object() {
        slot!(ObjectObservation, object)
    } else if msg.key == keys.screw() {
        slot!(ControlScrew, screw)
    } else if msg.key == keys.leds(CameraSide::Left) || msg.key == keys.leds(CameraSide::Right) {
        match msg.decode::<LedMeasurement>() {
            Ok(m) => {
                let (f, k) = (m.frame, m.side as usize);
                pending.entry(f).or_default().leds[k] = Some(m);
                Some(f)
            }
            Err(e) => {
                dropped(&msg.key, &e);
                None
            }
        }
    } else {
        None
    }
}

async fn run_task(session: Session, spec: TaskSpec) -> Result<()> {
    let keys = TaskKeys::new(&spec.id);
    let mut inbox = Inbox::listen_watching(
        &session,
        &keys,
        NAME,
        &[
            &keys.truth(),
            &keys.estimate(),
            &keys.object(),
            &keys.screw(),
            &keys.leds(CameraSide::Left),
            &keys.leds(CameraSide::Right),
            &keys.init(),
            &keys.fault(),
            &keys.cancel(),
        ],
        &keys.alive_all(),
    )
    .await?;
    // Services whose liveliness token went, and when: a Fault they sent
    // first (it may arrive after the token's removal) names the cause.
    let mut gone: Vec<(String, Instant)> = Vec::new();
    let mut sup = Supervisor::new(spec)?;
    let mut pending = std::collections::BTreeMap::<u64, Pending>::new();
    let mut last_estimate = None;
    let mut last_progress = Instant::now();
    let mut unmeasured = 0;
    let lockstep = sup.spec.clock == Clock::Lockstep;
    let end = loop {
        let msg = inbox.next(Duration::from_millis(250)).await;
        if let Some((service, _)) = gone
            .iter()
            .find(|(_, at)| at.elapsed() >= SERVICE_GONE_GRACE)
        {
            break sup.ended(
                TaskState::Failed,
                Some(format!(
                    "the {service} service stopped during the task, or the link to it went down (its liveliness token went away); the arm was stopped"
                )),
            );
        }
        if let Some(msg) = &msg {
            if let Some(service) = keys.alive_service(&msg.key) {
                if service != NAME && sup.spec.services.contains(&service) {
                    tracing::warn!(task = %sup.spec.id, service = %service, "its liveliness token went away");
                    gone.push((service.to_string(), Instant::now()));
                }
                continue;
            }
            if msg.ends_task(&keys) {
                break sup.ended(TaskState::Cancelled, Some("cancelled".into()));
            }
            if msg.key == keys.fault() {
                match msg.decode::<Fault>() {
                    Ok(f) => {
                        break sup.ended(
                            TaskState::Failed,
                            Some(format!("{}: {}", f.service, f.message)),
                        );
                    }
                    Err(e) => dropped(&msg.key, &e),
                }
            }
            if msg.key == keys.estimate()
                && let Ok(e) = msg.decode::<Estimate>()
            {
                last_estimate = Some(e.frame);
            }
            if msg.key == keys.init() {
                match msg.decode::<InitResult>() {
                    Ok(init) => sup.checks.initialised(
                        init.found,
                        init.epoch,
                        init.camera_correction.is_some(),
                    ),
                    Err(e) => dropped(&msg.key, &e),
                }
            }
            take(&mut pending, msg, &keys);
            // Frames far ahead never complete (a forger's): the map keeps the
            // nearest, so that no peer can grow it without end.
            while pending.len() > PENDING_FRAMES {
                pending.pop_last();
            }
        }
        // Frames complete in order; in realtime an incomplete older frame
        // is dropped once a newer one completes.
        let complete = pending
            .iter()
            .find(|(_, p)| p.missing().is_empty())
            .map(|(f, _)| *f);
        if let Some(frame) = complete {
            let p = pending.remove(&frame).expect("present");
            pending.retain(|f, _| *f > frame);
            last_progress = Instant::now();
            let status = sup.status(&p);
            tracing::debug!(
                task = %sup.spec.id, frame, gating = %status.gating, visible = ?status.visible,
                e_t_mm = ?status.e_t_mm, true_e_t_mm = ?status.true_e_t_mm, error_m = ?p.screw.as_ref().and_then(|s| s.error_m),
                "status"
            );
            sup.last = Some(status.clone());
            if status.state.is_final() {
                break status;
            }
            unmeasured = if status.gating == Gating::None {
                unmeasured + 1
            } else {
                0
            };
            if unmeasured >= LOST_FRAMES {
                let reason = format!(
                    "lost the gripper: no LED or kinematic measurement for {LOST_FRAMES} frames \
                     (since t = {:.2} s); the arm was stopped",
                    status.t - (LOST_FRAMES - 1) as f64 * FRAME_DT_S
                );
                break sup.ended(TaskState::Failed, Some(reason));
            }
            put(&session, &keys.status(), &status).await?;
            continue;
        }
        // Realtime: the newest truth shows how far the estimates lag.
        let newest_truth = pending
            .iter()
            .rev()
            .find_map(|(f, p)| p.truth.as_ref().map(|_| *f));
        if !lockstep
            && let Some(t) = newest_truth
            && t > last_estimate.unwrap_or(0) + REALTIME_LAG_FRAMES
            && last_estimate.is_some()
        {
            let reason = format!(
                "no estimate from fusion since frame {} ({} frames behind); the arm was stopped",
                last_estimate.unwrap_or(0),
                t - last_estimate.unwrap_or(0)
            );
            break sup.ended(TaskState::Failed, Some(reason));
        }
        // The first frame waits for the initialisation too.
        let patience = if sup.last.is_some() { STALL } else { STALL * 6 };
        if last_progress.elapsed() > patience {
            let (frame, missing) = pending
                .iter()
                .next()
                .map(|(f, p)| (*f, p.missing().join(", ")))
                .unwrap_or((sup.frames + 1, "message at all".into()));
            let reason = format!(
                "stalled at frame {frame} for {patience:?}: no {missing} (are the services running?)"
            );
            break sup.ended(TaskState::Failed, Some(reason));
        }
    };
    put(&session, &keys.status(), &end).await?;
    put(&session, &keys.result(), &sup.result(&end)).await?;
    Ok(())
}

/// The statuses a task's recorded messages give, frame by frame, computed
/// by the same code as the live supervisor; so e_T and e_θ come from the
/// recording alone. Frames that never completed are left out.
pub fn statuses_of(
    spec: &TaskSpec,
    messages: impl IntoIterator<Item = Incoming>,
) -> Result<Vec<Status>> {
    let keys = TaskKeys::new(&spec.id);
    let mut sup = Supervisor::new(spec.clone())?;
    let mut pending = std::collections::BTreeMap::<u64, Pending>::new();
    let mut inits = Vec::new();
    for msg in messages {
        if msg.key == keys.init()
            && let Ok(init) = msg.decode::<InitResult>()
        {
            inits.push(init);
        }
        take(&mut pending, &msg, &keys);
    }
    // Each initialisation counts from its frame on, as it does live (it
    // comes before that frame's estimate).
    let mut inits = inits.into_iter().peekable();
    Ok(pending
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

    #[test]
    fn eq17_and_eq18() {
        let (g3, g5) = (Point3::new(0.0, -0.03, 0.0), Point3::new(0.0, 0.03, 0.0));
        let (a, b) = (
            Point3::new(0.0, 0.0, 0.004),
            Point3::new(0.0, 0.06, 0.004 + 0.06 * 0.1f64.tan()),
        );
        assert!((e_t(&g3, &g5, &a) - 0.004).abs() < 1e-15);
        assert!((e_theta(&g3, &g5, &a, &b) - 0.1).abs() < 1e-12);
    }

    #[test]
    fn leds_nearly_on_a_line_cannot_fix_the_grasp_line() {
        let e_g = vservo_model::Gripper::default().e_g();
        let line = e_g[4] - e_g[2];
        let lever =
            |set: &[usize]| grasp_lever(&set.iter().map(|&i| e_g[i]).collect::<Vec<_>>(), &line);
        assert!(
            lever(&[0, 1, 2, 3, 4, 5]) > 0.06,
            "{}",
            lever(&[0, 1, 2, 3, 4, 5])
        );
        // G1, G3 and G4: the forefinger and the post, 1 cm off one line.
        assert!(
            (0.006..0.01).contains(&lever(&[0, 2, 3])),
            "{}",
            lever(&[0, 2, 3])
        );
        assert!(lever(&[0, 2, 3]) < MIN_LEVER_M);
        assert!(lever(&[1, 2, 3]) < MIN_LEVER_M);
        assert!(lever(&[0, 1, 2]) > MIN_LEVER_M);
        assert!(lever(&[2, 3, 4]) > MIN_LEVER_M);
        // Every set of three or more is on one side of the threshold with room.
        for mask in 0u32..64 {
            let set: Vec<usize> = (0..6).filter(|i| mask & (1 << i) != 0).collect();
            if set.len() >= 3 {
                let l = lever(&set);
                assert!(!(0.018..0.026).contains(&l), "{set:?}: lever {l}");
            }
        }
        // A line through the points leaves nothing to fix the turn about it.
        let collinear = [
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(0.0, 0.0, 0.1),
            Point3::new(0.0, 0.0, 0.2),
        ];
        assert_eq!(grasp_lever(&collinear, &nalgebra::Vector3::y()), 0.0);
    }

    #[test]
    fn grasp_leds_agree_in_place_and_in_line() {
        let e_g = vservo_model::Gripper::default().e_g();
        let (g3, g5) = (e_g[2], e_g[4]);
        assert!(agrees(&[g3, g5], &[g3, g5]));
        // Each 3 mm off, within AGREE_M, but in opposite directions across
        // the line: it turns by more than e_θ may be wrong by.
        let across = (g5 - g3).cross(&nalgebra::Vector3::z()).normalize() * 0.003;
        let turned = [g3 + across, g5 - across];
        assert!((g5 - g3).angle(&(turned[1] - turned[0])) > AGREE_RAD);
        assert!(!agrees(&[g3, g5], &turned));
        // Both moved 3 mm the same way: in line, and each near enough.
        assert!(agrees(&[g3, g5], &[g3 + across, g5 + across]));
        assert!(!agrees(&[g3, g5], &[g3 + across * 2.0, g5 + across * 2.0]));
    }
}
