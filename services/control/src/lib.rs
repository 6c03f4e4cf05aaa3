//! The visual servo controller (section III) and active vision (section V),
//! as pure functions of the estimates; the service wiring lives elsewhere.

pub mod service;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use vservo_geometry::{Screw, angle_axis};
use vservo_model::{FRAME_DT_S, Gaze, LED_COUNT, StereoRig};

pub use vservo_schemas::config::ControlConfig;
use vservo_schemas::messages::VIEW_GAZE_RAD;

/// Eq. 1: ᴳH_O = (ᵂH_E · ᴱH_G)⁻¹ · ᵂH_O, the control error.
pub fn control_error(
    w_h_e: &Isometry3<f64>,
    e_h_g: &Isometry3<f64>,
    w_h_o: &Isometry3<f64>,
) -> Isometry3<f64> {
    (w_h_e * e_h_g).inverse() * w_h_o
}

/// Eq. 2: ᴳΩ = k1 ᴳθ_O ᴳA_O.
pub fn angular_velocity(g_h_o: &Isometry3<f64>, k1: f64) -> Vector3<f64> {
    let (theta, axis) = angle_axis(&g_h_o.rotation);
    axis.into_inner() * (k1 * theta)
}

/// Eq. 3: ᴳV = k2 ᴳT_O − ᴳΩ × ᴳT_O.
pub fn linear_velocity(g_h_o: &Isometry3<f64>, omega: &Vector3<f64>, k2: f64) -> Vector3<f64> {
    let t = g_h_o.translation.vector;
    t * k2 - omega.cross(&t)
}

/// ᴱH_G with its translation scaled by K1: the grasp frame of the scaled LED
/// model, which is where the hybrid filter's pose puts it.
pub fn scaled_grasp(e_h_g: &Isometry3<f64>, k1: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(e_h_g.translation.vector * k1),
        e_h_g.rotation,
    )
}

/// The controller's output for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// The tool screw in E for the Cartesian controller.
    pub e_screw: Screw,
    pub error_m: f64,
    pub error_rad: f64,
}

/// The screw that drives the grasp frame onto the object. `k1` is the scale
/// of the space the estimates live in (1 for ECL and EOL): the error is
/// measured there, so the translational velocity is divided by it to act in
/// the true world. The result is carried to E through ᴱH_G (tool-tip mode).
pub fn servo(
    config: &ControlConfig,
    w_h_e: &Isometry3<f64>,
    e_h_g: &Isometry3<f64>,
    k1: f64,
    w_h_o: &Isometry3<f64>,
) -> Command {
    let g_h_o = control_error(w_h_e, &scaled_grasp(e_h_g, k1), w_h_o);
    let omega = angular_velocity(&g_h_o, config.k_rotation);
    let v = linear_velocity(&g_h_o, &omega, config.k_translation) / k1;
    let scale = (config.max_speed_m_s / v.norm())
        .min(config.max_rate_rad_s / omega.norm())
        .min(1.0);
    let g_screw = Screw::new(omega * scale, v * scale);
    Command {
        e_screw: g_screw.transform(e_h_g),
        error_m: g_h_o.translation.vector.norm() / k1,
        error_rad: angle_axis(&g_h_o.rotation).0,
    }
}

/// Counts the frames the error has stayed under the thresholds.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Settling {
    frames: u32,
}

impl Settling {
    /// True once the error has been small for `settle_frames` frames in a row.
    pub fn update(&mut self, config: &ControlConfig, command: &Command) -> bool {
        let small = command.error_m < config.done_m && command.error_rad < config.done_rad;
        self.frames = if small { self.frames + 1 } else { 0 };
        self.frames >= config.settle_frames
    }
}

/// Moving the gripper clear of a target it may hide: straight up in W
/// (−y), at `clear_speed_m_s` until it has risen `clear_height_m`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Clearing {
    risen_m: f64,
}

impl Clearing {
    /// This frame's velocity of the flange in W.
    pub fn step(&mut self, config: &ControlConfig) -> Vector3<f64> {
        if self.risen_m >= config.clear_height_m {
            return Vector3::zeros();
        }
        self.risen_m += config.clear_speed_m_s * FRAME_DT_S;
        -Vector3::y() * config.clear_speed_m_s
    }
}

