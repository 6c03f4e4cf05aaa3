//! Autonomous initialisation (section IV-C): find the gripper by scanning the
//! head and flashing the LEDs, identify each LED by lighting it alone, then fit
//! pose and scale to eq. 5 with Levenberg-Marquardt and initialise the
//! hand-eye transform as ᴮH_W = ᴮH_E · (ᵂH_E)⁻¹.

use image::RgbImage;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::storage::Owned;
use nalgebra::{
    Dyn, Isometry3, Matrix3, OMatrix, OVector, Point2, Point3, Translation3, U7, Vector3,
};
use vservo_geometry::{from_rotation_vector, so3};
use vservo_model::{Gaze, LED_COUNT, StereoRig};
use vservo_schemas::messages::PoseScaleCovariance;

use crate::detect::{Candidate, Detector};
use crate::model::{project_led, triangulate};

/// Where the initialisation gets its images: the head turned to `gaze` with
/// the LEDs `lit`, one frame later.
pub trait StereoSource {
    fn capture(&mut self, gaze: Gaze, lit: [bool; LED_COUNT]) -> [&RgbImage; 2];
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum InitError {
    #[error("no gripper LEDs were found anywhere in the head's scan")]
    NotFound,
    #[error(
        "only {0} LEDs were identified in both images; at least 3 are needed for pose and scale"
    )]
    TooFewLeds(usize),
}

/// The outcome of the initialisation.
#[derive(Debug, Clone, PartialEq)]
pub struct Initialisation {
    pub gaze: Gaze,
    /// Each LED's measured image position, left and right (None: not seen).
    pub leds: [[Option<Point2<f64>>; LED_COUNT]; 2],
    pub w_h_e: Isometry3<f64>,
    pub k1: f64,
    /// RMS image residual of the fit (px).
    pub rms_px: f64,
    /// The covariance of (ᵂp_E, ᵂθ_E on the left, K1); see [`PoseFit`].
    pub covariance: Option<PoseScaleCovariance>,
    /// Frames the procedure took.
    pub frames: u32,
}

/// The least image error an LED centre is credited with (px): the
/// detector's centroid of an LED without pixel noise is not exact, and a
/// fit through 3 LEDs may fit them better than they are.
const CENTRE_FLOOR_PX: f64 = 0.1;

impl Initialisation {
    /// ᴮH_W = ᴮH_E · (ᵂH_E)⁻¹, with ᴮH_E the kinematic pose at the same instant.
    pub fn b_h_w(&self, b_h_e: &Isometry3<f64>) -> Isometry3<f64> {
        b_h_e * self.w_h_e.inverse()
    }
}

/// The difference `lit − dark`, clipped at 0: only what the LEDs added.
fn difference(lit: &RgbImage, dark: &RgbImage, out: &mut RgbImage) {
    if out.dimensions() != lit.dimensions() {
        *out = RgbImage::new(lit.width(), lit.height());
    }
    for ((o, a), b) in out.iter_mut().zip(lit.iter()).zip(dark.iter()) {
        *o = a.saturating_sub(*b);
    }
}

