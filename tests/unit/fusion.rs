//! Pose estimation on simulated measurement streams: the measurement models'
//! Jacobians, the scale and the eq. 14 bias, hand-eye convergence, gating
//! through occlusions, consistency, and bad input.

use nalgebra::{Isometry3, Point2, SMatrix, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use vservo_fusion::model::{
    Reading, kinematic_residual, pose_from_kinematics, predicted_kinematic_pose,
};
use vservo_fusion::state::{DIM, FOCAL, HAND_EYE_POS, SCALE, VERGE};
use vservo_fusion::{
    Eol, Filter, FilterConfig, FusionError, Gating, Measurements, Start, State, StereoGeometry,
    Tangent, Variant, chi_square_band, start_config,
};
use vservo_geometry::{Screw, from_rotation_vector};
use vservo_schemas::messages::{Controller, Estimate, Pose, Twist};
use vservo_schemas::{CameraSide, Scenario};
use vservo_sim::{FRAME_DT_S, LED_COUNT, World};
use vservo_supervisor::Checks;
use vservo_synthetic as synthetic;
use vservo_vision::{CameraView, project_led, project_led_jacobian, triangulate};

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// A world that moves and the synthetic sensors over it.
struct Stream {
    world: World,
    rng: ChaCha8Rng,
    sigma_px: f64,
}

impl Stream {
    fn new(scenario: &Scenario, seed: u64, sigma_px: f64) -> Self {
        Self {
            world: World::new(scenario, seed).expect("scenario builds"),
            rng: ChaCha8Rng::seed_from_u64(seed),
            sigma_px,
        }
    }

    fn geometry(&self) -> StereoGeometry {
        synthetic::geometry(&self.world)
    }

    /// This frame's measurements; `blind[c]` hides camera c entirely.
    fn measure(&mut self, blind: [bool; 2]) -> Measurements {
        synthetic::measure(&mut self.world, &mut self.rng, self.sigma_px, blind)
    }

    fn move_arm(&mut self) {
        self.world.step(&synthetic::wander(self.world.t));
    }

    fn initial_state(&mut self) -> State {
        let z = self.measure([false; 2]);
        synthetic::initial_state(&self.world, &z).expect("the gripper is in view")
    }

    /// A `variant` filter from this stream's fit at the configured σs, tied
    /// to it as the fusion service ties one.
    fn tied_filter(&mut self, variant: Variant) -> Filter {
        self.tied_filter_with(variant, FilterConfig::default())
    }

    fn tied_filter_with(&mut self, variant: Variant, config: FilterConfig) -> Filter {
        let initial = self.initial_state();
        let mut filter = Filter::new(variant, config, initial).unwrap();
        filter.tie_camera_at_first_stereo();
        filter
    }
}

fn position_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

fn rotation_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

#[test]
fn led_jacobian_matches_finite_differences() {
    let world = World::new(&crate::calibrated_table1(), 3).unwrap();
    let w_h_c = world.gaze.w_h_c();
    let e_g = world.gripper.e_g();
    let eps = 1e-7;
    let mut worst = 0.0f64;
    for cam in world.calibrated_rig.cameras() {
        let view = CameraView::new(&cam, &w_h_c);
        let c_h_w = w_h_c.inverse();
        for (k1, i) in [(0.7, 0), (1.0, 2), (1.4, 5)] {
            let w_h_e = world.w_h_e();
            let (w_r_e, w_p_e) = (
                w_h_e.rotation.to_rotation_matrix().into_inner(),
                w_h_e.translation.vector,
            );
            let (uv, jac) = project_led_jacobian(&view, &w_r_e, &w_p_e, k1, &e_g[i]).unwrap();
            let direct = project_led(&cam, &c_h_w, &w_h_e, k1, &e_g[i]).unwrap();
            assert!((uv - direct).norm() < 1e-9);
            for j in 0..9 {
                let mut d = [0.0; 9];
                d[j] = eps;
                let moved = Isometry3::from_parts(
                    (w_p_e + Vector3::new(d[0], d[1], d[2])).into(),
                    vservo_geometry::so3::exp(&Vector3::new(d[3], d[4], d[5])) * w_h_e.rotation,
                );
                // The turned camera, as the rig would build it.
                let mut turned = vservo_sim::Camera {
                    c_h_cam: cam.c_h_cam * Isometry3::rotation(Vector3::y() * d[7]),
                    ..cam
                };
                turned.intrinsics.fx *= 1.0 + d[8];
                turned.intrinsics.fy *= 1.0 + d[8];
                let fd =
                    (project_led(&turned, &c_h_w, &moved, k1 + d[6], &e_g[i]).unwrap() - uv) / eps;
                let err = (fd - jac.column(j)).norm() / (1.0 + jac.column(j).norm());
                worst = worst.max(err);
            }
        }
    }
    assert!(worst < 1e-4, "worst relative Jacobian error {worst:e}");
}

#[test]
fn a_turned_view_is_the_view_of_the_rig_with_more_verge() {
    let world = World::new(&crate::calibrated_table1(), 3).unwrap();
    let w_h_c = world.gaze.w_h_c();
    let mut rig = world.calibrated_rig;
    let views = rig.cameras().map(|c| CameraView::new(&c, &w_h_c));
    rig.verge += 0.08;
    for (k, cam) in rig.cameras().iter().enumerate() {
        let want = CameraView::new(cam, &w_h_c);
        let got = views[k].turned([0.08, -0.08][k]);
        assert!((want.cam_r_w - got.cam_r_w).norm() < 1e-12, "camera {k}");
        assert!((want.cam_t_w - got.cam_t_w).norm() < 1e-12, "camera {k}");
    }
}

#[test]
fn kinematic_jacobian_matches_finite_differences() {
    let b_h_w = from_rotation_vector(Vector3::new(0.2, -0.9, 0.1), Vector3::new(1.2, 0.1, -0.4));
    let w_h_e = from_rotation_vector(Vector3::new(0.1, 0.3, 0.6), Vector3::new(0.3, -0.2, 1.0));
    // A measurement a little off the prediction, so J_r⁻¹ matters.
    let b_h_e = b_h_w
        * w_h_e
        * from_rotation_vector(
            Vector3::new(0.003, 0.0, -0.002),
            Vector3::new(0.02, -0.03, 0.01),
        );
    let k1 = 1.3;
    let eps = 1e-7;
    for scaled in [false, true] {
        let reading = |k: f64| match scaled {
            true => Reading::Scaled(k),
            false => Reading::Metric,
        };
        let (r0, h) = kinematic_residual(&b_h_w, &w_h_e, reading(k1), &b_h_e);
        let mut worst = 0.0f64;
        for j in 0..13 {
            let mut d = [0.0; 13];
            d[j] = eps;
            let v = |k: usize| Vector3::new(d[k], d[k + 1], d[k + 2]);
            let moved = |h: &Isometry3<f64>, dp: Vector3<f64>, dr: Vector3<f64>| {
                Isometry3::from_parts(
                    (h.translation.vector + dp).into(),
                    vservo_geometry::so3::exp(&dr) * h.rotation,
                )
            };
            let (r1, _) = kinematic_residual(
                &moved(&b_h_w, v(6), v(9)),
                &moved(&w_h_e, v(0), v(3)),
                reading(k1 + d[12]),
                &b_h_e,
            );
            let fd = -(r1 - r0) / eps;
            worst = worst.max((fd - h.column(j)).norm());
        }
        assert!(
            worst < 1e-5,
            "scaled {scaled}: worst Jacobian error {worst:e}"
        );
    }
}

/// Runs a filter over `frames` frames of a stream, predicting between them.
fn run(filter: &mut Filter, stream: &mut Stream, frames: usize, moving: bool) -> Vec<Gating> {
    (0..frames)
        .map(|_| {
            if moving {
                stream.move_arm();
            }
            filter.predict(FRAME_DT_S).unwrap();
            let z = stream.measure([false; 2]);
            filter.update(&stream.geometry(), &z).unwrap().gating
        })
        .collect()
}

/// Eq. 17 as the calibrated cameras and an estimate see it: the distance from
/// the estimated fingertip midpoint to the triangulated marker A (mm). Like
/// the paper, the estimate is averaged over the last frames (here 25).
fn measured_e_t_mm(filter: &mut Filter, stream: &mut Stream) -> f64 {
    let e_g = stream.world.gripper.e_g();
    let mut mid = Vector3::zeros();
    for _ in 0..25 {
        run(filter, stream, 1, false);
        let x = filter.state();
        mid += nalgebra::center(&x.w_g(&e_g[2]), &x.w_g(&e_g[4])).coords / 25.0;
    }
    let w = &stream.world;
    let cams = w.calibrated_rig.cameras();
    let [l, r] = [CameraSide::Left, CameraSide::Right].map(|s| w.led_truth(s).marker_a.unwrap());
    let a = triangulate(
        &cams[0],
        &cams[1],
        &w.gaze.w_h_c(),
        &Point2::from(l),
        &Point2::from(r),
    )
    .unwrap();
    (mid - a.coords).norm() * 1e3
}

/// One task's end state: K1 and the measured e_T of the hybrid filter and ECL.
fn aligned_bias(scale: f64, sigma_px: f64) -> (f64, [f64; 2]) {
    // The gripper truly aligned with the object: any e_T seen is bias.
    let mut scenario = crate::calibrated_table1();
    scenario.initial_error = Default::default();
    scenario.camera_error.baseline_scale = scale;
    let mut out = [0.0; 2];
    let mut k1 = 0.0;
    for (k, variant) in [Variant::Hybrid, Variant::Ecl].into_iter().enumerate() {
        let mut stream = Stream::new(&scenario, 11, sigma_px);
        // Both start from the initialisation; ECL drops its scale.
        let initial = stream.initial_state();
        let mut filter = Filter::new(variant, FilterConfig::default(), initial).unwrap();
        let gating = run(&mut filter, &mut stream, 75, false);
        assert!(gating.iter().all(|g| *g == Gating::Stereo));
        out[k] = measured_e_t_mm(&mut filter, &mut stream);
        if variant == Variant::Hybrid {
            k1 = filter.state().k1;
        }
    }
    eprintln!(
        "baseline x{scale}, {sigma_px} px noise: K1 {k1:.4}, measured e_T hybrid {:.3} mm, ECL {:.3} mm",
        out[0], out[1]
    );
    (k1, out)
}

#[test]
fn scale_follows_the_baseline_and_removes_the_eq14_bias() {
    // Noise-free, the hybrid filter's e_T is its bias; with noise, its spread.
    for (sigma_px, hybrid_limit_mm) in [(0.0, 0.01), (0.3, 0.5)] {
        let mut k1s = Vec::new();
        for scale in [0.7, 1.0, 1.5] {
            let (k1, [hybrid, ecl]) = aligned_bias(scale, sigma_px);
            assert!(
                (k1 - scale).abs() < 0.005 * scale,
                "K1 {k1} for baseline x{scale}"
            );
            assert!(
                hybrid < hybrid_limit_mm,
                "hybrid sees {hybrid} mm at x{scale}"
            );
            if scale == 1.0 {
                assert!(ecl < hybrid_limit_mm, "ECL with a true rig: {ecl} mm");
            } else {
                assert!(ecl > 10.0, "ECL bias only {ecl} mm at x{scale}");
            }
            k1s.push(k1);
        }
        assert!(
            k1s[0] < k1s[1] && k1s[1] < k1s[2],
            "K1 orders with the scale: {k1s:?}"
        );
    }
}

#[test]
fn hand_eye_converges_while_both_cameras_see_the_gripper() {
    // Exact kinematics, so the true hand-eye transform is well defined; the
    // filter starts from the scenario's prior, with the pose from kinematics.
    let mut scenario = crate::calibrated_table1();
    scenario.kinematic_error = Default::default();
    let mut stream = Stream::new(&scenario, 5, 0.3);
    let prior = stream.world.b_h_w_prior;
    let truth = stream.world.b_h_w;
    let b_h_e = stream.measure([false; 2]).b_h_e.unwrap();
    let start = State {
        w_h_e: pose_from_kinematics(&prior, &b_h_e, Reading::Metric),
        velocity: Screw::ZERO,
        b_h_w: prior,
        k1: 1.0,
        verge: 0.0,
        focal: 0.0,
    };
    let config = FilterConfig {
        initial_sigma: [0.05, 0.05, 0.05, 0.1, 0.05, 0.05, 0.05],
        ..FilterConfig::default()
    };
    let mut filter = Filter::new(Variant::Hybrid, config, start).unwrap();
    let err = |f: &Filter| {
        (
            position_error(&f.state().b_h_w, &truth) * 1e3,
            rotation_error(&f.state().b_h_w, &truth),
        )
    };
    let (t0, r0) = err(&filter);
    let mut trace = Vec::new();
    for _ in 0..10 {
        let gating = run(&mut filter, &mut stream, 25, true);
        assert!(gating.iter().all(|g| *g == Gating::Stereo));
        trace.push(err(&filter));
    }
    let (t1, r1) = *trace.last().unwrap();
    eprintln!("hand-eye error: start {t0:.2} mm {r0:.4} rad; each second: {trace:.2?}");
    assert!(t0 > 10.0 && r0 > 0.02, "the prior starts off");
    assert!(
        t1 < 1.0 && r1 < 0.002,
        "hand-eye ends {t1} mm, {r1} rad from the truth"
    );
    assert!(trace[1].0 < 0.2 * t0, "converging within two seconds");
}

/// Runs `frames` moving frames with cameras `blind`, checking after each
/// update that the states the gating froze kept their value and their own
/// covariance block exactly. Returns the state before, the worst position
/// error and how far the arm moved (mm).
fn phase(
    filter: &mut Filter,
    stream: &mut Stream,
    blind: [bool; 2],
    frames: usize,
) -> (State, f64, f64) {
    // The plain hybrid filter never moves δν or δf.
    let (expected, frozen): (Gating, &[usize]) = match blind {
        [false, false] => (Gating::Stereo, &[VERGE, FOCAL]),
        [true, true] => (Gating::Kinematic, &[6, 7, 8, 9, 10, 11, 12, VERGE, FOCAL]),
        _ => (Gating::Monocular, &[SCALE, VERGE, FOCAL]),
    };
    let before = *filter.state();
    let mut worst_mm = 0.0f64;
    let start = stream.world.w_h_e();
    for _ in 0..frames {
        stream.move_arm();
        filter.predict(FRAME_DT_S).unwrap();
        let predicted = filter.clone();
        let z = stream.measure(blind);
        let report = filter.update(&stream.geometry(), &z).unwrap();
        assert_eq!(report.gating, expected);
        let active: Vec<usize> = (0..DIM).filter(|&i| !report.active[i]).collect();
        assert_eq!(active, frozen);
        for &i in frozen {
            for &k in frozen {
                assert_eq!(filter.covariance()[(i, k)], predicted.covariance()[(i, k)]);
            }
        }
        let (x, p) = (filter.state(), predicted.state());
        assert_eq!((x.verge, x.focal), (0.0, 0.0));
        if frozen.contains(&SCALE) {
            assert_eq!(x.k1, p.k1, "K1 is frozen");
        }
        if frozen.contains(&HAND_EYE_POS) {
            assert_eq!(x.b_h_w, p.b_h_w, "the hand-eye transform is frozen");
        }
        worst_mm = worst_mm.max(position_error(&x.w_h_e, &stream.world.w_h_e()) * 1e3);
    }
    let moved_mm = position_error(&start, &stream.world.w_h_e()) * 1e3;
    (before, worst_mm, moved_mm)
}

#[test]
fn gating_freezes_what_occlusions_make_unobservable() {
    let mut stream = Stream::new(&crate::calibrated_table1(), 7, 0.3);
    let initial = stream.initial_state();
    let mut filter = Filter::new(Variant::Hybrid, FilterConfig::default(), initial).unwrap();
    run(&mut filter, &mut stream, 50, true);

    // Left camera blind: pose and hand-eye update, the scale holds.
    let (before, worst, moved) = phase(&mut filter, &mut stream, [true, false], 50);
    eprintln!("monocular: arm moved {moved:.1} mm, worst pose error {worst:.2} mm");
    assert_ne!(
        filter.state().b_h_w,
        before.b_h_w,
        "the hand-eye transform still updates"
    );
    assert!(worst < 3.0, "pose error {worst} mm with one camera");

    // Both blind: the pose follows the kinematics through the frozen hand-eye.
    let (_, worst, moved) = phase(&mut filter, &mut stream, [true, true], 50);
    eprintln!("kinematic only: arm moved {moved:.1} mm, worst pose error {worst:.2} mm");
    assert!(moved > 20.0, "the arm moved {moved} mm");
    let x = *filter.state();
    let through = pose_from_kinematics(
        &x.b_h_w,
        &stream.measure([true, true]).b_h_e.unwrap(),
        Reading::Metric,
    );
    assert!(
        position_error(&x.w_h_e, &through) < 1e-3,
        "the pose follows the kinematic pose"
    );
    // What remains is the nominal kinematics' error changing along the way.
    assert!(worst < 5.0, "pose error {worst} mm during the occlusion");

    // In view again: everything updates.
    let (before, worst, _) = phase(&mut filter, &mut stream, [false, false], 25);
    assert_ne!(filter.state().k1, before.k1);
    assert!(worst < 3.0);
}

/// A draw from N(0, L Lᵀ).
fn sample(l: &SMatrix<f64, DIM, DIM>, rng: &mut ChaCha8Rng) -> Tangent {
    l * Tangent::from_fn(|_, _| gauss(rng))
}

#[test]
fn nis_and_nees_are_consistent_over_long_runs() {
    // Truth drawn from the filter's own motion model, measurements with known
    // noise: the filter should be neither over- nor under-confident. The
    // verge-estimating variant has every state, δν included.
    let config = FilterConfig {
        acceleration_sigma: 0.01,
        angular_acceleration_sigma: 0.03,
        ..FilterConfig::default()
    };
    let q = vservo_fusion::process_noise(&config, FRAME_DT_S, Variant::HybridVerge)
        .cholesky()
        .unwrap()
        .l();
    let p0 = vservo_fusion::initial_covariance(&config)
        .cholesky()
        .unwrap()
        .l();
    let (runs, frames) = (20, 100);
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let (mut nis, mut nees, mut inside, mut dof) = (Vec::new(), Vec::new(), 0, 0);
    for run in 0..runs {
        let stream = Stream::new(&crate::calibrated_table1(), run, 0.0);
        let geometry = stream.geometry();
        let (rig, e_g) = (stream.world.calibrated_rig, stream.world.gripper.e_g());
        let c_h_w = stream.world.gaze.w_h_c().inverse();
        let mut truth = State {
            w_h_e: stream.world.w_h_e(),
            velocity: Screw::ZERO,
            b_h_w: stream.world.b_h_w,
            k1: 1.05,
            verge: 0.0,
            focal: 0.0,
        };
        let start = truth.plus(&sample(&p0, &mut rng));
        let mut filter = Filter::new(Variant::HybridVerge, config, start).unwrap();
        for _ in 0..frames {
            truth = truth.predicted(FRAME_DT_S).plus(&sample(&q, &mut rng));
            let cams = rig.corrected_by((truth.verge, truth.focal)).cameras();
            let mut z = Measurements::default();
            for c in 0..2 {
                for i in 0..LED_COUNT {
                    let uv =
                        project_led(&cams[c], &c_h_w, &truth.w_h_e, truth.k1, &e_g[i]).unwrap();
                    let n =
                        Vector3::new(gauss(&mut rng), gauss(&mut rng), 0.0) * config.pixel_sigma_px;
                    z.leds[c][i] = Some(Point2::new(uv.x + n.x, uv.y + n.y));
                }
            }
            let kin = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng));
            let rot = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng));
            let b_h_e = predicted_kinematic_pose(
                &truth.b_h_w,
                &truth.w_h_e,
                Variant::HybridVerge.reading(truth.k1),
            );
            z.b_h_e = Some(Isometry3::from_parts(
                (b_h_e.translation.vector + kin * config.kinematic_sigma_m).into(),
                vservo_geometry::so3::exp(&(rot * config.kinematic_sigma_rad)) * b_h_e.rotation,
            ));
            filter.predict(FRAME_DT_S).unwrap();
            let report = filter.update(&geometry, &z).unwrap();
            let (lo, hi) = chi_square_band(report.dof, 0.95);
            inside += usize::from((lo..=hi).contains(&report.nis));
            dof = report.dof;
            nis.push(report.nis);
            let e = truth.minus(filter.state());
            let p_inv = filter.covariance().cholesky().unwrap().inverse();
            nees.push(e.dot(&(p_inv * e)));
        }
    }
    let n = nis.len() as f64;
    let mean_nis = nis.iter().sum::<f64>() / n;
    let mean_nees = nees.iter().sum::<f64>() / n;
    // The mean of n independent χ²(k) lies in χ²(nk)/n's band.
    let (lo, hi) = chi_square_band(dof * nis.len(), 0.95);
    let (nlo, nhi) = chi_square_band(DIM * nees.len(), 0.95);
    let frac = inside as f64 / n;
    eprintln!(
        "{} updates: mean NIS {mean_nis:.3} (dof {dof}, band {:.3}..{:.3}), {:.1}% inside the per-update 95% band; mean NEES {mean_nees:.3} (band {:.3}..{:.3})",
        nis.len(),
        lo / n,
        hi / n,
        frac * 100.0,
        nlo / n,
        nhi / n
    );
    assert_eq!(dof, 30);
    assert!((lo / n..=hi / n).contains(&mean_nis), "mean NIS {mean_nis}");
    assert!(
        (0.93..=0.97).contains(&frac),
        "{frac} of updates inside the band"
    );
    // NEES samples are correlated from frame to frame, so allow a wider band.
    assert!(
        (0.9 * DIM as f64..=1.1 * DIM as f64).contains(&mean_nees),
        "mean NEES {mean_nees} (band {}..{})",
        nlo / n,
        nhi / n
    );
}