/// How many of the LED model's LEDs each camera of `rig` would measure with
/// the head at `gaze` and E at `w_h_e` (`Camera::leds_seen`).
pub fn leds_in_view(
    rig: &StereoRig,
    e_g: &[Point3<f64>; LED_COUNT],
    gaze: &Gaze,
    w_h_e: &Isometry3<f64>,
    k1: f64,
) -> [usize; 2] {
    let w_h_c = gaze.w_h_c();
    rig.cameras().map(|cam| {
        cam.leds_seen(&w_h_c, e_g, w_h_e, k1)
            .iter()
            .filter(|&&s| s)
            .count()
    })
}

/// Stereo frames (4 s) that settle the filter's scale, cameras and hand-eye
/// transform before a goal where one camera would not see the LEDs: there
/// only the other carries the estimate, and only one that settled in stereo
/// (the supervisor's rule). Seed 4242's s0153: its gripper started out of
/// view and was servoed on the uncalibrated prior to a goal whose LEDs face
/// away from the left camera; never seen in stereo, it failed 168 mm off,
/// where calibrated first it reaches the goal on the right camera, 0.4 mm
/// off.
pub const PRESENT_STEREO_FRAMES: u32 = 100;
/// The fewest LEDs a camera must see at a pose for it to count as seen.
pub const PRESENT_LEDS: usize = 4;
/// The longest the grasp is servoed to its calibration pose, on the way
/// there and waiting (10 s).
pub const PRESENT_MAX_FRAMES: u32 = 250;
/// Turns of the goal about W's vertical through the object, nearest first,
/// tried for a pose both cameras see (rad).
const PRESENT_TURNS_RAD: [f64; 8] = [0.2, -0.2, 0.4, -0.4, 0.6, -0.6, 0.8, -0.8];

/// Calibration before a goal the cameras could not confirm: where at the
/// goal a camera would see fewer than `PRESENT_LEDS` LEDs and the filter has
/// had fewer than `PRESENT_STEREO_FRAMES` stereo frames, the grasp goes
/// first to the goal turned about the vertical by the one of
/// `PRESENT_TURNS_RAD` that shows the camera seeing fewer the most LEDs (at
/// least `PRESENT_LEDS`; the nearer of equals), and waits there for them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Presenting {
    stereo: u32,
    frames: u32,
    /// The turn chosen: kept, so the waypoint does not hop between turns.
    turn: Option<f64>,
}

impl Presenting {
    /// This frame's object to servo to instead of `w_h_o`, if any.
    #[allow(clippy::too_many_arguments)]
    pub fn waypoint(
        &mut self,
        rig: &StereoRig,
        e_g: &[Point3<f64>; LED_COUNT],
        e_h_g: &Isometry3<f64>,
        k1: f64,
        w_h_o: &Isometry3<f64>,
        stereo: bool,
    ) -> Option<Isometry3<f64>> {
        self.stereo += u32::from(stereo);
        if self.stereo >= PRESENT_STEREO_FRAMES || self.frames >= PRESENT_MAX_FRAMES {
            return None;
        }
        let g_h_e = scaled_grasp(e_h_g, k1).inverse();
        let o = w_h_o * Point3::origin();
        let gaze = Gaze::looking_at(&o);
        let seen = |w_h_g: &Isometry3<f64>| {
            let [l, r] = leds_in_view(rig, e_g, &gaze, &(w_h_g * g_h_e), k1);
            l.min(r)
        };
        let turned = |turn: f64| {
            let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), turn);
            Isometry3::rotation_wrt_point(r, o) * w_h_o
        };
        if self.turn.is_none() {
            if seen(w_h_o) >= PRESENT_LEDS {
                return None;
            }
            // The most LEDs in the camera that sees fewer, nearest first:
            // a pose seen at the edge of the LEDs' cone may not be.
            self.turn = PRESENT_TURNS_RAD
                .into_iter()
                .map(|turn| (seen(&turned(turn)), turn))
                .filter(|&(n, _)| n >= PRESENT_LEDS)
                .reduce(|best, next| if next.0 > best.0 { next } else { best })
                .map(|(_, turn)| turn);
        }
        let turn = self.turn?;
        self.frames += 1;
        Some(turned(turn))
    }
}

/// How far above the target the grasp waits while the cameras look at it
/// again (m): clear of the gripper's shade at the cameras' angle.
pub const RELOOK_RISE_M: f64 = 0.06;
/// The longest the grasp waits above the target for fresh views (4 s).
pub const RELOOK_MAX_FRAMES: u32 = 100;
/// Looks again a task may take: a target its gripper does not shade is seen
/// afresh at the first.
pub const RELOOKS: u32 = 2;

