//! The task's own checks that a converged claim must pass: the estimator
//! never vouches for itself. A claim is doubted when the estimate rests on
//! no calibrated view of the gripper, when the filter's innovations leave
//! their χ² band, when a calibration correction strays beyond what its prior
//! allows, or when the cameras measure a larger error than the controller
//! believes.

use std::collections::VecDeque;

use vservo_fusion::state::{DIM, FOCAL, SCALE, VERGE};
use vservo_fusion::{FilterConfig, chi_square_band};
use vservo_schemas::messages::{ControlScrew, Controller, Estimate, Gating};

/// Frames over which the innovations are judged.
pub const NIS_WINDOW: usize = 25;
/// A frame's NIS is out of band above the 99 % quantile of its χ²...
const NIS_COVERAGE: f64 = 0.98;
/// ...and the filter is inconsistent when this share of the window is.
const NIS_OUT_SHARE: f64 = 0.5;
/// Stereo frames that calibrate the hand-eye transform when the
/// initialisation did not (1 s).
pub const CALIBRATING_FRAMES: u32 = 25;
/// Stereo frames (3 s) after which one camera may carry the estimate on,
/// counted since its innovations last left their band: a misfit the
/// filter absorbed bends K1 and the cameras' corrections, and the bend
/// stays once the misfit has gone (a campaign scene: a misfit of 50
/// frames took K1 from 1.21 to 1.17, and one camera then converged 6 mm
/// truly off).
pub const SETTLED_FRAMES: u32 = 75;
/// A claim stands only on a calibration that has settled: over the last
/// `SETTLE_FRAMES` (2 s) K1, δν and δf each moved less than `SETTLE_SIGMAS`
/// of its σ now. A filter overconfident in a wrong calibration walks it
/// many σ, and the cameras look through δν and δf as they walk (a campaign
/// scene, one camera covered for 8 s: K1 from 1.67 to 1.11 at σ 0.004
/// through the last 20 s, claimed at 29.9 s with K1 8 σ and δν 7.5 σ from
/// 2 s before, 0.072 rad truly off while the cameras measured 0.040).
/// Claims of 31 converged campaign scenes moved 0 to 6.4 σ; those over 5
/// wait for the calibration to settle.
pub const SETTLE_FRAMES: usize = 50;
pub const SETTLE_SIGMAS: f64 = 5.0;
/// The same over the last `SETTLE_LONG_FRAMES` (4 s): a walk that slows
/// near a wrong end stays under 5 σ in 2 s but not in 4 s (a service scene:
/// K1 4.8 σ in 2 s, 12 σ in 4 s, claimed 0.059 rad truly off).
pub const SETTLE_LONG_FRAMES: usize = 100;
/// Prior σs a calibration correction may stray from its prior mean (0) by.
/// δf's prior says the focal length is good to some 2 %; an estimate 3 σ
/// out has traded depth for focal length with K1 and δν (a campaign scene:
/// δf at +0.068 ± 0.0025 for a true +0.013, the cameras, looking through
/// it, measuring 0.004 rad where the grasp was 0.060 rad off). The
/// measurement looks through the corrections, so it cannot catch this.
pub const PLAUSIBLE_SIGMAS: f64 = 3.0;
/// Fresh starts of a doubted filter after which a claim doubted again ends
/// the task: the inconsistency is the model's, not the start's (the plain
/// hybrid under a verge error).
pub const FRESH_STARTS: u32 = 3;
/// Frames within which ECL, which has nothing but vision, must have seen
/// the gripper.
const VISION_RECENT_FRAMES: u64 = 10;
/// The cameras' measurement confirms a converged claim within these
/// (m, rad): the controller's own threshold plus what one calibrated stereo
/// pair cannot resolve near the target.
pub const CONFIRM_M: f64 = 0.004;
pub const CONFIRM_RAD: f64 = 0.04;