#[test]
fn non_finite_inputs_are_rejected_and_change_nothing() {
    let mut stream = Stream::new(&crate::calibrated_table1(), 2, 0.3);
    let initial = stream.initial_state();
    let mut filter = Filter::new(Variant::Hybrid, FilterConfig::default(), initial).unwrap();
    run(&mut filter, &mut stream, 5, false);
    let geometry = stream.geometry();
    let good = stream.measure([false; 2]);
    let before = filter.clone();

    let mut bad = good;
    bad.leds[1][3] = Some(Point2::new(f64::NAN, 100.0));
    let err = filter.update(&geometry, &bad).unwrap_err();
    assert_eq!(
        err,
        FusionError::NonFinite {
            what: "right LED",
            index: 4
        }
    );
    assert!(err.to_string().contains("right LED 4"), "{err}");
    let mut bad = good;
    let mut pose = good.b_h_e.unwrap();
    pose.translation.vector.x = f64::INFINITY;
    bad.b_h_e = Some(pose);
    assert!(matches!(
        filter.update(&geometry, &bad),
        Err(FusionError::NonFinite {
            what: "kinematic pose",
            ..
        })
    ));
    let mut bad_geometry = geometry;
    bad_geometry.e_g[0].x = f64::NAN;
    assert!(filter.update(&bad_geometry, &good).is_err());
    for dt in [f64::NAN, -0.04, f64::INFINITY] {
        assert_eq!(
            filter.predict(dt).unwrap_err().to_string(),
            FusionError::BadTimeStep(dt).to_string()
        );
    }
    assert_eq!(filter, before, "no bad input entered the state");
    assert_eq!(
        filter.update(&geometry, &good).unwrap().gating,
        Gating::Stereo
    );

    let config = FilterConfig {
        pixel_sigma_px: f64::NAN,
        ..FilterConfig::default()
    };
    let err = Filter::new(Variant::Hybrid, config, initial).unwrap_err();
    assert!(err.to_string().contains("pixel_sigma_px"), "{err}");
}