/// A fresh look at a target seen whole only from gazes far from the head's
/// (more than `VIEW_GAZE_RAD` on average), which the supervisor's gaze rule
/// refuses to confirm a grasp on. Near the goal the gripper shades the
/// markers, so no view of them comes while it is there: the grasp rises
/// `RELOOK_RISE_M` above the target and waits, the head looking on, until
/// the views rest on gazes within half `VIEW_GAZE_RAD` of its own (the
/// vision service keeps the last 50 whole views), then comes down. Seed 1's
/// s0121: the target seen whole only while the head first turned to it,
/// 0.36 rad from where it then looked, the grasp truly 0.4 mm off failed
/// unconfirmed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Relooking {
    /// Frames of the look under way; None: none under way.
    frames: Option<u32>,
    taken: u32,
}

impl Relooking {
    /// This frame's object to servo to instead of `w_h_o`, if any. `near`:
    /// the grasp is near the goal, where it shades the target; `view_gaze_rad`:
    /// the vision service's angle to the target's views.
    pub fn waypoint(
        &mut self,
        w_h_o: &Isometry3<f64>,
        view_gaze_rad: Option<f64>,
        near: bool,
    ) -> Option<Isometry3<f64>> {
        let away = view_gaze_rad.unwrap_or(0.0);
        self.frames = match self.frames {
            None if near && away > VIEW_GAZE_RAD && self.taken < RELOOKS => {
                self.taken += 1;
                Some(0)
            }
            Some(f) if away > 0.5 * VIEW_GAZE_RAD && f < RELOOK_MAX_FRAMES => Some(f + 1),
            Some(_) => None,
            None => None,
        };
        self.frames
            .map(|_| Translation3::new(0.0, -RELOOK_RISE_M, 0.0) * w_h_o)
    }
}

/// Directions the gaze steps through when searching: a near ring, then a
/// far one, in units of `search_rad`. The far ring still keeps the home
/// point inside the default images.
const SEARCH_STEPS: [[f64; 2]; 16] = [
    [0.0, 1.0],
    [0.0, -1.0],
    [1.0, 0.0],
    [-1.0, 0.0],
    [1.0, 1.0],
    [-1.0, -1.0],
    [1.0, -1.0],
    [-1.0, 1.0],
    [0.0, 2.0],
    [0.0, -2.0],
    [2.0, 0.0],
    [-2.0, 0.0],
    [2.0, 2.0],
    [-2.0, -2.0],
    [2.0, -2.0],
    [-2.0, 2.0],
];

/// `SEARCH_STEPS[k]` in radians (pan, tilt).
fn search_offset(config: &ControlConfig, k: usize) -> [f64; 2] {
    [0, 1].map(|i| SEARCH_STEPS[k][i] * config.search_rad[i])
}

/// Active vision for a target not yet seen whole by both cameras: a marker
/// hidden from one camera by something fixed in its image (a smudge, a
/// cable, a nearer object) may come out from behind it when the head turns,
/// so after `search_after_frames` the gaze steps round its home through
/// offsets, `search_dwell_frames` each.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Searching {
    frames: u32,
}

impl Searching {
    /// This frame's gaze offset from home (pan, tilt; rad).
    pub fn step(&mut self, config: &ControlConfig) -> [f64; 2] {
        self.frames += 1;
        let Some(since) = self.frames.checked_sub(config.search_after_frames) else {
            return [0.0; 2];
        };
        let k = (since / config.search_dwell_frames.max(1)) as usize % SEARCH_STEPS.len();
        search_offset(config, k)
    }
}

/// Active vision for a gripper lost near the target by a camera: something
/// fixed in that camera's image (a smudge, a cable, a nearer object) may
/// cover the grasp there, and a turn of the head moves the grasp elsewhere
/// in both images. After `search_after_frames` near the target without a
/// stereo view of the gripper, the gaze steps through the search offsets,
/// `search_dwell_frames` each, and holds the one where both cameras see it.
/// The near ring first; the far ring only for a filter not yet settled in
/// stereo, whose grasp one camera cannot carry (the supervisor's rule,
/// `Status.settled`), and a far offset found is held until the filter is
/// steady (`Status.steady`: its calibration settled too; let go at merely
/// settled, seed 20261215's s0110 looked back with K1 still walking and one
/// camera carried a claim 4.4 mm and 0.040 rad truly off). It clears an obstacle over half the image (campaign
/// scenes draw up to 60 %), which the near one cannot, but turned that far
/// the head moves a one-camera estimate by millimetres (seed 99's s0174,
/// settled and carried on the left camera, chased it 13 s and timed out,
/// where without the far ring it converges 0.9 mm off), and a target
/// not seen again from there carries its depth error turned, which the
/// supervisor's gaze rule refuses. After one round it looks where it would
/// again: a camera covered whole is not dodged, and the task should not
/// wander while it waits. A claim the cameras cannot confirm waits for the
/// round (`ControlScrew.searching`): the view it looks for would confirm it.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Dodging {
    blind: u32,
    /// The offset held: 0 for none, else 1 + its index in `SEARCH_STEPS`.
    held: usize,
    /// How many of `SEARCH_STEPS` the round takes.
    steps: usize,
}