#[derive(Debug, Clone)]
pub struct Checks {
    controller: Controller,
    /// (NIS, its χ² upper bound) of the last frames.
    nis: VecDeque<(f64, f64)>,
    /// The last frame an LED measurement took part in the estimate.
    vision_frame: Option<u64>,
    stereo_frames: u32,
    /// Stereo frames since the innovations were last out of band.
    consistent_stereo_frames: u32,
    /// The calibration had not settled at the last stereo frame (one
    /// camera cannot move K1, δν or δf, so their settling is judged there).
    stereo_unsettled: bool,
    init_found: bool,
    /// The last estimate's focal-length correction δf, and the farthest it
    /// has strayed beyond `focal_limit` since the filter last started.
    focal: f64,
    focal_limit: f64,
    focal_strayed: Option<f64>,
    /// (K1, δν, δf) of the last `SETTLE_LONG_FRAMES` + 1 estimates that have a K1.
    calibration: VecDeque<[f64; 3]>,
    /// The same of stereo estimates alone.
    stereo_calibration: VecDeque<[f64; 3]>,
    /// Restarts of the filter that dropped the cameras' corrections: the
    /// ones a doubt asks for.
    fresh_starts: u32,
    /// The filter's last restart was such a fresh start: its claims wait
    /// for the history the checks judge them by. A restart that re-found a
    /// lost gripper keeps the cameras, and its claims do not wait (waiting
    /// there cost grasps an occlusion then covered).
    judged_afresh: bool,
}

impl Checks {
    /// `filter`: the task's, whose prior on δf bounds a plausible correction.
    pub fn new(controller: Controller, filter: &FilterConfig) -> Checks {
        Checks {
            controller,
            nis: VecDeque::with_capacity(NIS_WINDOW + 1),
            vision_frame: None,
            stereo_frames: 0,
            consistent_stereo_frames: 0,
            stereo_unsettled: false,
            init_found: false,
            focal: 0.0,
            focal_limit: PLAUSIBLE_SIGMAS * filter.focal_sigma,
            focal_strayed: None,
            calibration: VecDeque::with_capacity(SETTLE_LONG_FRAMES + 2),
            stereo_calibration: VecDeque::with_capacity(SETTLE_LONG_FRAMES + 2),
            fresh_starts: 0,
            judged_afresh: false,
        }
    }

    /// An initialisation's outcome: whether it saw and identified the
    /// gripper. A re-initialisation that did restarts the filter, so its
    /// innovations are judged afresh; unless it `kept_cameras`, its focal
    /// length too.
    pub fn initialised(&mut self, found: bool, epoch: u32, kept_cameras: bool) {
        let first = !self.init_found;
        self.init_found |= found;
        if found && epoch > 0 {
            if !kept_cameras {
                self.focal_strayed = None;
                // The first find of a gripper the start's initialisation
                // missed is no restart a doubt asked for.
                self.fresh_starts += u32::from(!first);
            }
            self.judged_afresh = !kept_cameras;
            self.nis.clear();
            self.calibration.clear();
            self.stereo_calibration.clear();
            self.stereo_frames = 0;
            self.consistent_stereo_frames = 0;
            self.stereo_unsettled = false;
        }
    }

    /// Whether the filter has had the consistent stereo frames that settle
    /// K1 and the hand-eye transform, so that one camera may carry it on.
    pub fn settled(&self) -> bool {
        self.consistent_stereo_frames >= SETTLED_FRAMES
    }

    /// Settled, and its calibration had settled at the last stereo frame
    /// too: a gripper re-found where this filter has it need not restart
    /// it. A calibration still walking where stereo ended stays where one
    /// camera leaves it: 8675309's s0122, K1 0.70 to 0.76 in its last 3 s
    /// of stereo on 3 or 4 LEDs of the left camera, carried on at its
    /// goal, was carried by the right camera to a claim 8.1 mm and 0.082
    /// rad truly off (restarted there, it fails loudly 1.1 mm off). Not a
    /// rule for one camera's claims: K1 walks under many that are right
    /// (seed 20261215's s0134, 38.7 σ in its last 4 s of stereo, converges
    /// 0.76 mm off).
    pub fn steady(&self) -> bool {
        self.settled() && !self.stereo_unsettled
    }

    /// Stereo frames since the innovations were last out of band, or the
    /// filter last restarted.
    pub fn consistent_stereo_frames(&self) -> u32 {
        self.consistent_stereo_frames
    }

