//! The iterated EKF of section IV-C, in information form: each Gauss-Newton
//! iteration solves (P⁻¹ + HᵀR⁻¹H) δ = HᵀR⁻¹(r + H δ_j), which only needs
//! the 15 measured states' block of HᵀR⁻¹H. Gating decides, per frame, which
//! states take part; the others keep their value and covariance.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Point2, Point3, SMatrix, SVector};
use serde::{Deserialize, Serialize};
use vservo_model::LED_COUNT;

use vservo_schemas::check::Check;
pub use vservo_schemas::config::FilterConfig;
use vservo_vision::{CameraView, project_led_jacobian};

use crate::model::{Reading, kinematic_residual, predicted_kinematic_pose};
use crate::state::{
    Covariance, DIM, FOCAL, HAND_EYE_POS, HAND_EYE_ROT, MEASURED, OMEGA, POS, ROT, SCALE, State,
    Tangent, VEL, VERGE, transition,
};

/// Rows of the full measurement vector: LED i of camera c at 4i + 2c (u, v),
/// then the kinematic pose (position, rotation vector).
pub const MEASUREMENT_ROWS: usize = 4 * LED_COUNT + 6;
const KINEMATIC_ROW: usize = 4 * LED_COUNT;
/// The paper's threshold: fewer associated LEDs in a camera are not trusted.
pub const MIN_LEDS: usize = 3;

/// A frame the estimate does not explain has its NIS at the prior beyond
/// this band's upper bound, the 99 % quantile: δf then takes no part, and
/// an LED that alone explains the misfit is left out (`update`).
const MISFIT_COVERAGE: f64 = 0.98;
/// An LED is left out when leaving it out lowers the NIS by more than χ²₂'s
/// 99.9 % quantile and leaves the rest of the frame fitting as nineteen
/// frames in twenty do (below its 95 % quantile, the upper bound of the
/// band with `OUTLIER_REST_COVERAGE`): a misfit spread over the LEDs, such
/// as a verge error the state has yet to take up, leaves every LED in (at
/// the 99 % quantile, the first stereo frames after a monocular spell lost
/// LEDs and δν stopped at 0.042 of 0.05). At most
/// `MAX_OUTLIERS` a frame, never below `MIN_LEDS` in a camera. A blob half
/// behind the gripper's body, or merged with a distractor, sits a pixel or
/// more off (several σ): a campaign scene's one such LED held NIS near 70
/// for 50 frames and bent K1 by 4 %.
const OUTLIER_CHI2: f64 = 13.8;
const OUTLIER_REST_COVERAGE: f64 = 0.9;
const MAX_OUTLIERS: usize = 2;

/// Which estimator: the paper's hybrid filter; the hybrid filter that also
/// estimates the verge and focal-length corrections δν and δf; or the ECL
/// baseline (vision only, no scale, no hand-eye, no kinematics).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    Hybrid,
    HybridVerge,
    Ecl,
}

impl Variant {
    /// Whether the filter estimates K1 and the hand-eye transform and fuses
    /// the kinematics.
    pub fn calibrates(self) -> bool {
        matches!(self, Variant::Hybrid | Variant::HybridVerge)
    }

    /// How eq. 16 reads the estimated pose at `k1`: the paper's filters as
    /// metric; hybrid-verge as scaled by K1, so the kinematics see K1 too.
    pub fn reading(self, k1: f64) -> Reading {
        match self {
            Variant::HybridVerge => Reading::Scaled(k1),
            Variant::Hybrid | Variant::Ecl => Reading::Metric,
        }
    }
}

/// The diagonal initial covariance from a config's `initial_sigma`.
pub fn initial_covariance(config: &FilterConfig) -> Covariance {
    let s = config.initial_sigma;
    let blocks = [(POS, s[0]), (ROT, s[1]), (VEL, s[2]), (OMEGA, s[3])];
    let blocks = blocks
        .into_iter()
        .chain([(HAND_EYE_POS, s[4]), (HAND_EYE_ROT, s[5])]);
    let mut p = Covariance::zeros();
    for (start, sigma) in blocks {
        for k in start..start + 3 {
            p[(k, k)] = sigma * sigma;
        }
    }
    p[(SCALE, SCALE)] = s[6] * s[6];
    p[(VERGE, VERGE)] = config.verge_sigma_rad.powi(2);
    p[(FOCAL, FOCAL)] = config.focal_sigma.powi(2);
    p
}

/// How far a pose and K1 fitted through the calibrated cameras may be off
/// when hybrid-verge doubts their verge (δν's prior σ is 0.1 rad): a verge
/// error moves the fitted depth, and K1 with it (campaign seed 4242's s0130:
/// under a verge error of 0.066 rad the fit gave K1 3.08 for a true 1.49).
/// At the configured 5 mm the first stereo frames took δν to 0.006 ± 0.0014,
/// and the filter walked the rest of the way along the K1-δν valley so
/// slowly that the task converged with δν 24 σ short and the grasp 0.043 rad
/// truly off (s0155: δν 29 σ short, 0.046 rad off; 0.006 rad with these).
const UNCORRECTED_FIT_SIGMA_M: f64 = 0.05;
const UNCORRECTED_FIT_SIGMA_K1: f64 = 0.3;
/// The hand-eye prior is off by centimetres; so is a pose seen through it.
const PRIOR_POSE_SIGMA: f64 = 0.05;