#[test]
fn ecl_ignores_kinematics_and_eol_ignores_vision() {
    let mut stream = Stream::new(&crate::calibrated_table1(), 9, 0.3);
    let initial = stream.initial_state();
    let mut ecl = Filter::new(Variant::Ecl, FilterConfig::default(), initial).unwrap();
    run(&mut ecl, &mut stream, 10, true);
    ecl.predict(FRAME_DT_S).unwrap();
    let report = ecl
        .update(&stream.geometry(), &stream.measure([true, true]))
        .unwrap();
    assert_eq!(
        report.gating,
        Gating::None,
        "ECL has nothing without the cameras"
    );
    assert!(!report.kinematic_used && report.dof == 0);
    let report = ecl
        .update(&stream.geometry(), &stream.measure([false; 2]))
        .unwrap();
    assert_eq!((report.dof, ecl.state().k1), (24, 1.0));

    // EOL keeps the initialisation's hand-eye transform; the nominal model's
    // joint errors then show up as the arm moves away from where it was found.
    let mut stream = Stream::new(&crate::calibrated_table1(), 9, 0.0);
    let eol = Eol {
        b_h_w: stream.initial_state().b_h_w,
    };
    let start = stream.world.w_h_e();
    let at = |s: &mut Stream| {
        let z = s.measure([false; 2]);
        position_error(&eol.w_h_e(&z.b_h_e.unwrap()), &s.world.w_h_e()) * 1e3
    };
    let e0 = at(&mut stream);
    for _ in 0..100 {
        stream.move_arm();
    }
    let (e1, moved) = (
        at(&mut stream),
        position_error(&start, &stream.world.w_h_e()) * 1e3,
    );
    eprintln!("EOL error {e0:.3} mm at the start, {e1:.2} mm after moving {moved:.0} mm");
    assert!(e0 < 0.5 && e1 > 1.0 && e1 > 5.0 * e0);
}

