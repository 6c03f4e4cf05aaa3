//! The scenario: everything that makes one servo task's world (contract,
//! "Scenario"). Every field is optional: a missing top-level field takes the
//! `table1` value, a missing field inside a given object its neutral value
//! (no error, no noise). Unknown fields are an error.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Image size of both cameras (the paper's 384x288).
pub const IMAGE_WIDTH: u32 = 384;
pub const IMAGE_HEIGHT: u32 = 288;

/// Why a scenario was refused. `field` is the dotted path of the offending field.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("scenario field `{field}`: {message}")]
    Invalid { field: String, message: String },
    #[error("scenario is not valid JSON at `{path}`: {message}")]
    Parse { path: String, message: String },
    #[error(
        "unknown scenario preset `{0}`: use one of table1, occlusion, or a path to a .json file"
    )]
    UnknownPreset(String),
}

/// A pose offset given as a translation and a rotation vector (axis times
/// angle), the form of every error pose in a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct PoseError {
    /// Translation (m).
    pub translation_m: [f64; 3],
    /// Rotation vector: unit axis times angle (rad).
    pub rotation_rad: [f64; 3],
}

impl Default for PoseError {
    fn default() -> Self {
        Self {
            translation_m: [0.0; 3],
            rotation_rad: [0.0; 3],
        }
    }
}

/// How the calibrated camera model the estimator uses differs from the true
/// cameras the simulator renders with.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct CameraError {
    /// Calibrated baseline = this x true baseline (0.1 to 5).
    pub baseline_scale: f64,
    /// Calibrated verge = true verge + this (rad, |x| <= 0.3).
    pub verge_offset_rad: f64,
    /// Calibrated focal length = this x true focal length (0.5 to 2).
    pub focal_scale: f64,
}

impl Default for CameraError {
    fn default() -> Self {
        Self {
            baseline_scale: 1.0,
            verge_offset_rad: 0.0,
            focal_scale: 1.0,
        }
    }
}

/// The nominal Puma model's joint offsets minus the true arm's (rad).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct KinematicError {
    /// One offset per joint (rad, |x| <= 0.2).
    pub joint_offset_rad: [f64; 6],
}

/// Sensor noise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Noise {
    /// Standard deviation of the Gaussian noise added to every pixel and
    /// colour channel of the rendered images, in 8-bit pixel values (0 to 50).
    pub pixel_sigma_px: f64,
    /// Standard deviation of the joint encoder noise (rad, 0 to 0.05).
    pub joint_sigma_rad: f64,
}

impl Default for Noise {
    fn default() -> Self {
        Self {
            pixel_sigma_px: 2.0,
            joint_sigma_rad: 0.0,
        }
    }
}

#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum CameraSide {
    Left,
    Right,
}

impl CameraSide {
    /// `left` or `right`, as in keys, topics and JSON.
    pub fn name(self) -> &'static str {
        match self {
            CameraSide::Left => "left",
            CameraSide::Right => "right",
        }
    }
}

/// A virtual obstacle drawn over one camera's image (the paper's experiment B).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Occlusion {
    pub camera: CameraSide,
    /// Start (s of sim time).
    pub from_s: f64,
    /// End (s); null: until the end of the task.
    #[serde(default)]
    pub to_s: Option<f64>,
    /// Rectangle x0, y0, x1, y1 in pixels, x1 and y1 exclusive.
    pub rect_px: [f64; 4],
}

impl Occlusion {
    pub fn active_at(&self, t: f64) -> bool {
        t >= self.from_s && self.to_s.is_none_or(|end| t < end)
    }
}

/// The true stereo head (an extension of the contract's scenario).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct HeadSetup {
    /// Half the baseline: the cameras sit at ᶜX = ∓b (m).
    pub half_baseline_m: f64,
    /// Toe-in of each camera towards the other (rad).
    pub verge_rad: f64,
    /// Focal length (px), the same for x and y.
    pub focal_px: f64,
}

impl Default for HeadSetup {
    fn default() -> Self {
        // A 200 mm baseline verged on a point about 0.66 m away, 46 degree field of view.
        Self {
            half_baseline_m: 0.1,
            verge_rad: 0.15,
            focal_px: 450.0,
        }
    }
}

/// Where the target's markers are (an extension of the contract's scenario).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct TargetSetup {
    /// Marker A in the head base frame W (x right, y down, z forward; m).
    pub a_w_m: [f64; 3],
    /// Marker B minus marker A, in W (m). Must not be vertical.
    pub b_minus_a_m: [f64; 3],
}

impl Default for TargetSetup {
    fn default() -> Self {
        // 0.30 m below and 0.60 m ahead of the head: 0.67 m from the cameras,
        // a 60 mm bar lying across the view, B to the left of A.
        Self {
            a_w_m: [0.05, 0.30, 0.60],
            b_minus_a_m: [-0.06, 0.0, 0.0],
        }
    }
}