/// Where a filter's first estimate comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// The kinematics through the hand-eye prior: no initialisation found
    /// the gripper.
    Prior,
    /// An initialisation's fit, through cameras the filter has corrected
    /// (a re-initialisation that kept them) or not.
    Fit { corrected: bool },
}

/// The config a filter starts with: as configured, but held as loosely as
/// its start is known (position and rotation from the prior; position and
/// K1, for hybrid-verge, from a fit through cameras it has not corrected).
pub fn start_config(config: &FilterConfig, variant: Variant, start: Start) -> FilterConfig {
    let mut config = *config;
    let s = &mut config.initial_sigma;
    match start {
        Start::Prior => {
            s[0] = s[0].max(PRIOR_POSE_SIGMA);
            s[1] = s[1].max(PRIOR_POSE_SIGMA);
        }
        Start::Fit { corrected: false } if variant == Variant::HybridVerge => {
            s[0] = s[0].max(UNCORRECTED_FIT_SIGMA_M);
            s[6] = s[6].max(UNCORRECTED_FIT_SIGMA_K1);
        }
        Start::Fit { .. } => {}
    }
    config
}

/// Discrete process noise of a config over `dt` (white-noise acceleration).
pub fn process_noise(config: &FilterConfig, dt: f64, variant: Variant) -> Covariance {
    let mut q = Covariance::zeros();
    for (pos, vel, sigma) in [
        (POS, VEL, config.acceleration_sigma),
        (ROT, OMEGA, config.angular_acceleration_sigma),
    ] {
        let s2 = sigma * sigma;
        for k in 0..3 {
            q[(pos + k, pos + k)] = s2 * dt.powi(3) / 3.0;
            q[(pos + k, vel + k)] = s2 * dt * dt / 2.0;
            q[(vel + k, pos + k)] = s2 * dt * dt / 2.0;
            q[(vel + k, vel + k)] = s2 * dt;
        }
    }
    if variant == Variant::HybridVerge {
        q[(VERGE, VERGE)] = config.verge_walk_rad.powi(2) * dt;
        q[(FOCAL, FOCAL)] = config.focal_walk.powi(2) * dt;
    }
    if variant.calibrates() {
        for k in 0..3 {
            q[(HAND_EYE_POS + k, HAND_EYE_POS + k)] = config.hand_eye_walk_m.powi(2) * dt;
            q[(HAND_EYE_ROT + k, HAND_EYE_ROT + k)] = config.hand_eye_walk_rad.powi(2) * dt;
        }
        q[(SCALE, SCALE)] = config.scale_walk.powi(2) * dt;
    }
    q
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    #[error(
        "{what} {index} is not a finite number; the measurement was rejected and the estimate is unchanged"
    )]
    NonFinite { what: &'static str, index: usize },
    #[error("the time step {0} s is not a finite number in [0, 60]; the estimate is unchanged")]
    BadTimeStep(f64),
    #[error("filter config field `{field}` {reason}")]
    Config { field: String, reason: String },
    #[error(
        "the covariance is no longer positive definite; the estimate is unchanged, re-initialise the filter"
    )]
    Covariance,
}

/// One frame's measurements.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measurements {
    /// Associated LED image positions (px), left camera then right; None:
    /// not seen or not associated.
    pub leds: [[Option<Point2<f64>>; LED_COUNT]; 2],
    /// ᴮH_E from the nominal kinematics at the encoders' reading.
    pub b_h_e: Option<Isometry3<f64>>,
}

impl Measurements {
    pub fn validate(&self) -> Result<(), FusionError> {
        for (c, what) in ["left LED", "right LED"].into_iter().enumerate() {
            for (i, p) in self.leds[c].iter().enumerate() {
                if p.is_some_and(|p| !(p.x.is_finite() && p.y.is_finite())) {
                    return Err(FusionError::NonFinite { what, index: i + 1 });
                }
            }
        }
        if let Some(h) = &self.b_h_e {
            let t = h.translation.vector.iter();
            if !t.chain(h.rotation.coords.iter()).all(|v| v.is_finite()) {
                return Err(FusionError::NonFinite {
                    what: "kinematic pose",
                    index: 0,
                });
            }
        }
        Ok(())
    }

    pub fn visible(&self) -> [usize; 2] {
        self.leds.map(|c| c.iter().flatten().count())
    }
}

/// What the measurement models need besides the state: the calibrated
/// cameras at this frame's gaze and the LED model ᴱG_i at the current finger
/// angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoGeometry {
    pub cameras: [CameraView; 2],
    pub e_g: [Point3<f64>; LED_COUNT],
}

impl StereoGeometry {
    pub fn validate(&self) -> Result<(), FusionError> {
        for (i, g) in self.e_g.iter().enumerate() {
            if !g.coords.iter().all(|v| v.is_finite()) {
                return Err(FusionError::NonFinite {
                    what: "LED model point",
                    index: i + 1,
                });
            }
        }
        for (c, cam) in self.cameras.iter().enumerate() {
            let k = &cam.intrinsics;
            let all = cam.cam_r_w.iter().chain(cam.cam_t_w.iter());
            if !all.chain(&[k.fx, k.fy, k.cx, k.cy]).all(|v| v.is_finite()) {
                return Err(FusionError::NonFinite {
                    what: "camera",
                    index: c,
                });
            }
        }
        Ok(())
    }
}