#[test]
fn hybrid_verge_finds_the_verge_error_and_holds_it_when_one_camera_is_blind() {
    let mut scenario = crate::calibrated_table1();
    scenario.camera_error.verge_offset_rad = 0.1;
    let mut k1 = Vec::new();
    for variant in [Variant::Hybrid, Variant::HybridVerge] {
        let mut stream = Stream::new(&scenario, 5, 0.3);
        let mut filter = stream.tied_filter(variant);
        let gating = run(&mut filter, &mut stream, 250, true);
        assert!(gating.iter().all(|g| *g == Gating::Stereo));
        let x = *filter.state();
        eprintln!("{variant:?}: δν {:.4} rad, K1 {:.4}", x.verge, x.k1);
        k1.push(x.k1);
        if variant == Variant::Hybrid {
            assert_eq!(x.verge, 0.0);
            continue;
        }
        // The calibrated verge is 0.1 rad too large: δν undoes it.
        assert!((x.verge + 0.1).abs() < 0.01, "δν {}", x.verge);
        // One camera cannot pin δν: it holds, as K1 does.
        for _ in 0..25 {
            stream.move_arm();
            filter.predict(FRAME_DT_S).unwrap();
            let z = stream.measure([true, false]);
            let before = filter.state().verge;
            let report = filter.update(&stream.geometry(), &z).unwrap();
            assert!(!report.active[VERGE]);
            assert_eq!(filter.state().verge, before);
        }
    }
    // With the verge corrected K1 has nothing left to absorb; without, it
    // takes the verge error as a scale (eq. 9).
    assert!((k1[1] - 1.0).abs() < 0.03, "hybrid-verge K1 {}", k1[1]);
    assert!((k1[0] - 1.0).abs() > 0.15, "hybrid K1 {}", k1[0]);
}