/// The near ring's offsets, the first of `SEARCH_STEPS`.
const NEAR_STEPS: usize = 8;

impl Dodging {
    /// This frame's gaze offset (pan, tilt; rad). `blind`: the gripper is
    /// near the target and not seen by both cameras this frame; `far`: the
    /// far ring too; `hold_far`: a far offset found stays held.
    pub fn step(
        &mut self,
        config: &ControlConfig,
        blind: bool,
        far: bool,
        hold_far: bool,
    ) -> [f64; 2] {
        self.blind = if blind { self.blind + 1 } else { 0 };
        self.steps = if far { SEARCH_STEPS.len() } else { NEAR_STEPS };
        // A far turn was for the cameras to calibrate; that done, it ends.
        if self.held > NEAR_STEPS && !hold_far {
            self.held = 0;
        }
        let dwell = config.search_dwell_frames.max(1);
        if let Some(since) = self.blind.checked_sub(config.search_after_frames)
            && since % dwell == 0
        {
            let round = since / dwell >= self.steps as u32;
            self.held = if round { 0 } else { self.held % self.steps + 1 };
        }
        match self.held.checked_sub(1) {
            Some(k) => search_offset(config, k),
            None => [0.0; 2],
        }
    }

    /// Whether a round of offsets is under way.
    pub fn searching(&self, config: &ControlConfig) -> bool {
        let dwell = config.search_dwell_frames.max(1);
        self.blind
            .checked_sub(config.search_after_frames)
            .is_some_and(|since| since / dwell < self.steps as u32)
    }
}

/// Active vision: where the head should look. While the error is large, at
/// the object; once it is small, at the midpoint of object and grasp point.
pub fn gaze_point(
    config: &ControlConfig,
    w_o: &Point3<f64>,
    w_g: Option<&Point3<f64>>,
    error_m: f64,
) -> Point3<f64> {
    match w_g {
        Some(g) if error_m < config.gaze_switch_m => nalgebra::center(w_o, g),
        _ => *w_o,
    }
}

/// One frame's head motion towards `target` (pan, tilt), within the rate limit.
pub fn gaze_step(config: &ControlConfig, current: [f64; 2], target: [f64; 2], dt: f64) -> [f64; 2] {
    let max = config.gaze_rate_rad_s * dt;
    [0, 1].map(|i| current[i] + (target[i] - current[i]).clamp(-max, max))
}

#[cfg(test)]
mod tests {
    use super::*;
    use vservo_geometry::from_rotation_vector;
    use vservo_model::Gripper;

    #[test]
    fn the_screw_shrinks_the_error() {
        // Integrate the commanded E screw on the true pose: the error decays.
        let config = ControlConfig::default();
        let e_h_g =
            from_rotation_vector(Vector3::new(0.01, 0.0, 0.13), Vector3::new(0.0, 0.0, 0.2));
        let w_h_o = from_rotation_vector(Vector3::new(0.05, 0.3, 0.6), Vector3::new(1.2, 0.3, 0.1));
        let mut w_h_e = w_h_o
            * from_rotation_vector(
                Vector3::new(0.06, -0.05, -0.06),
                Vector3::new(0.1, -0.15, 0.15),
            )
            * e_h_g.inverse();
        let dt = 0.002;
        let start = servo(&config, &w_h_e, &e_h_g, 1.0, &w_h_o);
        for _ in 0..5000 {
            let c = servo(&config, &w_h_e, &e_h_g, 1.0, &w_h_o);
            // A screw in E moves E by exp(dt [ω, v]) on the right.
            let s = c.e_screw;
            let step = Isometry3::new(s.v() * dt, s.omega() * dt);
            w_h_e *= step;
        }
        let end = servo(&config, &w_h_e, &e_h_g, 1.0, &w_h_o);
        assert!(
            start.error_m > 0.09 && end.error_m < 1e-4 && end.error_rad < 1e-3,
            "{start:?} -> {end:?}"
        );
    }

