//! What a decoded message must satisfy before a service sees it: every peer
//! is untrusted, and serde checks only the shape. Bounds are far beyond what
//! vservo itself sends, so they refuse only the absurd: sizes that would
//! exhaust memory, ids that would name files, values no geometry has.

use crate::calibration::{Calibration, CameraInfo};
use crate::config::{ControlConfig, FilterConfig};
use crate::keys::valid_task_id;
use crate::messages::*;
use crate::scenario::{IMAGE_HEIGHT, IMAGE_WIDTH};

/// The first field of a message that failed its check.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}` {message}")]
pub struct Invalid {
    pub field: String,
    pub message: String,
}

/// Largest magnitude of a position (m), a velocity or an angle that a
/// message may carry.
const MAX_VALUE: f64 = 1e6;
/// Largest text a message may carry (bytes).
const MAX_TEXT: usize = 16 * 1024;
/// Most service names a task may list.
const MAX_SERVICES: usize = 16;
/// Largest covariance an estimate may carry, with room above the filter's 21 × 21.
const MAX_COVARIANCE: usize = 32 * 32;
/// Largest image side (px).
pub const MAX_IMAGE_SIDE: u32 = 8192;

impl Invalid {
    /// The same failure, its field inside `outer`.
    pub fn within(self, outer: &str) -> Invalid {
        Invalid {
            field: format!("{outer}.{}", self.field),
            ..self
        }
    }
}

/// A message's own check; the default accepts what serde accepted.
pub trait Check {
    fn check(&self) -> Result<(), Invalid> {
        Ok(())
    }
}

fn fail(field: &str, message: impl Into<String>) -> Result<(), Invalid> {
    Err(Invalid {
        field: field.to_string(),
        message: message.into(),
    })
}

fn value(field: &str, x: f64) -> Result<(), Invalid> {
    if x.is_finite() && x.abs() <= MAX_VALUE {
        Ok(())
    } else {
        fail(
            field,
            format!("must be finite and within ±{MAX_VALUE}, got {x}"),
        )
    }
}

fn values(field: &str, xs: &[f64]) -> Result<(), Invalid> {
    xs.iter()
        .enumerate()
        .try_for_each(|(i, &x)| value(&format!("{field}[{i}]"), x))
}

fn text(field: &str, s: &str) -> Result<(), Invalid> {
    if s.len() > MAX_TEXT {
        return fail(field, format!("is {} bytes, at most {MAX_TEXT}", s.len()));
    }
    Ok(())
}

fn opt_text(field: &str, s: &Option<String>) -> Result<(), Invalid> {
    s.as_deref().map_or(Ok(()), |s| text(field, s))
}

fn id(field: &str, s: &str) -> Result<(), Invalid> {
    if valid_task_id(s) {
        Ok(())
    } else {
        fail(
            field,
            format!("must be 1 to 64 of [A-Za-z0-9_-], got {s:?}"),
        )
    }
}

fn names(field: &str, names: &[Service]) -> Result<(), Invalid> {
    if names.len() > MAX_SERVICES {
        return fail(
            field,
            format!("lists {}, at most {MAX_SERVICES}", names.len()),
        );
    }
    Ok(())
}

fn time(field: &str, t: f64) -> Result<(), Invalid> {
    if t.is_finite() && (0.0..=1e9).contains(&t) {
        Ok(())
    } else {
        fail(
            field,
            format!("must be a sim time from 0 to 1e9 s, got {t}"),
        )
    }
}

fn pose(field: &str, p: &Pose) -> Result<(), Invalid> {
    let (v, q) = (&p.position, &p.orientation);
    values(&format!("{field}.position"), &[v.x, v.y, v.z])?;
    let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    if !(0.5..=2.0).contains(&n) {
        return fail(
            &format!("{field}.orientation"),
            format!("must be a unit quaternion, got norm {n}"),
        );
    }
    Ok(())
}

fn vec3(field: &str, v: &Vec3) -> Result<(), Invalid> {
    values(field, &[v.x, v.y, v.z])
}