pub use vservo_schemas::messages::Gating;

/// What one update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateReport {
    pub gating: Gating,
    /// LEDs that entered the update, per camera.
    pub leds_used: [usize; 2],
    pub kinematic_used: bool,
    /// Which states took part (the others kept value and covariance).
    pub active: [bool; DIM],
    pub iterations: u32,
    /// Normalised innovation squared at the prior, and its degrees of freedom.
    pub nis: f64,
    pub dof: usize,
    /// LED measurements left out as outliers.
    pub outliers: usize,
    /// Innovation z ⊟ h(x⁻) in the measurement layout (zero where unused).
    pub innovation: SVector<f64, MEASUREMENT_ROWS>,
    pub used: [bool; MEASUREMENT_ROWS],
}

impl UpdateReport {
    /// A report of nothing measured yet.
    fn blank(gating: Gating, kinematic_used: bool, active: [bool; DIM]) -> Self {
        Self {
            gating,
            leds_used: [0; 2],
            kinematic_used,
            active,
            iterations: 0,
            nis: 0.0,
            dof: 0,
            outliers: 0,
            innovation: SVector::zeros(),
            used: [false; MEASUREMENT_ROWS],
        }
    }
}

/// The iterated EKF.
#[derive(Debug, Clone, PartialEq)]
pub struct Filter {
    variant: Variant,
    config: FilterConfig,
    state: State,
    covariance: Covariance,
    /// hybrid-verge: whether the first frame δν, δf enters is to tie the
    /// estimate to it (`tie_camera_at_first_stereo`).
    tie_pending: [bool; 2],
    /// The σ of δν and δf that tie is made with: their prior's, or what a
    /// re-initialisation that kept the cameras carried over.
    tie_sigma: [f64; 2],
}

/// Information of the measured states.
type Info = SMatrix<f64, MEASURED, MEASURED>;

/// One update's inputs to the linearisation: the geometry, the measurements
/// and what the gating let in.
struct Frame<'a> {
    geometry: &'a StereoGeometry,
    z: &'a Measurements,
    cams: [bool; 2],
    kinematic: bool,
    /// The states whose Jacobian columns count: the active and the considered.
    modelled: [bool; DIM],
}

/// `m` with the frozen states decoupled (identity rows and columns), so that
/// their step is exactly zero.
fn decoupled(mut m: Info, active: &[bool; DIM]) -> Info {
    for i in (0..MEASURED).filter(|&i| !active[i]) {
        m.row_mut(i).fill(0.0);
        m.column_mut(i).fill(0.0);
        m[(i, i)] = 1.0;
    }
    m
}

/// HᵀR⁻¹H and HᵀR⁻¹r of one linearisation over the measured states, with rᵀR⁻¹r.
struct Normal {
    lambda: Info,
    g: SVector<f64, MEASURED>,
    rr: f64,
}

/// The Schmidt-Kalman update's covariance, in Joseph form:
/// P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ, with the gain K = E P₍·,m₎ P_mm⁻¹ A⁻¹ HᵀR⁻¹ whose rows E keeps
/// only for the active states: A = P_mm⁻¹ + Λ and Λ = HᵀR⁻¹H over the
/// measured states. A state out of E keeps its covariance exactly; with every
/// state in E it is the optimal update, P − P₍·,m₎ (P_mm⁻¹ − P_mm⁻¹ A⁻¹ P_mm⁻¹) P₍m,·₎.
fn schmidt_covariance(
    p: &Covariance,
    prior_info: &Info,
    a: &nalgebra::Cholesky<f64, nalgebra::Const<MEASURED>>,
    lambda: &Info,
    active: &[bool; DIM],
) -> Covariance {
    let p_m = p.fixed_view::<DIM, MEASURED>(0, 0).into_owned();
    let p_mm = p.fixed_view::<MEASURED, MEASURED>(0, 0).into_owned();
    // Gᵀ = A⁻¹ P_mm⁻¹ P₍m,·₎, as A and P_mm⁻¹ are symmetric.
    let mut g = a.solve(&(prior_info * p_m.transpose())).transpose();
    for i in (0..DIM).filter(|&i| !active[i]) {
        g.row_mut(i).fill(0.0);
    }
    let l = g * lambda;
    let covariance = p - l * p_m.transpose() - p_m * l.transpose()
        + l * p_mm * l.transpose()
        + l * g.transpose();
    (covariance + covariance.transpose()) * 0.5
}

/// The whole error-state step: `applied` on the measured states, and on the
/// velocity what the measured states' whole solution `solved` implies
/// through their correlation in `p`: δv = P_vm P_mm⁻¹ δm.
fn full_step(
    p: &Covariance,
    applied: &SVector<f64, MEASURED>,
    solved: &SVector<f64, MEASURED>,
    prior_info: &Info,
) -> Tangent {
    let p_vm = p.fixed_view::<{ DIM - MEASURED }, MEASURED>(MEASURED, 0);
    let mut d = Tangent::zeros();
    d.fixed_rows_mut::<MEASURED>(0).copy_from(applied);
    d.fixed_rows_mut::<{ DIM - MEASURED }>(MEASURED)
        .copy_from(&(p_vm * (prior_info * solved)));
    d
}