    pub fn observe(&mut self, e: &Estimate) {
        if let Some(k1) = e.k1 {
            let (verge, focal) = e.camera_correction();
            let stereo = e.gating == Gating::Stereo;
            for (history, keep) in [
                (&mut self.calibration, true),
                (&mut self.stereo_calibration, stereo),
            ] {
                if keep {
                    history.push_back([k1, verge, focal]);
                    if history.len() > SETTLE_LONG_FRAMES + 1 {
                        history.pop_front();
                    }
                }
            }
        }
        self.focal = e.focal_correction.filter(|f| f.is_finite()).unwrap_or(0.0);
        if self.focal.abs() > self.focal_limit
            && self
                .focal_strayed
                .is_none_or(|f| self.focal.abs() > f.abs())
        {
            self.focal_strayed = Some(self.focal);
        }
        if e.dof > 0 && e.nis.is_finite() {
            self.nis
                .push_back((e.nis, chi_square_band(e.dof, NIS_COVERAGE).1));
            if self.nis.len() > NIS_WINDOW {
                self.nis.pop_front();
            }
        }
        match e.gating {
            Gating::Stereo => {
                self.stereo_frames += 1;
                self.consistent_stereo_frames += 1;
                self.vision_frame = Some(e.frame);
            }
            Gating::Monocular => self.vision_frame = Some(e.frame),
            _ => {}
        }
        if self.inconsistency().is_some() {
            self.consistent_stereo_frames = 0;
        }
        // Judged on stereo frames alone: one camera holding K1 still
        // settles nothing.
        if e.gating == Gating::Stereo {
            self.stereo_unsettled = walk(&self.stereo_calibration, e).is_some();
        }
    }

    /// What is wrong with the estimate now, whatever the controller
    /// claims: its innovations out of their χ² band over the window, or a
    /// calibration correction beyond its prior's plausible range.
    pub fn inconsistency(&self) -> Option<String> {
        let out = self.nis.iter().filter(|(nis, hi)| nis > hi).count();
        if self.nis.len() >= NIS_WINDOW / 2 && out as f64 > NIS_OUT_SHARE * self.nis.len() as f64 {
            return Some(format!(
                "the filter's innovations left their 99 % χ² band in {out} of the last {} frames: its measurements disagree with it",
                self.nis.len()
            ));
        }
        // The depth a stray δf traded stays in K1, δν and the hand-eye
        // transform when δf comes back (a campaign scene: δf at +0.080 for
        // a true +0.002, back to +0.040 by the end, where the task converged
        // 0.072 rad truly off and the cameras measured 0.008): only a fresh
        // start of the filter clears it.
        self.focal_strayed.map(|strayed| {
            format!(
                "the focal-length correction {:+.3} (at most {strayed:+.3}) has strayed beyond {PLAUSIBLE_SIGMAS} σ of its prior ({:.3}): the estimate has traded depth for focal length",
                self.focal,
                self.focal_limit / PLAUSIBLE_SIGMAS
            )
        })
    }

    /// Why the task gives up: a claim is doubted (`doubt`) again after
    /// `FRESH_STARTS` fresh starts of the filter.
    pub fn given_up(&self, doubt: Option<&String>) -> Option<String> {
        let why = doubt.filter(|_| self.fresh_starts >= FRESH_STARTS)?;
        Some(format!(
            "the controller settled on its estimate again after {} fresh starts of the filter, but {why}",
            self.fresh_starts
        ))
    }

    /// Why a claim waits for the filter: since a fresh start, its
    /// innovations have not yet filled a window, or its calibration has
    /// not had `SETTLE_FRAMES` to show it settled (a restart clears both,
    /// and a claim in the frames after one escaped every check: the plain
    /// hybrid, doubted and restarted every 25 frames, converged 7.4 mm
    /// truly off one frame after a restart); or which of the estimate's K1,
    /// δν and δf still moves, by more than `SETTLE_SIGMAS` of its σ in `e`
    /// over the last `SETTLE_FRAMES` or `SETTLE_LONG_FRAMES`.
    pub fn calibrating(&self, e: &Estimate) -> Option<String> {
        if e.covariance.len() != DIM * DIM {
            return None;
        }
        let history = match e.k1 {
            Some(_) => self.calibration.len().saturating_sub(1).min(SETTLE_FRAMES),
            None => SETTLE_FRAMES,
        };
        if self.judged_afresh && (self.nis.len() < NIS_WINDOW || history < SETTLE_FRAMES) {
            return Some(format!(
                "the filter started afresh: its checks have had {} of the {NIS_WINDOW} frames of innovations and {history} of the {SETTLE_FRAMES} of calibration they judge",
                self.nis.len()
            ));
        }
        walk(&self.calibration, e).map(|w| w.to_string())
    }