pub(crate) fn twist(field: &str, t: &Twist) -> Result<(), Invalid> {
    values(&format!("{field}.omega"), &t.omega)?;
    values(&format!("{field}.v"), &t.v)
}

/// `x` in (lo, hi] when `open`, else in [lo, hi].
fn within(field: &str, x: f64, lo: f64, hi: f64, open: bool) -> Result<(), Invalid> {
    let inside = x.is_finite() && x <= hi && if open { x > lo } else { x >= lo };
    if inside {
        Ok(())
    } else {
        let low = if open { "(" } else { "[" };
        fail(
            field,
            format!("must be a number in {low}{lo}, {hi}], got {x}"),
        )
    }
}

fn count(field: &str, n: u32, lo: u32, hi: u32) -> Result<(), Invalid> {
    if (lo..=hi).contains(&n) {
        Ok(())
    } else {
        fail(field, format!("must be from {lo} to {hi}, got {n}"))
    }
}

/// The arm's and head's limits a task may set: the simulated Puma's joints
/// reach about 0.5 m/s and 2 rad/s at the tool; the head turns at 5 rad/s.
impl Check for ControlConfig {
    fn check(&self) -> Result<(), Invalid> {
        within("k_rotation", self.k_rotation, 0.0, 10.0, true)?;
        within("k_translation", self.k_translation, 0.0, 10.0, true)?;
        within("max_speed_m_s", self.max_speed_m_s, 0.0, 0.5, true)?;
        within("max_rate_rad_s", self.max_rate_rad_s, 0.0, 2.0, true)?;
        within("done_m", self.done_m, 0.0, 0.1, true)?;
        within("done_rad", self.done_rad, 0.0, 0.5, true)?;
        count("settle_frames", self.settle_frames, 1, 1000)?;
        within("gaze_switch_m", self.gaze_switch_m, 0.0, 10.0, false)?;
        within("gaze_rate_rad_s", self.gaze_rate_rad_s, 0.0, 5.0, true)?;
        within("clear_height_m", self.clear_height_m, 0.0, 1.0, false)?;
        within("clear_speed_m_s", self.clear_speed_m_s, 0.0, 0.5, true)?;
        for (i, &x) in self.home_w_m.iter().enumerate() {
            within(&format!("home_w_m[{i}]"), x, -10.0, 10.0, false)?;
        }
        for (i, &x) in self.search_rad.iter().enumerate() {
            within(&format!("search_rad[{i}]"), x, 0.0, 1.0, false)?;
        }
        count("search_after_frames", self.search_after_frames, 0, 100_000)?;
        count("search_dwell_frames", self.search_dwell_frames, 1, 10_000)
    }
}

impl Check for FilterConfig {
    fn check(&self) -> Result<(), Invalid> {
        let positive = [
            ("pixel_sigma_px", self.pixel_sigma_px),
            ("kinematic_sigma_m", self.kinematic_sigma_m),
            ("kinematic_sigma_rad", self.kinematic_sigma_rad),
            ("step_tolerance", self.step_tolerance),
            ("verge_sigma_rad", self.verge_sigma_rad),
            ("verge_observable_rad", self.verge_observable_rad),
            ("focal_sigma", self.focal_sigma),
        ];
        for (field, x) in positive {
            within(field, x, 0.0, MAX_VALUE, true)?;
        }
        let non_negative = [
            ("acceleration_sigma", self.acceleration_sigma),
            (
                "angular_acceleration_sigma",
                self.angular_acceleration_sigma,
            ),
            ("hand_eye_walk_m", self.hand_eye_walk_m),
            ("hand_eye_walk_rad", self.hand_eye_walk_rad),
            ("scale_walk", self.scale_walk),
            ("verge_walk_rad", self.verge_walk_rad),
            ("focal_walk", self.focal_walk),
        ];
        for (field, x) in non_negative {
            within(field, x, 0.0, MAX_VALUE, false)?;
        }
        for (i, &x) in self.initial_sigma.iter().enumerate() {
            within(&format!("initial_sigma[{i}]"), x, 0.0, MAX_VALUE, true)?;
        }
        // Each iteration is a solve per frame: more would miss the frame.
        count("max_iterations", self.max_iterations, 1, 50)
    }
}