impl Filter {
    /// A filter at `state` with the configured initial covariance. ECL keeps
    /// K1 = 1.
    pub fn new(variant: Variant, config: FilterConfig, state: State) -> Result<Self, FusionError> {
        config.check().map_err(|e| FusionError::Config {
            field: e.field,
            reason: e.message,
        })?;
        let mut state = state;
        if variant == Variant::Ecl {
            state.k1 = 1.0;
        }
        if variant != Variant::HybridVerge {
            state.verge = 0.0;
            state.focal = 0.0;
        }
        if !state.is_finite() {
            return Err(FusionError::NonFinite {
                what: "initial state",
                index: 0,
            });
        }
        Ok(Self {
            variant,
            config,
            state,
            covariance: initial_covariance(&config),
            tie_pending: [false; 2],
            tie_sigma: [config.verge_sigma_rad, config.focal_sigma],
        })
    }

    pub fn variant(&self) -> Variant {
        self.variant
    }

    pub fn config(&self) -> &FilterConfig {
        &self.config
    }

    pub fn state(&self) -> &State {
        &self.state
    }

    pub fn covariance(&self) -> &Covariance {
        &self.covariance
    }

    /// The camera corrections' variances of `earlier`, a filter on the same
    /// cameras, in place of the prior's: a re-initialisation that kept the
    /// cameras keeps what they are known to.
    pub fn carry_camera_variance(&mut self, earlier: &Filter) {
        for (k, i) in [VERGE, FOCAL].into_iter().enumerate() {
            self.covariance[(i, i)] = earlier.covariance[(i, i)];
            // The first stereo frame ties the estimate to them at this σ,
            // not the prior's (a campaign scene: δf's σ went from 0.0034 back
            // to the prior's 0.02 there, and δf walked 2.8 σ wrong).
            self.tie_sigma[k] = earlier.covariance[(i, i)].sqrt();
        }
    }

    /// hybrid-verge: the start holds δν and δf at their values (a fit, or
    /// kinematics that know nothing of them), so the first frame each
    /// enters ties the estimate to it (`tied_to`). Not for a start whose
    /// camera errors are independent of the rest.
    pub fn tie_camera_at_first_stereo(&mut self) {
        self.tie_pending = [self.variant == Variant::HybridVerge; 2];
    }

    /// `p` tied to the camera correction `state` (δν or δf). Until the
    /// first frame it enters nothing told it (the initialisation fits the
    /// pose and K1 at the calibrated cameras, one camera cannot see them),
    /// so the pose and K1 are what a fit at its current value gives, and
    /// would move with it as that fit does: s = −(JᵀJ)⁻¹ Jᵀ j over the LEDs'
    /// images at `geometry`, the hand-eye transform with them to keep eq.
    /// 16. The covariance then holds its variance along that direction,
    /// σ² d dᵀ, in place of its own row and column. Held apart, the pose and
    /// K1 stay pinned to the fit's, and δν, bound to them, crept towards the
    /// truth for seconds.
    fn tied_to(
        &self,
        p: &Covariance,
        geometry: &StereoGeometry,
        state: usize,
    ) -> Result<Covariance, FusionError> {
        let x = self.state;
        let w_r_e = x.w_h_e.rotation.to_rotation_matrix().into_inner();
        let w_p_e = x.w_h_e.translation.vector;
        let sigma = match state {
            VERGE => self.tie_sigma[0],
            _ => self.tie_sigma[1],
        };
        let mut jtj = SMatrix::<f64, 7, 7>::zeros();
        let mut jtc = SVector::<f64, 7>::zeros();
        for (c, toe_in) in [1.0, -1.0].into_iter().enumerate() {
            let view = geometry.cameras[c]
                .turned(toe_in * x.verge)
                .focused(1.0 + x.focal);
            for e_g in &geometry.e_g {
                let Some((_, jac)) = project_led_jacobian(&view, &w_r_e, &w_p_e, x.k1, e_g) else {
                    continue;
                };
                let jp = jac.fixed_columns::<7>(0);
                let jc = match state {
                    VERGE => jac.column(7) * toe_in,
                    _ => jac.column(8) / (1.0 + x.focal),
                };
                jtj += jp.transpose() * jp;
                jtc += jp.transpose() * jc;
            }
        }
        let s = -jtj.cholesky().ok_or(FusionError::Covariance)?.solve(&jtc);
        let reading = self.variant.reading(x.k1);
        let b_h_e = predicted_kinematic_pose(&x.b_h_w, &x.w_h_e, reading);
        let (_, h) = kinematic_residual(&x.b_h_w, &x.w_h_e, reading, &b_h_e);
        let moved = h.fixed_columns::<6>(0) * s.fixed_rows::<6>(0) + h.column(12) * s[6];
        let s_he = -h
            .fixed_columns::<6>(6)
            .into_owned()
            .lu()
            .solve(&moved)
            .ok_or(FusionError::Covariance)?;
        let mut d = Tangent::zeros();
        d.fixed_rows_mut::<6>(POS).copy_from(&s.fixed_rows::<6>(0));
        d.fixed_rows_mut::<6>(HAND_EYE_POS).copy_from(&s_he);
        d[SCALE] = s[6];
        d[state] = 1.0;
        let mut p = *p;
        p.row_mut(state).fill(0.0);
        p.column_mut(state).fill(0.0);
        p += d * d.transpose() * sigma.powi(2);
        if !p.iter().all(|v| v.is_finite()) {
            return Err(FusionError::Covariance);
        }
        Ok(p)
    }