/// Runs the whole procedure on the calibrated `rig`, starting from `start`;
/// with `scan` false the head only looks where it starts.
pub fn initialise(
    source: &mut dyn StereoSource,
    rig: &StereoRig,
    e_g: &[Point3<f64>; LED_COUNT],
    start: Gaze,
    scan: bool,
) -> Result<Initialisation, InitError> {
    let mut detector = Detector::default();
    let (mut dark, mut diff) = (
        [RgbImage::new(1, 1), RgbImage::new(1, 1)],
        RgbImage::new(1, 1),
    );
    let mut found = Vec::new();
    let mut frames = 0;
    let cams = rig.cameras();

    // 1. Scan: at each gaze a dark and a lit frame; LED light is what differs.
    let mut gazes = vec![start];
    for tilt in [0.3, 0.5, 0.7, 0.1].into_iter().filter(|_| scan) {
        for pan in [0.0, 0.3, -0.3, 0.6, -0.6] {
            gazes.push(Gaze { pan, tilt });
        }
    }
    let mut found_at = None;
    for g in gazes {
        for (k, img) in source
            .capture(g, [false; LED_COUNT])
            .into_iter()
            .enumerate()
        {
            dark[k].clone_from(img);
        }
        let lit = source.capture(g, [true; LED_COUNT]);
        frames += 2;
        let mut seen = [0usize; 2];
        let mut mean = [Point2::origin(); 2];
        for k in 0..2 {
            difference(lit[k], &dark[k], &mut diff);
            found.clear();
            detector.detect(&diff, None, &mut found);
            seen[k] = found.len();
            if !found.is_empty() {
                let n = found.len() as f64;
                mean[k] = Point2::new(
                    found.iter().map(|c| c.x).sum::<f64>() / n,
                    found.iter().map(|c| c.y).sum::<f64>() / n,
                );
            }
        }
        if seen[0] > 0 || seen[1] > 0 {
            // Centre the head on what it found: on its stereo reconstruction
            // when both cameras saw it, whose direction from the head a verge
            // error (symmetric in the two cameras) hardly turns; else along
            // the one camera's ray, which it turns by the full error.
            let w_h_c = g.w_h_c();
            let stereo = (seen[0] > 0 && seen[1] > 0)
                .then(|| triangulate(&cams[0], &cams[1], &w_h_c, &mean[0], &mean[1]))
                .flatten()
                .filter(|p| (w_h_c.inverse() * p).z > 0.0);
            let look = stereo.unwrap_or_else(|| {
                let k = if seen[0] >= seen[1] { 0 } else { 1 };
                let w_h_cam = w_h_c * cams[k].c_h_cam;
                let dir = w_h_cam.rotation * cams[k].intrinsics.ray(mean[k].x, mean[k].y);
                Point3::from(dir * 0.6)
            });
            found_at = Some((Gaze::looking_at(&look), g, seen));
            break;
        }
    }
    let (centred, g, seen) = found_at.ok_or(InitError::NotFound)?;

    // 2. One LED at a time, against a dark frame, from the centred gaze;
    // again from the gaze that found them when both cameras saw 3 there and
    // the centred gaze shows fewer to both (something fixed in an image, a
    // smudge or a nearer object, may cover the centre: a campaign scene's
    // left camera, its middle covered, saw 4 LEDs where they were found
    // and 2 once centred on them).
    let mut identify = |gaze: Gaze| {
        for (k, img) in source
            .capture(gaze, [false; LED_COUNT])
            .into_iter()
            .enumerate()
        {
            dark[k].clone_from(img);
        }
        frames += 1;
        let mut leds = [[None; LED_COUNT]; 2];
        for i in 0..LED_COUNT {
            let lit = source.capture(gaze, std::array::from_fn(|j| j == i));
            frames += 1;
            for k in 0..2 {
                difference(lit[k], &dark[k], &mut diff);
                found.clear();
                detector.detect(&diff, None, &mut found);
                // The LED is the one blob that appeared; anything else is noise.
                leds[k][i] = found
                    .iter()
                    .max_by_key(|c| c.area_px)
                    .filter(|c: &&Candidate| c.area_px >= 3 && !c.at_edge)
                    .map(|c| Point2::new(c.x, c.y));
            }
        }
        leds
    };
    let mut gaze = centred;
    let mut leds = identify(gaze);
    if in_both(&leds) < 3 && seen.iter().all(|&n| n >= 3) && g != centred {
        let there = identify(g);
        if in_both(&there) > in_both(&leds) {
            (gaze, leds) = (g, there);
        }
    }
    // 3. Pose and scale by Levenberg-Marquardt on eq. 5.
    let fit = fit_pose_and_scale(rig, gaze, e_g, &leds)?;
    Ok(Initialisation {
        gaze,
        leds,
        w_h_e: fit.w_h_e,
        k1: fit.k1,
        rms_px: fit.rms_px,
        covariance: fit.covariance,
        frames,
    })
}

/// How many LEDs both images identified.
fn in_both(leds: &[[Option<Point2<f64>>; LED_COUNT]; 2]) -> usize {
    (0..LED_COUNT)
        .filter(|&i| leds[0][i].is_some() && leds[1][i].is_some())
        .count()
}

/// Pose and scale that best explain identified LEDs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseFit {
    pub w_h_e: Isometry3<f64>,
    pub k1: f64,
    /// RMS image residual of the fit (px).
    pub rms_px: f64,
    /// σ² (JᵀJ)⁻¹ at the optimum, σ from the residuals (at least
    /// `CENTRE_FLOOR_PX`); None where the LEDs do not fix the fit.
    pub covariance: Option<PoseScaleCovariance>,
}