    /// Why a converged claim at `frame` cannot be trusted, if it cannot;
    /// `measured` is the cameras' e_T (m) and e_θ (rad) when they measure.
    pub fn doubt(&self, frame: u64, measured: Option<(f64, f64)>) -> Option<String> {
        let calibrated = self.init_found || self.stereo_frames >= CALIBRATING_FRAMES;
        match self.controller {
            Controller::Eol if !self.init_found => {
                return Some(
                    "EOL's hand-eye transform is the uncalibrated prior: the initialisation never found the gripper".into(),
                );
            }
            Controller::Ecl
                if self
                    .vision_frame
                    .is_none_or(|f| f.saturating_add(VISION_RECENT_FRAMES) < frame) =>
            {
                return Some("ECL has not seen the gripper for 10 frames".into());
            }
            Controller::Hybrid | Controller::HybridVerge if !calibrated => {
                return Some(format!(
                    "the estimate rests on the kinematics through an uncalibrated hand-eye transform: \
                     the cameras saw the gripper in {} stereo frames",
                    self.stereo_frames
                ));
            }
            _ => {}
        }
        if let Some(why) = self.inconsistency() {
            return Some(why);
        }
        if let Some((t, theta)) = measured
            && (t > CONFIRM_M || theta > CONFIRM_RAD)
        {
            return Some(format!(
                "the cameras measure e_T {:.1} mm and e_θ {theta:.3} rad",
                t * 1e3
            ));
        }
        None
    }
}

/// A task whose arm was commanded towards its goal for this many frames
/// (10 s) without the controller's error shrinking by `PROGRESS_SHARE` of
/// where it stood makes no progress. Unhindered, the controller closes all
/// but 0.03 % of its error in that time, or 1 m at its speed limit. Two
/// campaign scenes, their target triangulated twice too far through cameras
/// that a cover took before they saw the gripper, drove the arm to the edge
/// of its reach and held it there for 20 s until the time-out. Over 5 s and
/// a tenth, an arm sliding along a joint limit was judged stuck that went
/// on to converge (seed 20261215's s0118, 91 to 82 mm in 5 s, the estimate
/// on one camera and the uncalibrated hand-eye prior until a re-initialisation
/// found the gripper in the other camera 10 s later).
pub const PROGRESS_FRAMES: usize = 250;
/// After this many frames (5 s) without progress, the status doubts the
/// estimate, and vision re-initialises from where the arm is: that found
/// s0118's gripper. The window goes on through the re-run, so a stall it
/// does not end still ends the task (a window restarted by each re-run's
/// find let seed 20261216's s0070 stall, re-run and stall again to the
/// time-out).
pub const PROGRESS_DOUBT_FRAMES: usize = 125;
pub const PROGRESS_SHARE: f64 = 0.05;
/// Errors below this (m) are the settling's, not the progress check's.
pub const PROGRESS_FLOOR_M: f64 = 0.01;

/// The controller's error over the frames it has been commanding the arm
/// towards its goal without a break.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    errors: VecDeque<f64>,
    /// An initialisation found the gripper since the stall began: its doubt
    /// has been answered (a doubt on until the error came down re-ran it
    /// every 25 frames, each time dropping what the filter had learnt).
    rerun: bool,
}

/// A task making no progress: for `PROGRESS_DOUBT_FRAMES`, a doubt of the
/// estimate; for `PROGRESS_FRAMES`, the end of the task.
#[derive(Debug, Clone, PartialEq)]
pub enum Stall {
    Doubt(String),
    Failed(String),
}

impl Progress {
    /// An initialisation found the gripper: a stall it answered doubts no
    /// more, and one it did not end ends the task.
    pub fn reinitialised(&mut self) {
        self.rerun = true;
    }