    /// Time update over `dt` seconds.
    pub fn predict(&mut self, dt: f64) -> Result<(), FusionError> {
        if !(dt.is_finite() && (0.0..=60.0).contains(&dt)) {
            return Err(FusionError::BadTimeStep(dt));
        }
        let f = transition(&self.state, dt);
        self.state = self.state.predicted(dt);
        self.covariance =
            f * self.covariance * f.transpose() + process_noise(&self.config, dt, self.variant);
        Ok(())
    }

    /// The gating level, the states it lets take part, and the states whose
    /// Jacobian columns count. A modelled state kept out is *considered*
    /// (Schmidt): it keeps its value and covariance, but its uncertainty
    /// still widens the others'. So ᴮH_W is with no camera, and δν in a
    /// stereo frame too weak to pin it (`update`). K1, δν and δf leave
    /// a monocular frame: considered there, the pose slides along the one
    /// camera's depth with K1.
    fn gate(&self, z: &Measurements) -> (Gating, [bool; 2], bool, [bool; DIM], [bool; DIM]) {
        let n = z.visible();
        let cams = [n[0] >= MIN_LEDS, n[1] >= MIN_LEDS];
        let kinematic = self.variant.calibrates() && z.b_h_e.is_some();
        let gating = match (cams, kinematic) {
            ([true, true], _) => Gating::Stereo,
            ([true, false] | [false, true], _) => Gating::Monocular,
            (_, true) => Gating::Kinematic,
            _ => Gating::None,
        };
        let hybrid = self.variant.calibrates();
        let any = gating != Gating::None;
        let mut modelled = [any; DIM];
        for m in &mut modelled[HAND_EYE_POS..SCALE] {
            *m = any && hybrid && kinematic;
        }
        let stereo = gating == Gating::Stereo;
        modelled[SCALE] = stereo && hybrid;
        modelled[VERGE] = stereo && self.variant == Variant::HybridVerge;
        modelled[FOCAL] = modelled[VERGE];
        let mut active = modelled;
        for a in &mut active[HAND_EYE_POS..SCALE] {
            *a &= matches!(gating, Gating::Stereo | Gating::Monocular);
        }
        (gating, cams, kinematic, active, modelled)
    }

    /// σ (rad) to which a frame's measurements alone, of information Λ, pin
    /// δν with every other active state free: √((Λ⁻¹)_νν). None when they
    /// cannot pin it at all.
    fn verge_sigma(lambda: &Info, active: &[bool; DIM]) -> Option<f64> {
        let inverse = decoupled(*lambda, active).cholesky()?.inverse();
        Some(inverse[(VERGE, VERGE)].sqrt())
    }