impl Check for TaskSpec {
    fn check(&self) -> Result<(), Invalid> {
        id("id", &self.id)?;
        self.scenario.validate().map_err(|e| match e {
            crate::ScenarioError::Invalid { field, message } => Invalid {
                field: format!("scenario.{field}"),
                message,
            },
            other => Invalid {
                field: "scenario".into(),
                message: other.to_string(),
            },
        })?;
        names("services", &self.services)?;
        self.control.check().map_err(|e| e.within("control"))?;
        self.filter.check().map_err(|e| e.within("filter"))?;
        if let Some(r) = &self.recording {
            text("recording", r)?;
            if r.contains('\0') || !r.ends_with(".mcap") {
                return fail(
                    "recording",
                    format!("must be a path ending .mcap, got {r:?}"),
                );
            }
        }
        if let Some(c) = &self.calibration {
            c.check().map_err(|e| e.within("calibration"))?;
        }
        self.worker.as_deref().map_or(Ok(()), |w| id("worker", w))
    }
}

/// A pose of the calibration: unit to 1e-6, since it is read back as it is.
fn unit_pose(field: &str, p: &Pose) -> Result<(), Invalid> {
    pose(field, p)?;
    let q = &p.orientation;
    let n = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    if (n - 1.0).abs() > 1e-6 {
        return fail(
            &format!("{field}.orientation"),
            format!("must be a unit quaternion to 1e-6, got norm {n}"),
        );
    }
    Ok(())
}

fn camera_info(field: &str, c: &CameraInfo) -> Result<(), Invalid> {
    if (c.width, c.height) != (IMAGE_WIDTH, IMAGE_HEIGHT) {
        return fail(
            &format!("{field}.width"),
            format!(
                "and height must be the images' {IMAGE_WIDTH} x {IMAGE_HEIGHT}, got {} x {}",
                c.width, c.height
            ),
        );
    }
    if !matches!(c.distortion_model.as_str(), "plumb_bob" | "") {
        return fail(
            &format!("{field}.distortion_model"),
            format!("must be plumb_bob, got {:?}", c.distortion_model),
        );
    }
    if c.d.len() > 14 || c.d.iter().any(|&x| x != 0.0) {
        return fail(
            &format!("{field}.d"),
            "must be zeros: vservo models undistorted pinholes (undistort the images first)",
        );
    }
    let k = &c.k;
    within(&format!("{field}.k[0]"), k[0], 50.0, 20000.0, false)?;
    within(&format!("{field}.k[4]"), k[4], 50.0, 20000.0, false)?;
    within(
        &format!("{field}.k[2]"),
        k[2],
        -0.5,
        c.width as f64 - 0.5,
        false,
    )?;
    within(
        &format!("{field}.k[5]"),
        k[5],
        -0.5,
        c.height as f64 - 0.5,
        false,
    )?;
    for (i, want) in [(1, 0.0), (3, 0.0), (6, 0.0), (7, 0.0), (8, 1.0)] {
        if k[i] != want {
            return fail(
                &format!("{field}.k[{i}]"),
                format!("must be {want} (a pinhole without skew), got {}", k[i]),
            );
        }
    }
    let identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    if c.r != identity {
        return fail(
            &format!("{field}.r"),
            "must be the identity: the images are not rectified",
        );
    }
    let p = [
        k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
    ];
    if c.p != p {
        return fail(&format!("{field}.p"), "must be [K | 0]");
    }
    Ok(())
}