    /// This frame's screw; why the task makes no progress, once it has made
    /// none for `PROGRESS_DOUBT_FRAMES`.
    pub fn observe(&mut self, screw: &ControlScrew) -> Option<Stall> {
        match screw.error_m {
            Some(e) if !screw.stale && !screw.converged && e > PROGRESS_FLOOR_M => {
                self.errors.push_back(e);
                if self.errors.len() > PROGRESS_FRAMES {
                    self.errors.pop_front();
                }
            }
            _ => self.errors.clear(),
        }
        let stalled = |n: usize| {
            let last = self.errors.range(self.errors.len().checked_sub(n)?..);
            let first = *last.clone().next()?;
            let closest = last.copied().fold(f64::INFINITY, f64::min);
            (closest > (1.0 - PROGRESS_SHARE) * first).then(|| {
                format!(
                    "the arm made no progress towards the goal: over the last {:.0} s the controller's error shrank only from {:.1} mm to {:.1} mm",
                    n as f64 * vservo_model::FRAME_DT_S,
                    first * 1e3,
                    closest * 1e3,
                )
            })
        };
        if let Some(why) = stalled(PROGRESS_FRAMES) {
            return Some(Stall::Failed(why));
        }
        match stalled(PROGRESS_DOUBT_FRAMES) {
            Some(why) if !self.rerun => Some(Stall::Doubt(why)),
            Some(_) => None,
            None => {
                self.rerun = false;
                None
            }
        }
    }
}

/// A calibration state that moved by more than `SETTLE_SIGMAS` of its σ.
struct Walk {
    name: &'static str,
    moved: f64,
    sigmas: f64,
    seconds: f64,
}

impl std::fmt::Display for Walk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "the filter's calibration has not settled: {} moved {:+.4} ({:.1} σ) in the last {:.0} s",
            self.name, self.moved, self.sigmas, self.seconds
        )
    }
}