    /// Measurement update with one frame. On error nothing changes.
    ///
    /// The measurements see only the first `MEASURED` states, so the
    /// Gauss-Newton iterations run on those (15x15) and the velocity follows
    /// through its correlation: δv = P_vm P_mm⁻¹ δm.
    pub fn update(
        &mut self,
        geometry: &StereoGeometry,
        z: &Measurements,
    ) -> Result<UpdateReport, FusionError> {
        z.validate()?;
        geometry.validate()?;
        let (gating, cams, kinematic, mut active, modelled) = self.gate(z);
        let mut report = UpdateReport::blank(gating, kinematic, active);
        if gating == Gating::None {
            return Ok(report);
        }
        let mut tied = None;
        if self.tie_pending[0] && modelled[VERGE] {
            tied = Some(self.tied_to(&self.covariance, geometry, VERGE)?);
        }
        let mut frame = Frame {
            geometry,
            z,
            cams,
            kinematic,
            modelled,
        };
        let (mut prior_info, mut first) = self.at_prior(
            tied.as_ref().unwrap_or(&self.covariance),
            &frame,
            &mut report,
        )?;
        let cleaned;
        if report.nis > misfit_bound(report.dof) {
            let p = tied.as_ref().unwrap_or(&self.covariance);
            let (z, outliers) = self.without_outliers(p, &frame, (report.nis, report.dof))?;
            if outliers > 0 {
                cleaned = z;
                frame.z = &cleaned;
                report.outliers = outliers;
                (prior_info, first) = self.at_prior(p, &frame, &mut report)?;
            }
        }
        // δf is a fine correction that depth, K1 and δν can all mimic: in a
        // frame the estimate does not explain (NIS beyond its 99 % quantile:
        // a start still settling, a wrong association) it would take up the
        // misfit and stay in that valley (seed 1's s0037 went to +0.73 and
        // stayed near +0.35), so such a frame only considers δf: it holds,
        // and its uncertainty still widens the others'. Its tie waits for
        // the first frame it takes part in.
        if modelled[FOCAL] && report.nis > misfit_bound(report.dof) {
            active[FOCAL] = false;
        } else if modelled[FOCAL] && self.tie_pending[1] {
            let p = self.tied_to(tied.as_ref().unwrap_or(&self.covariance), geometry, FOCAL)?;
            (prior_info, first) = self.at_prior(&p, &frame, &mut report)?;
            tied = Some(p);
        }
        let p = tied.as_ref().unwrap_or(&self.covariance);
        // Without δν observable in this frame, δν is only considered.
        if active[VERGE]
            && Self::verge_sigma(&first.lambda, &active)
                .is_none_or(|s| s >= self.config.verge_observable_rad)
        {
            active[VERGE] = false;
        }
        report.active = active;

        // Each iteration solves for every modelled state and moves only the
        // active ones: the Schmidt gain's rows are the optimal gain's. A
        // step is halved until it lowers the MAP cost δᵀP⁻¹δ + rᵀR⁻¹r with
        // K1 > 0 (a scale through 0 mirrors the gripper): a start fitted far
        // off along a tie can make one linearised step leave the valley
        // (seed 20261215's s0099: K1 from 2.9 to 0, δf to −1.5, with the
        // images matching at the prior; seed 20261216's s0025, fitted 2.5 m
        // away, K1 to −0.03 in its first stereo frame).
        let prior = self.state;
        let mut x = prior;
        let mut delta = SVector::<f64, MEASURED>::zeros();
        let mut solved_at = delta;
        let mut normal = first;
        let mut cost = normal.rr;
        let mut last = None;
        for j in 0..self.config.max_iterations {
            let a = prior_info + normal.lambda;
            let chol = a.cholesky().ok_or(FusionError::Covariance)?;
            let solved = chol.solve(&(normal.g + normal.lambda * delta));
            let mut next = solved;
            for i in (0..MEASURED).filter(|&i| !active[i]) {
                next[i] = 0.0;
            }
            report.iterations = j + 1;
            let step = next - delta;
            let small = step.dot(&(a * step)) < self.config.step_tolerance;
            last = Some((chol, normal.lambda));
            let mut t = 1.0;
            let accepted = loop {
                let d = delta + step * t;
                let s = solved_at + (solved - solved_at) * t;
                let moved = prior.plus(&full_step(p, &d, &s, &prior_info));
                if moved.k1 > 0.0 {
                    if small {
                        (delta, solved_at, x) = (d, s, moved);
                        break None;
                    }
                    let at = self.linearise(&moved, &frame, None);
                    let c = d.dot(&(prior_info * d)) + at.rr;
                    if c <= cost {
                        (delta, solved_at, x) = (d, s, moved);
                        break Some((at, c));
                    }
                }
                t *= 0.5;
                if t < 1e-3 {
                    break None;
                }
            };
            // Converged, or no step along this direction lowers the cost.
            let Some(at) = accepted else { break };
            (normal, cost) = at;
        }
        let (chol, lambda) = last.ok_or(FusionError::Covariance)?;
        let covariance = schmidt_covariance(p, &prior_info, &chol, &lambda, &active);
        if !x.is_finite() || !covariance.iter().all(|v| v.is_finite()) {
            return Err(FusionError::Covariance);
        }
        self.state = x;
        self.covariance = covariance;
        self.tie_pending[0] &= !frame.modelled[VERGE];
        self.tie_pending[1] &= !active[FOCAL];
        Ok(report)
    }

    /// The frame's measurements without the LEDs that alone explain its
    /// misfit, worst first (leave-one-out NIS), and how many were left out;
    /// `p` is the prior covariance, `at` the frame's (NIS, dof) under it.
    fn without_outliers(
        &self,
        p: &Covariance,
        frame: &Frame,
        at: (f64, usize),
    ) -> Result<(Measurements, usize), FusionError> {
        let mut z = *frame.z;
        let prior_info = Self::prior_information(p, &frame.modelled)?;
        let nis_of = |z: &Measurements| -> Result<(f64, usize), FusionError> {
            let mut report = UpdateReport::blank(Gating::None, false, [false; DIM]);
            self.linearise_at_prior(&prior_info, &Frame { z, ..*frame }, &mut report)?;
            Ok((report.nis, report.dof))
        };
        let (mut nis, mut dof) = at;
        let mut left_out = 0;
        while left_out < MAX_OUTLIERS && nis > misfit_bound(dof) {
            let mut best: Option<(f64, usize, usize, f64, usize)> = None;
            let visible = z.visible();
            for c in (0..2).filter(|&c| frame.cams[c] && visible[c] > MIN_LEDS) {
                for i in (0..LED_COUNT).filter(|&i| z.leds[c][i].is_some()) {
                    let mut without = z;
                    without.leds[c][i] = None;
                    let (n, d) = nis_of(&without)?;
                    if best.is_none_or(|b| nis - n > b.0) {
                        best = Some((nis - n, c, i, n, d));
                    }
                }
            }
            match best {
                Some((drop, c, i, n, d)) if drop > OUTLIER_CHI2 && n <= rest_bound(d) => {
                    z.leds[c][i] = None;
                    left_out += 1;
                    (nis, dof) = (n, d);
                }
                _ => break,
            }
        }
        Ok((z, left_out))
    }

    /// `prior_information` and `linearise_at_prior` of one frame.
    fn at_prior(
        &self,
        p: &Covariance,
        frame: &Frame,
        report: &mut UpdateReport,
    ) -> Result<(Info, Normal), FusionError> {
        let prior_info = Self::prior_information(p, &frame.modelled)?;
        let first = self.linearise_at_prior(&prior_info, frame, report)?;
        Ok((prior_info, first))
    }