    #[test]
    fn a_goal_one_camera_sees_too_few_leds_at_waits_turned_where_both_see_them_until_stereo_settles()
     {
        use vservo_schemas::scenario::HeadSetup;
        let rig = StereoRig::from_setup(&HeadSetup::default());
        let gripper = Gripper::default();
        let (e_g, e_h_g) = (gripper.e_g(), gripper.e_h_g());
        let o = Point3::new(0.05, 0.30, 0.60);
        let gaze = Gaze::looking_at(&o);
        let at = |yaw: f64| Isometry3::new(o.coords, Vector3::y() * yaw);
        let seen = |w_h_o: &Isometry3<f64>| {
            leds_in_view(&rig, &e_g, &gaze, &(w_h_o * e_h_g.inverse()), 1.0)
        };
        let yaws = (0..72).map(|k| f64::from(k) * 5f64.to_radians());
        let hidden = yaws
            .clone()
            .find(|&yaw| {
                let [l, r] = seen(&at(yaw));
                l.min(r) < PRESENT_LEDS && l.max(r) >= PRESENT_LEDS
            })
            .expect("a goal whose LEDs one camera does not see");
        let mut p = Presenting::default();
        let wait = |p: &mut Presenting, w_h_o: &Isometry3<f64>, stereo: bool| {
            p.waypoint(&rig, &e_g, &e_h_g, 1.0, w_h_o, stereo)
        };
        let w_h_p = wait(&mut p, &at(hidden), false).expect("a calibration pose");
        assert!(
            seen(&w_h_p).iter().all(|&n| n >= PRESENT_LEDS),
            "{:?}",
            seen(&w_h_p)
        );
        // Turned about the vertical through the object: the grasp point stays.
        assert!((w_h_p.translation.vector - o.coords).norm() < 1e-12);
        let up = w_h_p.rotation * Vector3::y();
        assert!((up - Vector3::y()).norm() < 1e-12, "{up}");
        // Held, the same pose, until the filter has had its stereo frames.
        for _ in 1..PRESENT_STEREO_FRAMES {
            assert_eq!(wait(&mut p, &at(hidden), true), Some(w_h_p));
        }
        assert_eq!(wait(&mut p, &at(hidden), true), None);
        // A goal both cameras see needs no such pose.
        let shown = yaws
            .into_iter()
            .find(|&yaw| seen(&at(yaw)).iter().all(|&n| n >= PRESENT_LEDS))
            .expect("a goal both cameras see");
        assert_eq!(wait(&mut Presenting::default(), &at(shown), false), None);
    }

    #[test]
    fn searching_waits_then_steps_round_home() {
        let config = ControlConfig::default();
        let mut search = Searching::default();
        for _ in 0..config.search_after_frames - 1 {
            assert_eq!(search.step(&config), [0.0, 0.0]);
        }
        let mut offsets = vec![];
        for _ in 0..SEARCH_STEPS.len() as u32 * config.search_dwell_frames {
            let o = search.step(&config);
            if offsets.last() != Some(&o) {
                offsets.push(o);
            }
        }
        assert_eq!(offsets.len(), SEARCH_STEPS.len(), "{offsets:?}");
        assert!(offsets.iter().all(|o| {
            o[0].abs() <= 2.0 * config.search_rad[0] && o[1].abs() <= 2.0 * config.search_rad[1]
        }));
        // Then round again.
        assert_eq!(search.step(&config), offsets[0]);
    }