/// Minimises eq. 5 over pose and scale with Levenberg-Marquardt, from the
/// paper's start (scale 1, orientation 0, translation at the mean LED) and
/// from the closed-form fit of the triangulated LEDs; the lower residual wins.
/// `leds` are the identified image positions, left then right.
pub fn fit_pose_and_scale(
    rig: &StereoRig,
    gaze: Gaze,
    e_g: &[Point3<f64>; LED_COUNT],
    leds: &[[Option<Point2<f64>>; LED_COUNT]; 2],
) -> Result<PoseFit, InitError> {
    let cams = rig.cameras();
    let both = in_both(leds);
    if both < 3 {
        return Err(InitError::TooFewLeds(both));
    }
    let w_h_c = gaze.w_h_c();
    let points: Vec<(usize, Point3<f64>)> = (0..LED_COUNT)
        .filter_map(|i| {
            Some((
                i,
                triangulate(
                    &cams[0],
                    &cams[1],
                    &w_h_c,
                    leds[0][i].as_ref()?,
                    leds[1][i].as_ref()?,
                )?,
            ))
        })
        .collect();
    let mean = Point3::from(
        points.iter().map(|(_, p)| p.coords).sum::<Vector3<f64>>() / points.len() as f64,
    );
    let starts = [
        (Isometry3::translation(mean.x, mean.y, mean.z), 1.0),
        similarity_fit(&points.iter().map(|&(i, p)| (e_g[i], p)).collect::<Vec<_>>()),
    ];
    let problem = |(pose, k1): (Isometry3<f64>, f64)| Eq5 {
        rig: *rig,
        w_h_c,
        e_g: *e_g,
        leds: *leds,
        x: params_of(&pose, k1),
    };
    let (fit, cost) = starts
        .into_iter()
        .map(|s| {
            let (p, _) = LevenbergMarquardt::new().minimize(problem(s));
            let r = p
                .residuals()
                .map(|r| r.norm_squared())
                .unwrap_or(f64::INFINITY);
            (p, r)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .expect("two starts");
    let n_res = fit.residuals().map(|r| r.len()).unwrap_or(1).max(1);
    let (w_h_e, k1) = pose_of(&fit.x);
    // `cost` is the residuals' sum of squares: σ² per image coordinate.
    let sigma2 = (cost / n_res.saturating_sub(7).max(1) as f64).max(CENTRE_FLOOR_PX.powi(2));
    Ok(PoseFit {
        w_h_e,
        k1,
        rms_px: (cost / n_res as f64 * 2.0).sqrt(),
        covariance: fit.covariance(sigma2),
    })
}

/// Similarity transform (Umeyama) taking model points to measured points:
/// measured ≈ pose · (k · model).
fn similarity_fit(pairs: &[(Point3<f64>, Point3<f64>)]) -> (Isometry3<f64>, f64) {
    let n = pairs.len() as f64;
    let mu_a = pairs.iter().map(|(a, _)| a.coords).sum::<Vector3<f64>>() / n;
    let mu_b = pairs.iter().map(|(_, b)| b.coords).sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var_a = 0.0;
    for (a, b) in pairs {
        cov += (b.coords - mu_b) * (a.coords - mu_a).transpose();
        var_a += (a.coords - mu_a).norm_squared();
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut s = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * v_t;
    let k = (svd.singular_values.component_mul(&s.diagonal())).sum() / var_a;
    let rot = nalgebra::UnitQuaternion::from_matrix(&r);
    let t = mu_b - rot * (mu_a * k);
    (Isometry3::from_parts(t.into(), rot), k)
}

/// Parameters: translation, rotation vector, K1.
fn params_of(pose: &Isometry3<f64>, k1: f64) -> OVector<f64, U7> {
    let (t, r) = (pose.translation.vector, pose.rotation.scaled_axis());
    OVector::<f64, U7>::from_column_slice(&[t.x, t.y, t.z, r.x, r.y, r.z, k1])
}

fn pose_of(x: &OVector<f64, U7>) -> (Isometry3<f64>, f64) {
    (
        from_rotation_vector(
            Vector3::new(x[0], x[1], x[2]),
            Vector3::new(x[3], x[4], x[5]),
        ),
        x[6],
    )
}

/// Eq. 5: the sum of squared image distances between eq. 15's predictions and
/// the identified LEDs of both cameras, as a least-squares problem.
#[derive(Clone)]
struct Eq5 {
    rig: StereoRig,
    w_h_c: Isometry3<f64>,
    e_g: [Point3<f64>; LED_COUNT],
    leds: [[Option<Point2<f64>>; LED_COUNT]; 2],
    x: OVector<f64, U7>,
}

impl Eq5 {
    fn residuals_at(&self, x: &OVector<f64, U7>) -> Option<OVector<f64, Dyn>> {
        let (w_h_e, k1) = pose_of(x);
        let c_h_w = self.w_h_c.inverse();
        let mut r = Vec::with_capacity(4 * LED_COUNT);
        for (k, cam) in self.rig.cameras().iter().enumerate() {
            for i in 0..LED_COUNT {
                if let Some(m) = self.leds[k][i] {
                    let p = project_led(cam, &c_h_w, &w_h_e, k1, &self.e_g[i])?;
                    r.push(p.x - m.x);
                    r.push(p.y - m.y);
                }
            }
        }
        Some(OVector::<f64, Dyn>::from_vec(r))
    }

    /// Central differences of the residuals at a step `d` of the parameters,
    /// `at(d)`: the initialisation runs once, off the hot path.
    fn jacobian_of(
        &self,
        at: impl Fn(&OVector<f64, U7>) -> Option<OVector<f64, Dyn>>,
    ) -> Option<OMatrix<f64, Dyn, U7>> {
        let m = self.residuals()?.len();
        let mut j = OMatrix::<f64, Dyn, U7>::zeros(m);
        for c in 0..7 {
            let h = if c < 3 { 1e-6 } else { 1e-7 };
            let mut d = OVector::<f64, U7>::zeros();
            d[c] = h;
            let column = (at(&d)? - at(&-d)?) / (2.0 * h);
            j.set_column(c, &column);
        }
        Some(j)
    }

    /// σ² (JᵀJ)⁻¹, J the residuals' Jacobian in the estimate's error
    /// state: the translation, a rotation vector on the left, K1.
    fn covariance(&self, sigma2: f64) -> Option<PoseScaleCovariance> {
        let (w_h_e, k1) = pose_of(&self.x);
        let j = self.jacobian_of(|d| {
            let moved = Isometry3::from_parts(
                Translation3::from(w_h_e.translation.vector + d.fixed_rows::<3>(0)),
                so3::exp(&d.fixed_rows::<3>(3).into_owned()) * w_h_e.rotation,
            );
            self.residuals_at(&params_of(&moved, k1 + d[6]))
        })?;
        (j.transpose() * j).try_inverse().map(|inv| inv * sigma2)
    }
}

impl LeastSquaresProblem<f64, Dyn, U7> for Eq5 {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U7>;
    type ParameterStorage = Owned<f64, U7>;

    fn set_params(&mut self, x: &OVector<f64, U7>) {
        self.x = *x;
    }

    fn params(&self) -> OVector<f64, U7> {
        self.x
    }

    fn residuals(&self) -> Option<OVector<f64, Dyn>> {
        self.residuals_at(&self.x)
    }

    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U7>> {
        self.jacobian_of(|d| self.residuals_at(&(self.x + d)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vservo_model::Gripper;

    /// Standard normal deviates from a fixed stream (Box-Muller on an LCG).
    struct Normals(u64);

    impl Normals {
        fn uniform(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((self.0 >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        }

        fn next(&mut self) -> f64 {
            let (u, v) = (self.uniform(), self.uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        }
    }

    /// The covariance a fit reports is the spread of its fits: over fresh
    /// pixel noise, the fits' errors from the truth have Mahalanobis
    /// distances under it that average χ²(7)'s mean, 7. A covariance too
    /// small (vision would restart filters that are right) or too large
    /// (it would carry on ones that are wrong) shifts that mean.
    #[test]
    fn a_fits_covariance_is_the_spread_of_its_fits() {
        let head = vservo_schemas::Preset::Table1.scenario().head;
        let rig = StereoRig::from_setup(&head);
        let e_g = Gripper::default().e_g();
        let truth =
            from_rotation_vector(Vector3::new(0.03, 0.25, 0.6), Vector3::new(0.3, -0.4, 0.1));
        let k1 = 0.93;
        let gaze = Gaze::looking_at(&Point3::from(truth.translation.vector));
        let c_h_w = gaze.w_h_c().inverse();
        let mut normals = Normals(7);
        for (sigma_px, leds_seen) in [(0.5, LED_COUNT), (2.0, 4)] {
            let trials = 300;
            let mut mean_d2 = 0.0;
            for _ in 0..trials {
                let leds = rig.cameras().map(|cam| {
                    std::array::from_fn(|i| {
                        let p = project_led(&cam, &c_h_w, &truth, k1, &e_g[i]).unwrap();
                        (i < leds_seen).then(|| {
                            Point2::new(
                                p.x + sigma_px * normals.next(),
                                p.y + sigma_px * normals.next(),
                            )
                        })
                    })
                });
                let fit = fit_pose_and_scale(&rig, gaze, &e_g, &leds).unwrap();
                let dp = fit.w_h_e.translation.vector - truth.translation.vector;
                let dtheta = so3::log(&(fit.w_h_e.rotation * truth.rotation.inverse()));
                let d = OVector::<f64, U7>::from_iterator(
                    dp.iter().chain(dtheta.iter()).copied().chain([fit.k1 - k1]),
                );
                let inv = fit.covariance.unwrap().try_inverse().unwrap();
                mean_d2 += (d.transpose() * inv * d)[0] / trials as f64;
            }
            // σ comes from the residuals' ν degrees of freedom, so d² is
            // 7 F(7, ν), of mean 7ν / (ν − 2); its mean over 300 fits has
            // σ 0.32 (ν 17) and 0.46 (ν 9).
            let nu = (4 * leds_seen - 7) as f64;
            let expected = 7.0 * nu / (nu - 2.0);
            assert!(
                (mean_d2 - expected).abs() < 1.5,
                "σ {sigma_px} px, {leds_seen} LEDs: mean d² {mean_d2:.2}, 7 F(7, {nu}) has {expected:.2}"
            );
        }
    }
}