/// Which of K1, δν and δf moved by more than `SETTLE_SIGMAS` of its σ in
/// `e` over the last `SETTLE_FRAMES` or `SETTLE_LONG_FRAMES` of `history`.
fn walk(history: &VecDeque<[f64; 3]>, e: &Estimate) -> Option<Walk> {
    if e.covariance.len() != DIM * DIM {
        return None;
    }
    let now = history.back()?;
    let len = history.len();
    [SETTLE_FRAMES, SETTLE_LONG_FRAMES]
        .into_iter()
        .find_map(|window| {
            let back = window.min(len - 1);
            let first = history[len - 1 - back];
            [(SCALE, "K1"), (VERGE, "δν"), (FOCAL, "δf")]
                .into_iter()
                .enumerate()
                .find_map(|(k, (row, name))| {
                    let sigma = e.covariance[row * DIM + row].max(0.0).sqrt();
                    let moved = now[k] - first[k];
                    (moved.abs() > SETTLE_SIGMAS * sigma).then(|| Walk {
                        name,
                        moved,
                        sigmas: moved.abs() / sigma,
                        seconds: back as f64 * vservo_model::FRAME_DT_S,
                    })
                })
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use vservo_schemas::messages::{Pose, Twist};

    fn estimate(frame: u64, gating: Gating, nis: f64, dof: usize) -> Estimate {
        Estimate {
            frame,
            t: frame as f64 * 0.04,
            controller: Controller::Hybrid,
            w_h_e: Pose::from(&nalgebra::Isometry3::identity()),
            velocity: Twist::default(),
            b_h_w: Pose::from(&nalgebra::Isometry3::identity()),
            k1: Some(1.0),
            verge_correction_rad: None,
            focal_correction: None,
            covariance: Vec::new(),
            gating,
            leds_used: [6, 6],
            iterations: 1,
            nis,
            dof,
        }
    }

    /// `e` with a covariance: σ(K1) 0.004, σ(δν) 0.0004, σ(δf) 0.003.
    fn calibrated(mut e: Estimate) -> Estimate {
        e.covariance = vec![0.0; DIM * DIM];
        for (row, sigma) in [(SCALE, 0.004), (VERGE, 0.0004), (FOCAL, 0.003)] {
            e.covariance[row * DIM + row] = sigma * sigma;
        }
        e
    }

    #[test]
    fn a_claim_on_kinematics_alone_is_doubted_until_the_cameras_calibrate() {
        let mut c = Checks::new(Controller::Hybrid, &FilterConfig::default());
        for f in 0..100 {
            c.observe(&estimate(f, Gating::Kinematic, 5.0, 6));
        }
        assert!(c.doubt(100, None).unwrap().contains("uncalibrated"));
        for f in 100..100 + CALIBRATING_FRAMES as u64 {
            c.observe(&estimate(f, Gating::Stereo, 30.0, 30));
        }
        assert_eq!(c.doubt(125, Some((0.001, 0.005))), None);
        let mut eol = Checks::new(Controller::Eol, &FilterConfig::default());
        assert!(eol.doubt(1, None).is_some());
        eol.initialised(true, 0, false);
        assert_eq!(eol.doubt(1, None), None);
    }

    #[test]
    fn innovations_out_of_band_or_a_measured_error_doubt_the_claim() {
        let mut c = Checks::new(Controller::HybridVerge, &FilterConfig::default());
        c.initialised(true, 0, false);
        // 2.5 times the innovation variance the filter expects.
        for f in 0..NIS_WINDOW as u64 {
            c.observe(&estimate(f, Gating::Stereo, 75.0, 30));
        }
        assert!(c.doubt(25, None).unwrap().contains("χ² band"));
        // A consistent filter passes, whatever its mild excursions.
        for f in 25..50 {
            c.observe(&estimate(
                f,
                Gating::Stereo,
                if f % 7 == 0 { 60.0 } else { 31.0 },
                30,
            ));
        }
        assert_eq!(c.doubt(50, Some((0.0015, 0.01))), None);
        assert!(
            c.doubt(50, Some((0.0094, 0.01)))
                .unwrap()
                .contains("9.4 mm")
        );
        assert!(c.doubt(50, Some((0.001, 0.1))).is_some());
    }

    #[test]
    fn a_calibration_still_walking_beyond_its_sigma_holds_the_claim() {
        let mut c = Checks::new(Controller::HybridVerge, &FilterConfig::default());
        c.initialised(true, 0, false);
        let mut e = calibrated(estimate(0, Gating::Stereo, 24.0, 24));
        e.verge_correction_rad = Some(0.05);
        e.focal_correction = Some(-0.01);
        let mut run = |c: &mut Checks, frames: u64, k1_step: f64| {
            for _ in 0..frames {
                e.frame += 1;
                e.k1 = Some(e.k1.unwrap() + k1_step);
                c.observe(&e);
            }
            c.calibrating(&e)
        };
        // Too little history to judge, then a still K1.
        assert_eq!(run(&mut c, 20, 0.0), None);
        assert_eq!(run(&mut c, 60, 0.0), None);
        // K1 walking 0.0005 a frame: 0.025 in 2 s, over 6 σ.
        let why = run(&mut c, 60, -0.0005).expect("K1 walks");
        assert!(why.contains("K1 moved -0.0250 (6."), "{why}");
        // 0.0003 a frame is 3.8 σ in 2 s, but 4 s back it walked faster.
        let why = run(&mut c, 60, -0.0003).expect("K1 walked");
        assert!(why.contains("in the last 4 s"), "{why}");
        // 0.00015 a frame is 1.9 σ in 2 s and 3.8 σ in 4 s: settled enough.
        assert_eq!(run(&mut c, 110, -0.00015), None);
        // A fresh start of the filter forgets the walk, and the claim waits
        // for the history the checks judge the new filter by.
        run(&mut c, 60, -0.0005).expect("K1 walks");
        c.initialised(true, 1, false);
        let why = run(&mut c, 20, 0.0).expect("a fresh start");
        assert!(
            why.contains("had 20 of the 25 frames of innovations and 19 of the 50"),
            "{why}"
        );
        assert_eq!(run(&mut c, 40, 0.0), None);
        // A restart that re-found a lost gripper keeps the cameras, and its
        // claims do not wait.
        c.initialised(true, 2, true);
        assert_eq!(run(&mut c, 10, 0.0), None);
    }

    #[test]
    fn a_doubt_that_comes_back_after_three_fresh_starts_ends_the_task() {
        let mut c = Checks::new(Controller::Hybrid, &FilterConfig::default());
        c.initialised(true, 0, false);
        let doubt = "the filter's innovations left their band".to_string();
        for epoch in 1..=FRESH_STARTS {
            assert_eq!(c.given_up(Some(&doubt)), None, "epoch {epoch}");
            c.initialised(true, epoch, false);
        }
        assert_eq!(c.given_up(None), None, "no doubt, no end");
        let why = c.given_up(Some(&doubt)).expect("doubted again");
        assert!(why.contains("after 3 fresh starts"), "{why}");
        // Restarts that keep the cameras (a lost gripper) are not a doubt's.
        let mut lost = Checks::new(Controller::Hybrid, &FilterConfig::default());
        for epoch in 1..=2 * FRESH_STARTS {
            lost.initialised(true, epoch, true);
        }
        assert_eq!(lost.given_up(Some(&doubt)), None);
        // Nor is the first find of a gripper the start missed.
        let mut late = Checks::new(Controller::Hybrid, &FilterConfig::default());
        late.initialised(false, 0, false);
        for epoch in 1..FRESH_STARTS + 1 {
            late.initialised(true, epoch, false);
        }
        assert_eq!(
            late.given_up(Some(&doubt)),
            None,
            "two fresh starts of three"
        );
        late.initialised(true, FRESH_STARTS + 1, false);
        assert!(late.given_up(Some(&doubt)).is_some());
    }

    #[test]
    fn a_focal_correction_beyond_its_prior_doubts_the_claim_until_a_fresh_start() {
        let mut c = Checks::new(Controller::HybridVerge, &FilterConfig::default());
        c.initialised(true, 0, false);
        let mut e = estimate(0, Gating::Stereo, 24.0, 24);
        for (f, focal, doubted) in [
            (0, 0.03, false),
            (1, -0.059, false),
            (2, 0.068, true),
            (3, -0.07, true),
            // Back inside, the depth it traded stays.
            (4, 0.01, true),
        ] {
            e.frame = f;
            e.focal_correction = Some(focal);
            c.observe(&e);
            let why = c.doubt(f, Some((0.001, 0.004)));
            assert_eq!(why.is_some(), doubted, "{focal}: {why:?}");
            if doubted {
                assert!(why.unwrap().contains("focal-length correction"));
                assert!(
                    !c.settled(),
                    "an implausible estimate does not count as settled"
                );
            }
        }
        assert!(c.doubt(4, None).unwrap().contains("at most -0.070"));
        // A re-initialisation starts the filter afresh.
        c.initialised(true, 1, false);
        e.frame = 5;
        c.observe(&e);
        assert_eq!(c.doubt(5, Some((0.001, 0.004))), None);
    }

    #[test]
    fn one_camera_may_carry_on_only_after_consistent_stereo_frames() {
        let mut c = Checks::new(Controller::HybridVerge, &FilterConfig::default());
        c.initialised(true, 0, false);
        let mut f = 0;
        let mut feed = |c: &mut Checks, n: u32, nis: f64| {
            for _ in 0..n {
                c.observe(&estimate(f, Gating::Stereo, nis, 24));
                f += 1;
            }
        };
        feed(&mut c, SETTLED_FRAMES - 1, 24.0);
        assert!(!c.settled());
        feed(&mut c, 1, 24.0);
        assert!(c.settled());
        // A misfit of 2 s, the filter three times its expected NIS, then
        // its innovations back in band: the count starts again once the
        // window has cleared of the misfit.
        feed(&mut c, 50, 70.0);
        assert!(!c.settled());
        feed(&mut c, SETTLED_FRAMES, 24.0);
        assert!(!c.settled());
        feed(&mut c, NIS_WINDOW as u32, 24.0);
        assert!(c.settled());
    }

    /// One camera cannot move K1, so its settling is judged where stereo
    /// ended: 3 s of consistent stereo with K1 still walking at the end
    /// (8675309's s0122) are settled but not steady.
    #[test]
    fn a_filter_is_steady_only_on_a_calibration_that_settled_in_stereo() {
        let mut c = Checks::new(Controller::HybridVerge, &FilterConfig::default());
        c.initialised(true, 0, false);
        let mut e = calibrated(estimate(0, Gating::Stereo, 24.0, 24));
        let mut run = |c: &mut Checks, frames: u32, gating: Gating, k1_step: f64| {
            for _ in 0..frames {
                e.frame += 1;
                e.gating = gating;
                e.k1 = Some(e.k1.unwrap() + k1_step);
                c.observe(&e);
            }
        };
        // K1 walks 0.02 a second, 10 σ in 2 s, through all of stereo.
        run(&mut c, SETTLED_FRAMES + 25, Gating::Stereo, 0.0008);
        assert!(c.settled() && !c.steady());
        // One camera holds K1 still: that does not settle it.
        run(&mut c, 150, Gating::Monocular, 0.0);
        assert!(c.settled() && !c.steady());
        // A stereo frame after that is judged with the stereo before it.
        run(&mut c, 1, Gating::Stereo, 0.0);
        assert!(!c.steady());
        // Stereo with K1 still for 4 s: now it is steady.
        run(&mut c, SETTLE_LONG_FRAMES as u32, Gating::Stereo, 0.0);
        assert!(c.steady());
    }

    fn screw(error_m: Option<f64>, stale: bool) -> ControlScrew {
        ControlScrew {
            frame: 0,
            t: 0.0,
            e_screw: Twist::default(),
            error_m,
            error_rad: error_m.map(|_| 0.1),
            converged: false,
            stale,
            searching: false,
        }
    }

    #[test]
    fn an_arm_commanded_for_5_s_without_progress_doubts_and_for_10_s_fails() {
        let failed = |s: Option<Stall>| matches!(s, Some(Stall::Failed(_)));
        let mut p = Progress::default();
        // Closing at 1 mm a frame from 400 mm: progress.
        for f in 0..380 {
            assert_eq!(p.observe(&screw(Some(0.4 - 0.001 * f as f64), false)), None);
        }
        // Held at 100 mm: a doubt after 5 s, the end after 10 s.
        let mut p = Progress::default();
        let stalls: Vec<_> = (0..PROGRESS_FRAMES)
            .map(|_| p.observe(&screw(Some(0.1), false)))
            .collect();
        assert!(
            stalls[..PROGRESS_DOUBT_FRAMES - 1]
                .iter()
                .all(Option::is_none)
        );
        assert!(
            stalls[PROGRESS_DOUBT_FRAMES - 1..PROGRESS_FRAMES - 1]
                .iter()
                .all(|s| matches!(s, Some(Stall::Doubt(_))))
        );
        let Some(Stall::Failed(why)) = &stalls[PROGRESS_FRAMES - 1] else {
            panic!("{:?}", stalls[PROGRESS_FRAMES - 1]);
        };
        assert!(
            why.contains("10 s") && why.contains("from 100.0 mm to 100.0 mm"),
            "{why}"
        );
        // A re-run that found the gripper answers the doubt, but a stall it
        // does not end still ends the task; once the arm moves on, a new
        // stall doubts again.
        let mut p = Progress::default();
        for _ in 0..PROGRESS_DOUBT_FRAMES {
            p.observe(&screw(Some(0.1), false));
        }
        p.reinitialised();
        let quiet = (PROGRESS_DOUBT_FRAMES..PROGRESS_FRAMES - 1)
            .all(|_| p.observe(&screw(Some(0.1), false)).is_none());
        assert!(quiet);
        assert!(matches!(
            p.observe(&screw(Some(0.1), false)),
            Some(Stall::Failed(_))
        ));
        let mut p = Progress::default();
        for _ in 0..PROGRESS_DOUBT_FRAMES {
            p.observe(&screw(Some(0.1), false));
        }
        p.reinitialised();
        let again = (0..PROGRESS_FRAMES)
            .position(|_| matches!(p.observe(&screw(Some(0.05), false)), Some(Stall::Doubt(_))));
        assert_eq!(again, Some(PROGRESS_DOUBT_FRAMES - 1));
        // A step closer, then none: the doubt judges the last 5 s alone.
        let mut p = Progress::default();
        let doubted = (0..PROGRESS_FRAMES)
            .map(|f| p.observe(&screw(Some(if f < 100 { 0.3 } else { 0.1 }), false)))
            .position(|s| s.is_some());
        assert_eq!(doubted, Some(100 + PROGRESS_DOUBT_FRAMES - 1));
        // 4 % closer over the window is still none; 6 % is progress.
        for (share, stuck) in [(0.04, true), (0.06, false)] {
            let mut p = Progress::default();
            let step = share / (PROGRESS_FRAMES - 1) as f64;
            let last = (0..PROGRESS_FRAMES)
                .map(|f| p.observe(&screw(Some(0.3 * (1.0 - step * f as f64)), false)))
                .last()
                .unwrap();
            assert_eq!(failed(last), stuck, "{share}");
        }
        // A frame with no target, a stale estimate, or an error the settling
        // judges restarts the window.
        for gap in [
            screw(None, false),
            screw(Some(0.1), true),
            screw(Some(0.005), false),
        ] {
            let mut p = Progress::default();
            for f in 0..2 * PROGRESS_FRAMES {
                let s = if f == PROGRESS_FRAMES - 10 {
                    &gap
                } else {
                    &screw(Some(0.1), false)
                };
                let end = failed(p.observe(s));
                assert_eq!(end, f >= 2 * PROGRESS_FRAMES - 10, "{f} {gap:?}");
            }
        }
    }
}