/// Outside these bounds no geometry of vservo's kind (a head on a torso,
/// an arm's reach) would fit.
impl Check for Calibration {
    fn check(&self) -> Result<(), Invalid> {
        let c = &self.cameras;
        within(
            "cameras.half_baseline_m",
            c.half_baseline_m,
            0.005,
            1.0,
            false,
        )?;
        within("cameras.verge_rad", c.verge_rad, -0.6, 0.6, false)?;
        camera_info("cameras.left", &c.left)?;
        camera_info("cameras.right", &c.right)?;
        if c.left.k != c.right.k {
            return fail(
                "cameras.right.k",
                "must equal cameras.left.k: vservo's rig has one set of intrinsics",
            );
        }
        for (i, row) in self.arm.dh.iter().enumerate() {
            let f = format!("arm.dh[{i}]");
            within(&format!("{f}.d_m"), row.d_m, -5.0, 5.0, false)?;
            within(&format!("{f}.a_m"), row.a_m, -5.0, 5.0, false)?;
            within(&format!("{f}.alpha_rad"), row.alpha_rad, -7.0, 7.0, false)?;
            within(&format!("{f}.offset_rad"), row.offset_rad, -7.0, 7.0, false)?;
            let [lo, hi] = row.qlim_rad;
            within(&format!("{f}.qlim_rad[0]"), lo, -7.0, 7.0, false)?;
            within(&format!("{f}.qlim_rad[1]"), hi, lo, 7.0, false)?;
        }
        for (i, g) in self.gripper.e_g_m.iter().enumerate() {
            for (j, &x) in g.iter().enumerate() {
                within(&format!("gripper.e_g_m[{i}][{j}]"), x, -0.5, 0.5, false)?;
            }
        }
        unit_pose("gripper.e_h_g", &self.gripper.e_h_g)?;
        unit_pose("b_h_w_prior", &self.b_h_w_prior)
    }
}

impl Check for Start {
    fn check(&self) -> Result<(), Invalid> {
        names("services", &self.services)
    }
}

impl Check for Ready {
    fn check(&self) -> Result<(), Invalid> {
        id("service", &self.service)
    }
}

impl Check for ImageHeader {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        for (field, side) in [("width", self.width), ("height", self.height)] {
            if side == 0 || side > MAX_IMAGE_SIDE {
                return fail(
                    field,
                    format!("must be 1 to {MAX_IMAGE_SIDE} px, got {side}"),
                );
            }
        }
        values("gaze", &self.gaze)
    }
}

impl Check for KinematicPose {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        values("encoders_rad", &self.encoders_rad)?;
        pose("b_h_e", &self.b_h_e)
    }
}

impl Check for GroundTruth {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        pose("w_h_e", &self.w_h_e)?;
        pose("w_h_g", &self.w_h_g)?;
        pose("w_h_o", &self.w_h_o)?;
        pose("b_h_w", &self.b_h_w)?;
        for (field, v) in [
            ("g3", &self.g3),
            ("g5", &self.g5),
            ("a", &self.a),
            ("b", &self.b),
        ] {
            vec3(field, v)?;
        }
        values("joints_rad", &self.joints_rad)?;
        value("max_joint_speed", self.max_joint_speed)?;
        opt_text("saturation", &self.saturation)
    }
}

impl Check for LedMeasurement {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        values("gaze", &self.gaze)?;
        for (i, led) in self.leds.iter().enumerate() {
            if let Some(px) = led {
                values(&format!("leds[{i}]"), px)?;
            }
        }
        Ok(())
    }
}

impl Check for InitResult {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        values("gaze", &self.gaze)?;
        if let Some(p) = &self.w_h_e {
            pose("w_h_e", p)?;
        }
        if let Some(k) = self.k1 {
            within("k1", k, 0.0, f64::MAX, true)?;
        }
        if let Some([verge, focal]) = self.camera_correction {
            within("camera_correction[0]", verge, -0.5, 0.5, false)?;
            within("camera_correction[1]", focal, -0.9, 0.9, true)?;
        }
        if !matches!(self.fit_covariance.len(), 0 | 49) {
            return fail(
                "fit_covariance",
                format!(
                    "has {} entries, a 7x7 matrix has 49",
                    self.fit_covariance.len()
                ),
            );
        }
        values("fit_covariance", &self.fit_covariance)?;
        text("message", &self.message)
    }
}