/// One servo task's world (contract, "Scenario").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    /// The gripper's start pose relative to the goal: ᴼH_G at t = 0, with the
    /// translation in O's axes.
    pub initial_error: PoseError,
    pub camera_error: CameraError,
    /// The prior hand-eye transform ᴮH_W is the true one times this pose
    /// (applied on the W side).
    pub hand_eye_error: PoseError,
    pub kinematic_error: KinematicError,
    pub noise: Noise,
    /// Red blobs in the scene that are not LEDs (0 to 50).
    pub distractors: u32,
    pub occlusions: Vec<Occlusion>,
    /// Whether the LEDs are in view of both cameras at t = 0. Checked against
    /// the geometry when the world is built.
    pub gripper_visible_at_start: bool,
    /// Task time-out (s of sim time, up to 600).
    pub max_time_s: f64,
    pub head: HeadSetup,
    pub target: TargetSetup,
}

impl Default for Scenario {
    fn default() -> Self {
        Preset::Table1.scenario()
    }
}

/// The built-in scenarios.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// Experiment A (Table I): about 100 mm and 0.25 rad of initial error,
    /// gripper and target both in view, no occlusion.
    Table1,
    /// Experiment B (Fig. 8): the gripper starts out of view, the left image
    /// is occluded from 6 s on.
    Occlusion,
}

impl Preset {
    pub const ALL: [Preset; 2] = [Preset::Table1, Preset::Occlusion];

    pub fn name(self) -> &'static str {
        match self {
            Preset::Table1 => "table1",
            Preset::Occlusion => "occlusion",
        }
    }

    pub fn from_name(name: &str) -> Result<Preset, ScenarioError> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| ScenarioError::UnknownPreset(name.to_string()))
    }

    pub fn scenario(self) -> Scenario {
        let table1 = Scenario {
            // |t| = 98 mm, |r| = 0.235 rad: the paper's "about 100 mm and 0.25 rad".
            initial_error: PoseError {
                translation_m: [0.06, -0.05, -0.06],
                rotation_rad: [0.1, -0.15, 0.15],
            },
            // The paper's head was calibrated by hand and its baseline and
            // verge drift as it moves: 5 % of baseline, half a degree of verge.
            camera_error: CameraError {
                baseline_scale: 0.95,
                verge_offset_rad: 0.01,
                focal_scale: 1.0,
            },
            // A prior from earlier trials that is off by 20 mm and 0.03 rad.
            hand_eye_error: PoseError {
                translation_m: [0.012, -0.01, 0.013],
                rotation_rad: [0.015, -0.02, 0.015],
            },
            // The nominal model's joint zeros are off by up to 0.02 rad.
            kinematic_error: KinematicError {
                joint_offset_rad: [0.01, -0.015, 0.02, 0.01, -0.01, 0.015],
            },
            noise: Noise::default(),
            distractors: 0,
            occlusions: Vec::new(),
            gripper_visible_at_start: true,
            max_time_s: 30.0,
            head: HeadSetup::default(),
            target: TargetSetup::default(),
        };
        match self {
            Preset::Table1 => table1,
            Preset::Occlusion => Scenario {
                // 0.34 m to the right of the goal, 0.1 m nearer the head and
                // 0.05 m higher: outside both fields of view.
                initial_error: PoseError {
                    translation_m: [0.10, -0.34, -0.05],
                    rotation_rad: [0.1, -0.15, 0.15],
                },
                distractors: 5,
                occlusions: vec![Occlusion {
                    camera: CameraSide::Left,
                    from_s: 6.0,
                    to_s: None,
                    rect_px: [0.0, 0.0, IMAGE_WIDTH as f64, IMAGE_HEIGHT as f64],
                }],
                gripper_visible_at_start: false,
                ..table1
            },
        }
    }
}