#[test]
fn hybrid_verge_finds_the_verge_error_within_a_second_of_stereo_even_after_one_camera_was_blind() {
    // The start is fitted with δν = 0 and one camera cannot tell δν: until
    // the first stereo frame ties the pose, K1 and the hand-eye transform to
    // δν, they are held as if δν were known to be 0, and δν then creeps (it
    // did: 2 s of stereo went a third of the way). After a monocular spell
    // K1 and the hand-eye are still held too firmly (K1 takes no part
    // there), so that case gets a looser bound and no claim of consistency.
    let mut scenario = crate::calibrated_table1();
    scenario.camera_error.baseline_scale = 0.9;
    scenario.camera_error.verge_offset_rad = 0.05;
    for (blind_frames, within) in [(0, 0.002), (75, 0.008)] {
        let mut stream = Stream::new(&scenario, 3, 0.3);
        let mut filter = stream.tied_filter(Variant::HybridVerge);
        for _ in 0..blind_frames {
            stream.move_arm();
            filter.predict(FRAME_DT_S).unwrap();
            let z = stream.measure([true, false]);
            let report = filter.update(&stream.geometry(), &z).unwrap();
            assert_eq!(report.gating, Gating::Monocular);
        }
        assert_eq!(filter.state().verge, 0.0, "one camera never moves δν");
        let gating = run(&mut filter, &mut stream, 25, true);
        assert!(gating.iter().all(|g| *g == Gating::Stereo));
        let x = filter.state();
        let sigma = filter.covariance()[(VERGE, VERGE)].sqrt();
        eprintln!(
            "{blind_frames} frames blind, then 1 s stereo: δν {:.4} ± {sigma:.4} rad, K1 {:.4}, δf {:.4}",
            x.verge, x.k1, x.focal
        );
        let error = (x.verge + 0.05).abs();
        assert!(
            error < within,
            "δν {} after {blind_frames} frames blind",
            x.verge
        );
        if blind_frames == 0 {
            assert!(error < 3.0 * sigma, "δν {} ± {sigma}", x.verge);
            // δf, free beside K1, trades a little with it in the first second.
            let sigma_f = filter.covariance()[(FOCAL, FOCAL)].sqrt();
            assert!(x.focal.abs() < 3.0 * sigma_f, "δf {} ± {sigma_f}", x.focal);
            assert!((x.k1 - 0.9).abs() < 0.015, "K1 {}", x.k1);
        }
    }
}