impl Check for ObjectObservation {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        values("gaze", &self.gaze)?;
        if let Some(a) = &self.a {
            vec3("a", a)?;
        }
        if let Some(b) = &self.b {
            vec3("b", b)?;
        }
        if let Some(angle) = self.view_gaze_rad {
            within("view_gaze_rad", angle, 0.0, std::f64::consts::PI, false)?;
        }
        self.w_h_o.as_ref().map_or(Ok(()), |p| pose("w_h_o", p))
    }
}

impl Check for Estimate {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        pose("w_h_e", &self.w_h_e)?;
        twist("velocity", &self.velocity)?;
        pose("b_h_w", &self.b_h_w)?;
        for (field, x) in [
            ("k1", self.k1),
            ("verge_correction_rad", self.verge_correction_rad),
            ("focal_correction", self.focal_correction),
        ] {
            if let Some(x) = x {
                value(field, x)?;
            }
        }
        // K1 scales the LED model: at or below 0 there is no gripper.
        if let Some(k) = self.k1
            && k <= 0.0
        {
            return fail("k1", format!("must be positive, got {k}"));
        }
        // A focal length scaled by 1 + δf must stay a focal length.
        if let Some(f) = self.focal_correction
            && f.abs() >= 0.9
        {
            return fail("focal_correction", format!("must be within ±0.9, got {f}"));
        }
        if self.covariance.len() > MAX_COVARIANCE {
            return fail(
                "covariance",
                format!(
                    "has {} entries, at most {MAX_COVARIANCE}",
                    self.covariance.len()
                ),
            );
        }
        // Six LEDs a camera, two cameras, two coordinates each, and the
        // kinematic pose's six: a χ² band of more degrees of freedom is no
        // frame of this filter, and its quantile search runs for weeks.
        if self.dof > MAX_DOF {
            return fail(
                "dof",
                format!("must be at most {MAX_DOF}, got {}", self.dof),
            );
        }
        if let Some(n) = self.leds_used.iter().find(|&&n| n > LEDS) {
            return fail("leds_used", format!("at most {LEDS} a camera, got {n}"));
        }
        // NIS is unbounded: a filter far off is what it measures.
        Ok(())
    }
}

/// The gripper's LEDs (the model's `LED_COUNT`, which schemas does not see).
const LEDS: usize = 6;
/// Degrees of freedom of one filter update at most: both cameras' LEDs and
/// the kinematic pose.
const MAX_DOF: usize = 2 * 2 * LEDS + 6;

impl Check for ControlScrew {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        twist("e_screw", &self.e_screw)?;
        for (field, x) in [("error_m", self.error_m), ("error_rad", self.error_rad)] {
            if let Some(x) = x {
                value(field, x)?;
            }
        }
        Ok(())
    }
}

impl Check for HeadCommand {
    fn check(&self) -> Result<(), Invalid> {
        values("gaze", &self.gaze)
    }
}

impl Check for CaptureRequest {
    fn check(&self) -> Result<(), Invalid> {
        self.gaze.as_ref().map_or(Ok(()), |g| values("gaze", g))
    }
}

impl Check for Status {
    fn check(&self) -> Result<(), Invalid> {
        time("t", self.t)?;
        opt_text("error", &self.error)?;
        opt_text("unmeasured_reason", &self.unmeasured_reason)?;
        opt_text("doubt", &self.doubt)
    }
}

impl Check for TaskResult {
    fn check(&self) -> Result<(), Invalid> {
        id("id", &self.id)?;
        time("sim_time_s", self.sim_time_s)?;
        opt_text("recording", &self.recording)?;
        opt_text("error", &self.error)?;
        opt_text("unmeasured_reason", &self.unmeasured_reason)
    }
}

impl Check for Fault {
    fn check(&self) -> Result<(), Invalid> {
        text("service", &self.service)?;
        text("message", &self.message)
    }
}