impl Scenario {
    /// Parses a scenario document and validates it. Errors name the field.
    pub fn from_json(text: &str) -> Result<Scenario, ScenarioError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let scenario: Scenario = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            ScenarioError::Parse {
                path,
                message: e.into_inner().to_string(),
            }
        })?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// A preset by name, or else a path to a scenario JSON file.
    pub fn load(preset_or_path: &str) -> Result<Scenario, ScenarioError> {
        if let Ok(preset) = Preset::from_name(preset_or_path) {
            return Ok(preset.scenario());
        }
        let path = std::path::Path::new(preset_or_path);
        if path.extension().is_some_and(|e| e == "json") || path.exists() {
            let text = std::fs::read_to_string(path).map_err(|e| ScenarioError::Invalid {
                field: "(file)".into(),
                message: format!("cannot read {}: {e}", path.display()),
            })?;
            return Scenario::from_json(&text);
        }
        Err(ScenarioError::UnknownPreset(preset_or_path.to_string()))
    }

    /// Checks every value for being finite and in its documented range.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let mut v = Validator::default();
        v.each(
            "initial_error.translation_m",
            &self.initial_error.translation_m,
            -0.5,
            0.5,
        );
        v.each(
            "initial_error.rotation_rad",
            &self.initial_error.rotation_rad,
            -1.0,
            1.0,
        );
        v.range(
            "camera_error.baseline_scale",
            self.camera_error.baseline_scale,
            0.1,
            5.0,
        );
        v.range(
            "camera_error.verge_offset_rad",
            self.camera_error.verge_offset_rad,
            -0.3,
            0.3,
        );
        v.range(
            "camera_error.focal_scale",
            self.camera_error.focal_scale,
            0.5,
            2.0,
        );
        v.each(
            "hand_eye_error.translation_m",
            &self.hand_eye_error.translation_m,
            -0.2,
            0.2,
        );
        v.each(
            "hand_eye_error.rotation_rad",
            &self.hand_eye_error.rotation_rad,
            -0.5,
            0.5,
        );
        v.each(
            "kinematic_error.joint_offset_rad",
            &self.kinematic_error.joint_offset_rad,
            -0.2,
            0.2,
        );
        v.range("noise.pixel_sigma_px", self.noise.pixel_sigma_px, 0.0, 50.0);
        v.range(
            "noise.joint_sigma_rad",
            self.noise.joint_sigma_rad,
            0.0,
            0.05,
        );
        v.range("distractors", self.distractors as f64, 0.0, 50.0);
        v.range("max_time_s", self.max_time_s, 0.04, 600.0);
        v.range("head.half_baseline_m", self.head.half_baseline_m, 0.01, 0.5);
        v.range("head.verge_rad", self.head.verge_rad, 0.0, 0.5);
        v.range("head.focal_px", self.head.focal_px, 50.0, 5000.0);
        v.each("target.a_w_m", &self.target.a_w_m, -2.0, 2.0);
        v.each("target.b_minus_a_m", &self.target.b_minus_a_m, -0.5, 0.5);
        if v.first.is_none() {
            let d = self.target.b_minus_a_m;
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if len < 0.01 {
                v.fail(
                    "target.b_minus_a_m",
                    format!("markers must be at least 10 mm apart, got {:.4} m", len),
                );
            } else if d[1].abs() / len > 0.9 {
                v.fail("target.b_minus_a_m", "must not be near vertical: the object frame O is fixed by A-B and W's vertical".into());
            }
            if self.target.a_w_m[2] < 0.2 {
                v.fail(
                    "target.a_w_m",
                    "marker A must be at least 0.2 m in front of the head (z)".into(),
                );
            }
        }
        if self.occlusions.len() > MAX_OCCLUSIONS {
            v.fail(
                "occlusions",
                format!("lists {}, at most {MAX_OCCLUSIONS}", self.occlusions.len()),
            );
        }
        for (i, o) in self.occlusions.iter().enumerate() {
            let f = |name: &str| format!("occlusions[{i}].{name}");
            v.range(&f("from_s"), o.from_s, 0.0, 1e6);
            if let Some(to) = o.to_s {
                v.range(&f("to_s"), to, 0.0, 1e6);
                if to.is_finite() && o.from_s.is_finite() && to <= o.from_s {
                    v.fail(
                        &f("to_s"),
                        format!("must be after from_s ({}), got {to}", o.from_s),
                    );
                }
            }
            let [x0, y0, x1, y1] = o.rect_px;
            v.range(&f("rect_px[0]"), x0, 0.0, IMAGE_WIDTH as f64);
            v.range(&f("rect_px[1]"), y0, 0.0, IMAGE_HEIGHT as f64);
            v.range(&f("rect_px[2]"), x1, 0.0, IMAGE_WIDTH as f64);
            v.range(&f("rect_px[3]"), y1, 0.0, IMAGE_HEIGHT as f64);
            if x1 <= x0 || y1 <= y0 {
                v.fail(
                    &f("rect_px"),
                    format!("must be x0 < x1 and y0 < y1, got {:?}", o.rect_px),
                );
            }
        }
        v.finish()
    }
}

/// Most occlusions a scenario may list: each costs every frame a test.
pub const MAX_OCCLUSIONS: usize = 64;

/// Collects the first failing field, so the message names it.
#[derive(Default)]
struct Validator {
    first: Option<ScenarioError>,
}

impl Validator {
    fn fail(&mut self, field: &str, message: String) {
        if self.first.is_none() {
            self.first = Some(ScenarioError::Invalid {
                field: field.to_string(),
                message,
            });
        }
    }

    fn range(&mut self, field: &str, x: f64, lo: f64, hi: f64) {
        if !x.is_finite() {
            self.fail(field, format!("must be a finite number, got {x}"));
        } else if x < lo || x > hi {
            self.fail(field, format!("must be between {lo} and {hi}, got {x}"));
        }
    }

    fn each(&mut self, field: &str, xs: &[f64], lo: f64, hi: f64) {
        for (i, &x) in xs.iter().enumerate() {
            self.range(&format!("{field}[{i}]"), x, lo, hi);
        }
    }

    fn finish(self) -> Result<(), ScenarioError> {
        self.first.map_or(Ok(()), Err)
    }
}