    /// The prior information of the modelled measured states, the others
    /// decoupled (identity rows, so they take no part).
    fn prior_information(p: &Covariance, modelled: &[bool; DIM]) -> Result<Info, FusionError> {
        let masked = decoupled(
            p.fixed_view::<MEASURED, MEASURED>(0, 0).into_owned(),
            modelled,
        );
        Ok(masked.cholesky().ok_or(FusionError::Covariance)?.inverse())
    }

    /// The linearisation at the prior, which fills the report's innovation
    /// and NIS afresh.
    fn linearise_at_prior(
        &self,
        prior_info: &Info,
        frame: &Frame,
        report: &mut UpdateReport,
    ) -> Result<Normal, FusionError> {
        report.leds_used = [0; 2];
        report.dof = 0;
        report.innovation.fill(0.0);
        report.used = [false; MEASUREMENT_ROWS];
        let first = self.linearise(&self.state, frame, Some(report));
        let a = (prior_info + first.lambda)
            .cholesky()
            .ok_or(FusionError::Covariance)?;
        // Woodbury: rᵀS⁻¹r = rᵀR⁻¹r − gᵀ(P⁻¹ + HᵀR⁻¹H)⁻¹g.
        report.nis = first.rr - first.g.dot(&a.solve(&first.g));
        Ok(first)
    }

    /// HᵀR⁻¹H and HᵀR⁻¹r at `x` over the measured states, from the used
    /// measurements; frozen states' Jacobian columns are zero. The first
    /// linearisation also fills the report's innovation.
    fn linearise(&self, x: &State, frame: &Frame, mut report: Option<&mut UpdateReport>) -> Normal {
        let Frame {
            geometry,
            z,
            cams,
            kinematic,
            modelled,
        } = frame;
        let (cams, kinematic) = (*cams, *kinematic);
        let mut lambda = Info::zeros();
        let mut g = SVector::<f64, MEASURED>::zeros();
        let mut rr = 0.0;
        let w_r_e = x.w_h_e.rotation.to_rotation_matrix().into_inner();
        let w_p_e = x.w_h_e.translation.vector;
        let w_px = 1.0 / self.config.pixel_sigma_px.powi(2);

        // LEDs depend on (δp, δθ, δK1, δν, δf): accumulate a 9x9 block.
        let mut led_info = SMatrix::<f64, 9, 9>::zeros();
        let mut led_g = SVector::<f64, 9>::zeros();
        for c in (0..2).filter(|&c| cams[c]) {
            // δν turns the left camera in by +δν and the right by −δν, as
            // `StereoRig::camera` turns them by ν.
            let toe_in = [1.0, -1.0][c];
            let view = match (x.verge, x.focal) {
                (0.0, 0.0) => geometry.cameras[c],
                (v, f) => geometry.cameras[c].turned(toe_in * v).focused(1.0 + f),
            };
            for (i, uv) in z.leds[c].iter().enumerate() {
                let Some(uv) = uv else { continue };
                let Some((pred, mut jac)) =
                    project_led_jacobian(&view, &w_r_e, &w_p_e, x.k1, &geometry.e_g[i])
                else {
                    continue;
                };
                if !modelled[SCALE] {
                    jac.column_mut(6).fill(0.0);
                }
                if modelled[VERGE] {
                    jac.column_mut(7).scale_mut(toe_in);
                } else {
                    jac.column_mut(7).fill(0.0);
                }
                if modelled[FOCAL] {
                    // d/dδf at f (1 + δf) is (u − c) / (1 + δf).
                    jac.column_mut(8).unscale_mut(1.0 + x.focal);
                } else {
                    jac.column_mut(8).fill(0.0);
                }
                let r = uv - pred;
                led_info += jac.transpose() * jac * w_px;
                led_g += jac.transpose() * r * w_px;
                rr += r.norm_squared() * w_px;
                if let Some(rep) = report.as_deref_mut() {
                    let row = 4 * i + 2 * c;
                    rep.innovation.fixed_rows_mut::<2>(row).copy_from(&r);
                    rep.used[row] = true;
                    rep.used[row + 1] = true;
                    rep.leds_used[c] += 1;
                    rep.dof += 2;
                }
            }
        }
        let led_idx = [
            POS,
            POS + 1,
            POS + 2,
            ROT,
            ROT + 1,
            ROT + 2,
            SCALE,
            VERGE,
            FOCAL,
        ];
        for (a, &ia) in led_idx.iter().enumerate() {
            g[ia] += led_g[a];
            for (b, &ib) in led_idx.iter().enumerate() {
                lambda[(ia, ib)] += led_info[(a, b)];
            }
        }

        // The kinematic pose depends on the pose, the hand-eye transform and,
        // read as scaled, K1: the first 13 states.
        if let (true, Some(b_h_e)) = (kinematic, &z.b_h_e) {
            let reading = self.variant.reading(x.k1);
            let (r, mut h) = kinematic_residual(&x.b_h_w, &x.w_h_e, reading, b_h_e);
            if !modelled[HAND_EYE_POS] {
                h.columns_mut(6, 6).fill(0.0);
            }
            if !modelled[SCALE] {
                h.column_mut(12).fill(0.0);
            }
            let sigma = [
                self.config.kinematic_sigma_m,
                self.config.kinematic_sigma_rad,
            ];
            let mut rw = r;
            for k in 0..6 {
                let w = 1.0 / sigma[k / 3];
                h.row_mut(k).scale_mut(w);
                rw[k] *= w;
            }
            let mut block = lambda.fixed_view_mut::<13, 13>(POS, POS);
            block += h.transpose() * h;
            let mut rows = g.fixed_rows_mut::<13>(POS);
            rows += h.transpose() * rw;
            rr += rw.norm_squared();
            if let Some(rep) = report {
                rep.innovation
                    .fixed_rows_mut::<6>(KINEMATIC_ROW)
                    .copy_from(&r);
                rep.used[KINEMATIC_ROW..].fill(true);
                rep.dof += 6;
            }
        }
        Normal { lambda, g, rr }
    }
}