impl Check for Recorded {
    fn check(&self) -> Result<(), Invalid> {
        text("path", &self.path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::decode;

    fn spec() -> serde_json::Value {
        serde_json::to_value(TaskSpec {
            id: "t1".into(),
            controller: Controller::Hybrid,
            scenario: crate::Preset::Table1.scenario(),
            seed: 1,
            clock: Clock::Lockstep,
            services: vec![Service::Sim, Service::Vision],
            recording: None,
            worker: None,
            control: Default::default(),
            filter: Default::default(),
            calibration: None,
        })
        .unwrap()
    }

    fn refused(v: serde_json::Value) -> String {
        let bytes = serde_json::to_vec(&v).unwrap();
        decode::<TaskSpec>(&bytes).unwrap_err().to_string()
    }

    #[test]
    fn a_well_formed_spec_passes() {
        let bytes = serde_json::to_vec(&spec()).unwrap();
        decode::<TaskSpec>(&bytes).unwrap();
    }

    #[test]
    fn a_spec_from_a_peer_is_validated_and_the_error_names_the_field() {
        let mut v = spec();
        v["scenario"]["distractors"] = 4_000_000_000u64.into();
        assert!(refused(v).contains("scenario.distractors"));
        let mut v = spec();
        v["id"] = "../../etc/x".into();
        assert!(refused(v).contains("`id`"));
        let mut v = spec();
        v["services"] = serde_json::json!(["sim/../x"]);
        assert!(refused(v).contains("services[0]"));
        let mut v = spec();
        v["recording"] = "/tmp/x.sh".into();
        assert!(refused(v).contains("`recording`"));
        let mut v = spec();
        v["worker"] = "".into();
        assert!(refused(v).contains("`worker`"));
        let mut v = spec();
        v["scenario"] = serde_json::to_value(crate::Preset::Occlusion.scenario()).unwrap();
        let occlusion = v["scenario"]["occlusions"][0].clone();
        v["scenario"]["occlusions"] = serde_json::Value::Array(vec![occlusion; 65]);
        assert!(refused(v).contains("scenario.occlusions"));
    }

    #[test]
    fn a_specs_settings_take_defaults_where_absent_and_are_bounded() {
        // A spec of before the settings decodes with the defaults.
        let mut v = spec();
        v.as_object_mut().unwrap().remove("control");
        v.as_object_mut().unwrap().remove("filter");
        let old = decode::<TaskSpec>(&serde_json::to_vec(&v).unwrap()).unwrap();
        assert_eq!(old.control, ControlConfig::default());
        assert_eq!(old.filter, FilterConfig::default());
        // A partial object changes only what it names.
        let mut v = spec();
        v["control"] = serde_json::json!({"k_translation": 0.5});
        let some = decode::<TaskSpec>(&serde_json::to_vec(&v).unwrap()).unwrap();
        assert_eq!(some.control.k_translation, 0.5);
        assert_eq!(some.control.k_rotation, ControlConfig::default().k_rotation);
        for (section, field, bad, named) in [
            (
                "control",
                "max_speed_m_s",
                serde_json::json!(3.0),
                "control.max_speed_m_s",
            ),
            (
                "control",
                "k_rotation",
                serde_json::json!(0.0),
                "control.k_rotation",
            ),
            (
                "control",
                "settle_frames",
                serde_json::json!(0),
                "control.settle_frames",
            ),
            (
                "control",
                "home_w_m",
                serde_json::json!([0.0, 1e9, 0.0]),
                "control.home_w_m[1]",
            ),
            (
                "filter",
                "pixel_sigma_px",
                serde_json::json!(-1.0),
                "filter.pixel_sigma_px",
            ),
            (
                "filter",
                "max_iterations",
                serde_json::json!(1000),
                "filter.max_iterations",
            ),
            (
                "filter",
                "initial_sigma",
                serde_json::json!([1, 1, 1, 0, 1, 1, 1]),
                "filter.initial_sigma[3]",
            ),
        ] {
            let mut v = spec();
            v[section] = serde_json::json!({ field: bad });
            let why = refused(v);
            assert!(why.contains(named), "{field}: {why}");
        }
        // A field no setting has is refused by name.
        let mut v = spec();
        v["filter"] = serde_json::json!({"pixel_sigma": 1.0});
        assert!(refused(v).contains("pixel_sigma"));
    }

    #[test]
    fn an_estimate_without_a_gripper_or_a_focal_length_is_refused() {
        let identity = Pose::from(&nalgebra::Isometry3::identity());
        let estimate = Estimate {
            frame: 224,
            t: 8.96,
            controller: Controller::HybridVerge,
            w_h_e: identity,
            velocity: Twist::default(),
            b_h_w: identity,
            k1: Some(1.0),
            verge_correction_rad: Some(0.0),
            focal_correction: Some(0.0),
            covariance: vec![],
            gating: Gating::Stereo,
            leds_used: [6, 6],
            iterations: 1,
            nis: 1.0,
            dof: 24,
        };
        estimate.check().unwrap();
        for (field, bad) in [
            (
                "k1",
                Estimate {
                    k1: Some(-0.02),
                    ..estimate.clone()
                },
            ),
            (
                "k1",
                Estimate {
                    k1: Some(0.0),
                    ..estimate.clone()
                },
            ),
            (
                "focal_correction",
                Estimate {
                    focal_correction: Some(-1.0),
                    ..estimate.clone()
                },
            ),
        ] {
            let e = decode::<Estimate>(&serde_json::to_vec(&bad).unwrap()).unwrap_err();
            assert!(e.to_string().contains(&format!("`{field}`")), "{e}");
        }
    }

    #[test]
    fn absurd_values_in_messages_are_refused() {
        let screw = ControlScrew {
            frame: u64::MAX,
            t: 1.0,
            e_screw: Twist {
                omega: [0.0; 3],
                v: [1e300, 0.0, 0.0],
            },
            error_m: None,
            error_rad: None,
            converged: false,
            stale: false,
            searching: false,
        };
        let e = decode::<ControlScrew>(&serde_json::to_vec(&screw).unwrap()).unwrap_err();
        assert!(e.to_string().contains("e_screw.v[0]"), "{e}");
        let mut pose = KinematicPose {
            frame: 1,
            t: 0.0,
            encoders_rad: [0.0; 6],
            b_h_e: Pose::from(&nalgebra::Isometry3::identity()),
        };
        pose.b_h_e.orientation.w = 0.0;
        let e = decode::<KinematicPose>(&serde_json::to_vec(&pose).unwrap()).unwrap_err();
        assert!(e.to_string().contains("b_h_e.orientation"), "{e}");
        // A χ² band of 2^63 degrees of freedom hung the supervisor's search.
        let estimate = r#"{"frame": 100, "t": 4.0, "controller": "hybrid-verge",
            "w_h_e": {"position": {"x": 0.128, "y": 0.071, "z": 0.529},
                      "orientation": {"x": -0.33, "y": 0.631, "z": 0.61, "w": 0.347}},
            "velocity": {"omega": [0.0, 0.0, 0.0], "v": [0.0, 0.0, 0.0]},
            "b_h_w": {"position": {"x": 0.024, "y": 0.239, "z": 0.926},
                      "orientation": {"x": -0.502, "y": 0.507, "z": -0.498, "w": 0.493}},
            "k1": 0.797, "verge_correction_rad": 0.056, "focal_correction": -0.035,
            "covariance": [], "gating": "stereo", "leds_used": [6, 6], "iterations": 2,
            "nis": 2.147, "dof": 30}"#;
        assert!(decode::<Estimate>(estimate.as_bytes()).is_ok());
        for (field, from, to) in [
            ("dof", r#""dof": 30"#, r#""dof": 9223372036854775808"#),
            ("leds_used", "[6, 6]", "[6, 7]"),
        ] {
            let e = decode::<Estimate>(estimate.replace(from, to).as_bytes()).unwrap_err();
            assert!(e.to_string().contains(field), "{e}");
        }
    }
}