#[test]
fn hybrid_verge_tells_a_baseline_error_from_a_verge_error_on_a_moving_arm() {
    // Read as scaled, eq. 16 lets a constant hand-eye transform explain the
    // arm's metric motion in a reconstruction 1.4 times too large, so δν is
    // left with the verge error alone.
    let mut scenario = crate::calibrated_table1();
    scenario.camera_error.baseline_scale = 1.4;
    scenario.camera_error.verge_offset_rad = 0.05;
    let mut stream = Stream::new(&scenario, 7, 0.3);
    let mut filter = stream.tied_filter(Variant::HybridVerge);
    let gating = run(&mut filter, &mut stream, 250, true);
    assert!(gating.iter().all(|g| *g == Gating::Stereo));
    let x = filter.state();
    eprintln!(
        "baseline x1.4, verge +0.05: δν {:.4} rad, K1 {:.4}",
        x.verge, x.k1
    );
    assert!((x.verge + 0.05).abs() < 0.005, "δν {}", x.verge);
    assert!((x.k1 - 1.4).abs() < 0.03, "K1 {}", x.k1);
}

#[test]
fn hybrid_verge_finds_a_focal_length_error_that_k1_cannot_absorb() {
    // A focal error stretches depth alone (eq. 8's K2), so no scale of the
    // LED model explains it; δf, in every stereo frame, does, and K1 is
    // left with the baseline error. Table I's joint offsets bend the
    // kinematic pose in a way no constant ᴮH_W explains, and δf takes a
    // little of that (+0.005 after 40 s); with exact kinematics it is
    // consistent.
    let mut scenario = crate::calibrated_table1();
    scenario.camera_error.baseline_scale = 1.2;
    scenario.camera_error.verge_offset_rad = 0.03;
    scenario.camera_error.focal_scale = 1.03;
    // The calibrated focal length is 1.03 times the true one.
    let want = 1.0 / 1.03 - 1.0;
    for exact_kinematics in [false, true] {
        if exact_kinematics {
            scenario.kinematic_error = Default::default();
            scenario.hand_eye_error = Default::default();
        }
        let mut stream = Stream::new(&scenario, 7, 0.3);
        let mut filter = stream.tied_filter(Variant::HybridVerge);
        let gating = run(&mut filter, &mut stream, 500, true);
        assert!(gating.iter().all(|g| *g == Gating::Stereo));
        let x = filter.state();
        let sigma = filter.covariance()[(FOCAL, FOCAL)].sqrt();
        eprintln!(
            "focal x1.03, exact kinematics {exact_kinematics}: δf {:.4} ± {sigma:.4} (want {want:.4}), δν {:.4}, K1 {:.4}",
            x.focal, x.verge, x.k1
        );
        let error = (x.focal - want).abs();
        // Four fifths of the focal error found, and the rest within 3σ
        // where nothing else is unmodelled.
        assert!(error < 0.2 * want.abs(), "δf {}", x.focal);
        if exact_kinematics {
            assert!(error < 3.0 * sigma, "δf {} ± {sigma}", x.focal);
        }
        assert!((x.verge + 0.03).abs() < 0.003, "δν {}", x.verge);
        assert!((x.k1 - 1.2).abs() < 0.015, "K1 {}", x.k1);
    }

    // The paper's hybrid has no δf.
    let mut stream = Stream::new(&scenario, 7, 0.3);
    let initial = stream.initial_state();
    let mut hybrid = Filter::new(Variant::Hybrid, FilterConfig::default(), initial).unwrap();
    run(&mut hybrid, &mut stream, 25, true);
    assert_eq!(hybrid.state().focal, 0.0);
}