/// `chi_square_band(dof, coverage).1` for each dof a frame can have, made
/// once: an inverse χ² CDF costs microseconds, a whole update some twenty.
fn upper_bound(
    table: &'static OnceLock<[f64; MEASUREMENT_ROWS + 1]>,
    coverage: f64,
    dof: usize,
) -> f64 {
    table.get_or_init(|| std::array::from_fn(|d| chi_square_band(d, coverage).1))
        [dof.min(MEASUREMENT_ROWS)]
}

fn misfit_bound(dof: usize) -> f64 {
    static TABLE: OnceLock<[f64; MEASUREMENT_ROWS + 1]> = OnceLock::new();
    upper_bound(&TABLE, MISFIT_COVERAGE, dof)
}

fn rest_bound(dof: usize) -> f64 {
    static TABLE: OnceLock<[f64; MEASUREMENT_ROWS + 1]> = OnceLock::new();
    upper_bound(&TABLE, OUTLIER_REST_COVERAGE, dof)
}

/// The two-sided `coverage` band of a χ² variable with `dof` degrees of freedom.
pub fn chi_square_band(dof: usize, coverage: f64) -> (f64, f64) {
    use statrs::distribution::{ChiSquared, ContinuousCDF};
    let chi = ChiSquared::new(dof.max(1) as f64).expect("dof is positive");
    let tail = (1.0 - coverage) / 2.0;
    (chi.inverse_cdf(tail), chi.inverse_cdf(1.0 - tail))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A matrix of uniform draws in (−1, 1).
    fn random<const R: usize, const C: usize>(seed: u64) -> SMatrix<f64, R, C> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        SMatrix::from_fn(|_, _| rng.random_range(-1.0..1.0))
    }

    #[test]
    fn the_schmidt_update_is_the_optimal_one_with_every_state_active_and_keeps_the_considered() {
        let m: Covariance = random(1);
        let p = m * m.transpose() + Covariance::identity() * 0.1;
        // Information of some 30 measurement rows over the measured states.
        let h: SMatrix<f64, 30, MEASURED> = random(2);
        let lambda: Info = h.transpose() * h;
        let p_mm = p.fixed_view::<MEASURED, MEASURED>(0, 0).into_owned();
        let prior_info = p_mm.cholesky().unwrap().inverse();
        let a = (prior_info + lambda).cholesky().unwrap();
        let all = [true; DIM];
        let optimal = {
            let t = prior_info - prior_info * a.solve(&prior_info);
            let p_m = p.fixed_view::<DIM, MEASURED>(0, 0).into_owned();
            p - p_m * t * p_m.transpose()
        };
        let schmidt = schmidt_covariance(&p, &prior_info, &a, &lambda, &all);
        assert!((schmidt - optimal).abs().max() < 1e-9 * optimal.abs().max());

        // K1 and δν considered: their block is kept exactly, the pose's is
        // the optimal one's; freezing them out instead, as if known, leaves
        // the pose more certain than the measurements make it.
        let mut active = all;
        active[SCALE] = false;
        active[VERGE] = false;
        let considered = schmidt_covariance(&p, &prior_info, &a, &lambda, &active);
        for i in [SCALE, VERGE] {
            for k in [SCALE, VERGE] {
                assert_eq!(considered[(i, k)], p[(i, k)]);
            }
        }
        let excess = considered - optimal;
        let eigen = excess.symmetric_eigen().eigenvalues;
        assert!(eigen.min() > -1e-9, "{eigen}");
        let pose = |p: &Covariance| p.fixed_view::<6, 6>(0, 0).into_owned();
        assert!((pose(&considered) - pose(&optimal)).abs().max() < 1e-9);
        let frozen_info = decoupled(p_mm, &active).cholesky().unwrap().inverse();
        let frozen_lambda = decoupled(lambda, &active) - decoupled(Info::zeros(), &active);
        let frozen_a = (frozen_info + frozen_lambda).cholesky().unwrap();
        let frozen = schmidt_covariance(&p, &frozen_info, &frozen_a, &frozen_lambda, &active);
        let trace = |p: &Covariance| pose(p).trace();
        assert!(
            trace(&frozen) < 0.9 * trace(&considered),
            "{} {}",
            trace(&frozen),
            trace(&considered)
        );
        assert!(considered.cholesky().is_some());
    }

    #[test]
    fn chi_square_band_matches_tables() {
        // Exact 2.5% and 97.5% quantiles.
        for (dof, lo, hi) in [
            (6, 1.2373, 14.4494),
            (12, 4.4038, 23.3367),
            (30, 16.7908, 46.9792),
        ] {
            let (a, b) = chi_square_band(dof, 0.95);
            assert!(
                (a - lo).abs() < 1e-3 && (b - hi).abs() < 1e-3,
                "{dof}: {a} {b}"
            );
        }
    }
}