    #[test]
    fn dodging_waits_steps_while_blind_and_holds_what_sees() {
        let config = ControlConfig::default();
        let mut dodge = Dodging::default();
        for _ in 0..config.search_after_frames - 1 {
            assert_eq!(dodge.step(&config, true, false, false), [0.0, 0.0]);
        }
        // Blind long enough: the first offset, then the next after a dwell.
        let first = dodge.step(&config, true, false, false);
        assert_ne!(first, [0.0, 0.0]);
        for _ in 1..config.search_dwell_frames {
            assert_eq!(dodge.step(&config, true, false, false), first);
        }
        let second = dodge.step(&config, true, false, false);
        assert_ne!(second, first);
        // Both cameras see it: the offset holds, however long.
        for _ in 0..10 * config.search_dwell_frames {
            assert_eq!(dodge.step(&config, false, false, false), second);
        }
        // A short loss does not move the head; a long one moves on.
        for _ in 0..config.search_after_frames - 1 {
            assert_eq!(dodge.step(&config, true, false, false), second);
        }
        let third = dodge.step(&config, true, false, false);
        assert!(third != second && third != first, "{third:?}");
        assert!(dodge.searching(&config));
        // Blind for a whole round: back to no offset, it stays there, and
        // the round is over; the near ring's offsets only.
        let ring = |dodge: &mut Dodging, far: bool, frames: usize| {
            (0..frames)
                .map(|_| dodge.step(&config, true, far, far))
                .fold(0.0f64, |m, o| m.max(o[0].abs()))
        };
        let dwell = config.search_dwell_frames as usize;
        let widest = ring(&mut dodge, false, NEAR_STEPS * dwell);
        assert!(widest < 1.5 * config.search_rad[0], "{widest}");
        assert_eq!(dodge.step(&config, true, false, false), [0.0, 0.0]);
        assert!(!dodge.searching(&config));
        assert_eq!(ring(&mut dodge, false, 3 * dwell), 0.0);
        // Far: a round of both rings, turns twice the near one's.
        let mut dodge = Dodging::default();
        let start = config.search_after_frames as usize - 1;
        assert_eq!(ring(&mut dodge, true, start), 0.0);
        let widest = ring(&mut dodge, true, SEARCH_STEPS.len() * dwell);
        assert!(widest > 1.5 * config.search_rad[0], "{widest}");
        assert!(dodge.searching(&config));
        assert_eq!(dodge.step(&config, true, true, true), [0.0, 0.0]);
        assert!(!dodge.searching(&config));
    }

    #[test]
    fn relooking_rises_above_a_target_seen_from_far_gazes_until_seen_near() {
        let w_h_o = Isometry3::translation(0.1, 0.3, 0.6);
        let above = Translation3::new(0.0, -RELOOK_RISE_M, 0.0) * w_h_o;
        let far = Some(VIEW_GAZE_RAD + 0.06);
        let mut look = Relooking::default();
        // Views near the head's, or the grasp not yet near: no look.
        assert_eq!(look.waypoint(&w_h_o, Some(VIEW_GAZE_RAD), true), None);
        assert_eq!(look.waypoint(&w_h_o, far, false), None);
        // Near and far: up, and it stays up while the views are not yet near,
        // wherever the grasp is.
        assert_eq!(look.waypoint(&w_h_o, far, true), Some(above));
        let (between, within) = (0.7 * VIEW_GAZE_RAD, 0.45 * VIEW_GAZE_RAD);
        assert_eq!(look.waypoint(&w_h_o, Some(between), false), Some(above));
        // Views within half the rule's angle: down.
        assert_eq!(look.waypoint(&w_h_o, Some(within), false), None);
        // A second look ends after its frames; there is no third.
        assert_eq!(look.waypoint(&w_h_o, far, true), Some(above));
        for _ in 0..RELOOK_MAX_FRAMES {
            assert_eq!(look.waypoint(&w_h_o, far, true), Some(above));
        }
        assert_eq!(look.waypoint(&w_h_o, far, true), None);
        assert_eq!(look.waypoint(&w_h_o, far, true), None);
    }

    #[test]
    fn speed_is_limited_and_the_scale_only_changes_the_gain() {
        let config = ControlConfig::default();
        let e_h_g = Isometry3::translation(0.0, 0.0, 0.12);
        let w_h_o = Isometry3::translation(0.0, 0.5, 0.6);
        let w_h_e = Isometry3::translation(0.0, 0.1, 0.5);
        let c = servo(&config, &w_h_e, &e_h_g, 1.0, &w_h_o);
        assert!((c.e_screw.v().norm() - config.max_speed_m_s).abs() < 1e-12);
        // The same configuration seen in a space scaled by 1.3 commands the same motion.
        let scaled = |h: &Isometry3<f64>| {
            Isometry3::from_parts(Translation3::from(h.translation.vector * 1.3), h.rotation)
        };
        let near = Isometry3::translation(0.0, 0.48, 0.48);
        let a = servo(&config, &near, &e_h_g, 1.0, &w_h_o);
        let b = servo(&config, &scaled(&near), &e_h_g, 1.3, &scaled(&w_h_o));
        assert!(
            (a.e_screw.v() - b.e_screw.v()).norm() < 1e-12 && (a.error_m - b.error_m).abs() < 1e-12
        );
    }
}