/// The supervisor's view of one update: what `Checks` reads of an estimate.
fn estimate_of(frame: u64, filter: &Filter, report: &vservo_fusion::UpdateReport) -> Estimate {
    let x = filter.state();
    Estimate {
        frame,
        t: frame as f64 * FRAME_DT_S,
        controller: Controller::HybridVerge,
        w_h_e: Pose::from(&x.w_h_e),
        velocity: Twist::default(),
        b_h_w: Pose::from(&x.b_h_w),
        k1: Some(x.k1),
        verge_correction_rad: Some(x.verge),
        focal_correction: Some(x.focal),
        covariance: Vec::new(),
        gating: report.gating,
        leds_used: report.leds_used,
        iterations: report.iterations,
        nis: report.nis,
        dof: report.dof,
    }
}

#[test]
fn a_wrong_association_is_detected_and_the_initialisation_recovers_from_it() {
    let scenario = crate::calibrated_table1();
    let mut stream = Stream::new(&scenario, 11, 0.3);
    let mut filter = stream.tied_filter(Variant::HybridVerge);
    let mut checks = Checks::new(Controller::HybridVerge, &FilterConfig::default());
    checks.initialised(true, 0, false);
    let frame = std::cell::Cell::new(0);
    let step = |filter: &mut Filter, stream: &mut Stream, checks: &mut Checks, swap: bool| {
        frame.set(frame.get() + 1);
        stream.move_arm();
        filter.predict(FRAME_DT_S).unwrap();
        let mut z = stream.measure([false; 2]);
        if swap {
            // The forefinger's tip taken for the thumb's and back, in both
            // images: a consistent but wrong identity.
            for leds in &mut z.leds {
                leds.swap(2, 4);
            }
        }
        let report = filter.update(&stream.geometry(), &z).unwrap();
        checks.observe(&estimate_of(frame.get(), filter, &report));
    };
    for _ in 0..50 {
        step(&mut filter, &mut stream, &mut checks, false);
    }
    assert_eq!(
        checks.inconsistency(),
        None,
        "a right association is consistent"
    );
    for _ in 0..25 {
        step(&mut filter, &mut stream, &mut checks, true);
    }
    let why = checks
        .inconsistency()
        .expect("the wrong association is noticed");
    assert!(why.contains("χ² band"), "{why}");
    assert!(
        checks.doubt(frame.get(), None).is_some(),
        "no converged claim stands on it"
    );
    let lost = position_error(&filter.state().w_h_e, &stream.world.w_h_e());
    // Recovery: the initialisation again (its LEDs lit one by one know each
    // LED's identity) restarts the filter, which is consistent again.
    let again = stream.initial_state();
    let mut filter = Filter::new(Variant::HybridVerge, FilterConfig::default(), again).unwrap();
    checks.initialised(true, 1, false);
    for _ in 0..50 {
        step(&mut filter, &mut stream, &mut checks, false);
    }
    let error = position_error(&filter.state().w_h_e, &stream.world.w_h_e());
    eprintln!(
        "pose error {:.2} mm with the wrong identities, {:.2} mm after recovery",
        lost * 1e3,
        error * 1e3
    );
    assert_eq!(checks.inconsistency(), None);
    assert!(error < 0.002, "pose error {error} m after recovery");
}

/// 10 s of a wandering arm: the largest |δf| and the lowest K1 on the way.
fn extremes_over_10_s(filter: &mut Filter, stream: &mut Stream) -> (f64, f64) {
    let (mut worst_focal, mut lowest_k1) = (0.0f64, f64::INFINITY);
    for _ in 0..250 {
        run(filter, stream, 1, true);
        worst_focal = worst_focal.max(filter.state().focal.abs());
        lowest_k1 = lowest_k1.min(filter.state().k1);
    }
    (worst_focal, lowest_k1)
}

#[test]
fn a_start_fitted_far_off_along_the_ties_does_not_leave_the_valley() {
    // Seed 20261215's s0099 (its scenario, the synthetic LEDs): a verge error
    // of −0.065 rad with the baseline ×1.46 puts the δν = δf = 0 fit twice
    // as deep as the truth, with K1 2.87. The ties make the first stereo
    // frame's linearised step huge: without the halving of steps that raise
    // the MAP cost, K1 went through 0 and ended at −1.09 (the full stack
    // stalled, its estimates refused). Damped, K1 comes to within 5 % in
    // 10 s, but δν to only half the verge error, and δf, its frames out of
    // their NIS band, never takes part: a valley held, not yet left.
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/service/scenes/far-fit.json"
    );
    let scenario: vservo_schemas::Scenario =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut stream = Stream::new(&scenario, 11, 0.3);
    let mut filter = stream.tied_filter(Variant::HybridVerge);
    let initial = *filter.state();
    assert!(initial.k1 > 2.5, "the fit is far off: K1 {}", initial.k1);
    let (worst_focal, lowest_k1) = extremes_over_10_s(&mut filter, &mut stream);
    let x = filter.state();
    eprintln!(
        "fitted K1 {:.3}; after 10 s: K1 {:.4} (lowest {lowest_k1:.4}), δν {:.4}, δf {:.4}, worst |δf| {worst_focal:.4}",
        initial.k1, x.k1, x.verge, x.focal
    );
    assert!(lowest_k1 > 1.0, "K1 fell to {lowest_k1}");
    assert!(worst_focal < 0.1, "δf reached {worst_focal}");
    assert!((x.k1 - 1.457).abs() < 0.1, "K1 {}", x.k1);
    assert!(x.verge > 0.02 && x.verge < 0.08, "δν {}", x.verge);

    // Held loosely, as `start_config` holds a fit through uncorrected
    // cameras, the first stereo step overshoots down the valley, and only
    // the rule that no step takes K1 to 0 keeps the update in range.
    let mut stream = Stream::new(&scenario, 11, 0.3);
    let start = Start::Fit { corrected: false };
    let config = start_config(&FilterConfig::default(), Variant::HybridVerge, start);
    let mut filter = stream.tied_filter_with(Variant::HybridVerge, config);
    let (worst_focal, lowest_k1) = extremes_over_10_s(&mut filter, &mut stream);
    let x = filter.state();
    eprintln!(
        "held loosely: K1 {:.4} (lowest {lowest_k1:.4}), δν {:.4}, worst |δf| {worst_focal:.4}",
        x.k1, x.verge
    );
    assert!(lowest_k1 > 0.5, "K1 fell to {lowest_k1}");
    assert!(worst_focal < 0.1, "δf reached {worst_focal}");
    assert!(x.verge > 0.02 && x.verge < 0.08, "δν {}", x.verge);
}

#[test]
fn an_led_off_by_pixels_is_left_out_and_the_scale_holds() {
    // A blob half behind the gripper's body, or merged with a distractor,
    // sits pixels off while the others fit: for 2 s one LED of the left
    // camera is 3 px off (10 σ). Left in, it would pull K1 and δν; left
    // out, the estimate holds what the settled frames found.
    let mut scenario = crate::calibrated_table1();
    scenario.camera_error.baseline_scale = 1.2;
    scenario.camera_error.verge_offset_rad = 0.03;
    let mut stream = Stream::new(&scenario, 11, 0.3);
    let mut filter = stream.tied_filter(Variant::HybridVerge);
    run(&mut filter, &mut stream, 150, true);
    let settled = *filter.state();
    let (mut left_out, mut nis_out) = (0, 0);
    for _ in 0..50 {
        stream.move_arm();
        filter.predict(FRAME_DT_S).unwrap();
        let mut z = stream.measure([false; 2]);
        let Some(uv) = z.leds[0].iter_mut().flatten().nth(1) else {
            panic!("the left camera sees the LEDs");
        };
        uv.x += 3.0;
        let report = filter.update(&stream.geometry(), &z).unwrap();
        left_out += report.outliers;
        assert_eq!(
            report.leds_used[0] + 1,
            z.visible()[0],
            "one LED out, no more"
        );
        nis_out += usize::from(report.nis > chi_square_band(report.dof, 0.98).1);
    }
    assert_eq!(left_out, 50);
    assert!(nis_out <= 3, "{nis_out} of 50 frames out of band");
    let x = filter.state();
    eprintln!(
        "K1 {:.4} → {:.4}, δν {:.4} → {:.4}",
        settled.k1, x.k1, settled.verge, x.verge
    );
    assert!(
        (x.k1 - settled.k1).abs() < 0.003,
        "K1 {} → {}",
        settled.k1,
        x.k1
    );
    assert!(
        (x.verge - settled.verge).abs() < 0.001,
        "δν {} → {}",
        settled.verge,
        x.verge
    );
    // The same LED back in place is used again.
    run(&mut filter, &mut stream, 1, true);
    let z = stream.measure([false; 2]);
    filter.predict(FRAME_DT_S).unwrap();
    let report = filter.update(&stream.geometry(), &z).unwrap();
    assert_eq!(report.outliers, 0);
    assert_eq!(report.leds_used, z.visible());
}

/// A re-initialisation that kept the cameras carries δν's and δf's
/// variances over, and the first stereo frame ties the estimate to them at
/// that σ, not at the prior's: a campaign scene's δf went from σ 0.0034
/// back to 0.02 there, then walked 2.8 σ from the truth, and the task
/// converged 4.5 mm and 0.054 rad truly off.
#[test]
fn a_restart_that_kept_the_cameras_ties_them_at_the_carried_sigma() {
    let mut scenario = crate::calibrated_table1();
    scenario.camera_error.verge_offset_rad = -0.03;
    scenario.camera_error.focal_scale = 1.01;
    let mut stream = Stream::new(&scenario, 3, 0.3);
    let mut first = stream.tied_filter(Variant::HybridVerge);
    run(&mut first, &mut stream, 100, true);
    let carried = first.covariance()[(FOCAL, FOCAL)].sqrt();
    assert!(carried < 0.01, "δf's σ after 4 s of stereo: {carried}");
    let mut again = stream.tied_filter(Variant::HybridVerge);
    again.carry_camera_variance(&first);
    run(&mut again, &mut stream, 1, true);
    let sigma = again.covariance()[(FOCAL, FOCAL)].sqrt();
    assert!(
        sigma < 1.5 * carried,
        "δf's σ {sigma} after the tie, {carried} carried"
    );
}
