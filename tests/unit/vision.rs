//! Gripper measurement: detection accuracy, global matching in clutter, and
//! the autonomous initialisation from a cold start.

use image::RgbImage;
use nalgebra::{Point2, Point3, Vector3};
use vservo_geometry::from_rotation_vector;
use vservo_schemas::{CameraSide, Occlusion, Scenario};
use vservo_sim::{CameraTruth, Gaze, LED_COUNT, Renderer, World};
use vservo_vision::{Candidate, Detector, Matcher, Roi, StereoSource, initialise, project_led};

/// A deterministic pseudo-random stream for test set-ups.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

/// table1 with a random start pose inside the paper's 100 mm and 0.25 rad.
fn random_start(rng: &mut Lcg, base: &Scenario) -> Scenario {
    let mut s = base.clone();
    s.initial_error.translation_m = std::array::from_fn(|_| rng.range(-0.06, 0.06));
    s.initial_error.rotation_rad = std::array::from_fn(|_| rng.range(-0.15, 0.15));
    s
}

fn render(world: &World, renderer: &mut Renderer, side: CameraSide) -> (RgbImage, CameraTruth) {
    let mut img = RgbImage::new(1, 1);
    let truth = world.render(renderer, side, &mut img);
    (img, truth)
}

/// For each LED that is visible and well apart from the others, the distance
/// from its true projection to the nearest candidate.
fn centroid_errors(noise: f64) -> Vec<f64> {
    let mut base = crate::calibrated_table1();
    base.noise.pixel_sigma_px = noise;
    let mut rng = Lcg(7);
    let mut renderer = Renderer::new(3);
    let mut detector = Detector::default();
    let mut errors = Vec::new();
    for k in 0..40 {
        let Ok(world) = World::build(&random_start(&mut rng, &base), k) else {
            continue;
        };
        for side in [CameraSide::Left, CameraSide::Right] {
            let (img, truth) = render(&world, &mut renderer, side);
            let mut found = Vec::new();
            detector.detect(&img, None, &mut found);
            for i in 0..LED_COUNT {
                let Some([u, v]) = truth.leds[i] else {
                    continue;
                };
                let apart = (0..LED_COUNT)
                    .filter(|&j| j != i && truth.leds[j].is_some())
                    .all(|j| {
                        let [a, b] = truth.leds[j].unwrap();
                        (a - u).hypot(b - v) > 14.0
                    });
                if truth.visible[i] && apart && u > 5.0 && v > 5.0 && u < 378.0 && v < 282.0 {
                    let d = found
                        .iter()
                        .map(|c| (c.x - u).hypot(c.y - v))
                        .fold(f64::INFINITY, f64::min);
                    errors.push(d);
                }
            }
        }
    }
    errors
}

#[test]
fn noise_free_centroids_are_within_a_tenth_of_a_pixel() {
    let e = centroid_errors(0.0);
    assert!(e.len() >= 150, "{} LEDs", e.len());
    let worst = e.iter().cloned().fold(0.0, f64::max);
    eprintln!("noise-free: {} LEDs, worst {worst:.4} px", e.len());
    assert!(worst < 0.1, "worst centroid error {worst:.4} px");
}

#[test]
fn centroids_with_default_noise_are_within_three_tenths() {
    let e = centroid_errors(crate::calibrated_table1().noise.pixel_sigma_px);
    let worst = e.iter().cloned().fold(0.0, f64::max);
    eprintln!("default noise: {} LEDs, worst {worst:.4} px", e.len());
    assert!(
        e.len() >= 150 && worst < 0.3,
        "worst centroid error {worst:.4} px"
    );
}

#[test]
fn roi_detection_finds_what_full_frame_detection_finds_inside_it() {
    let world = World::new(&crate::calibrated_table1(), 1).unwrap();
    let (img, truth) = render(&world, &mut Renderer::new(1), CameraSide::Left);
    let mut d = Detector::default();
    let (mut full, mut roi) = (Vec::new(), Vec::new());
    d.detect(&img, None, &mut full);
    let r = Roi::around(truth.leds.iter().flatten().copied(), 12.0, 384, 288).unwrap();
    d.detect(&img, Some(r), &mut roi);
    assert_eq!(roi.len(), 6);
    for c in &roi {
        assert!(
            full.iter()
                .any(|f| (f.x - c.x).abs() < 1e-9 && (f.y - c.y).abs() < 1e-9)
        );
    }
}

/// Outcome of one camera's association against the truth.
#[derive(PartialEq, Debug)]
enum Outcome {
    Right,
    Wrong,
    None,
}

fn judge(
    assoc: &[vservo_vision::Association],
    found: &[Candidate],
    truth: &CameraTruth,
) -> Outcome {
    if assoc.is_empty() {
        return Outcome::None;
    }
    // Wrong means the candidate is not that LED's light. A sliver of an LED
    // whose centre an obstacle covers is still its own light.
    let wrong = assoc.iter().any(|a| {
        let c = found[a.candidate];
        truth.leds[a.led].is_none_or(|[u, v]| (c.x - u).hypot(c.y - v) > 3.0)
    });
    if wrong {
        Outcome::Wrong
    } else {
        Outcome::Right
    }
}

/// Associated LEDs whose blob's centre lies 1 to 3 px from where the LED
/// truly projects: not another light, but grown into one (a distractor
/// touching it), or cut by an obstacle.
fn pulled_off(
    assoc: &[vservo_vision::Association],
    found: &[Candidate],
    truth: &CameraTruth,
) -> usize {
    assoc
        .iter()
        .filter(|a| {
            let c = found[a.candidate];
            truth.leds[a.led].is_some_and(|[u, v]| (1.0..=3.0).contains(&(c.x - u).hypot(c.y - v)))
        })
        .count()
}

#[test]
fn global_matching_in_clutter_is_right_and_never_wrong() {
    let mut base = crate::calibrated_table1();
    base.distractors = 5;
    let mut rng = Lcg(11);
    let mut renderer = Renderer::new(5);
    let mut detector = Detector::default();
    let matcher = Matcher::default();
    let (mut frames, mut eligible, mut right, mut wrong, mut none) = (0, 0, 0, 0, 0);
    // The rule against blobs grown into a neighbour, off, to count what it
    // catches and costs.
    let unruled = Matcher {
        span_excess_px: u32::MAX,
        ..Matcher::default()
    };
    let (mut pulled, mut pulled_unruled, mut good_lost, mut good) = (0, 0, 0, 0);
    let mut found = Vec::new();
    let mut seed = 0;
    while frames < 1000 {
        seed += 1;
        let mut s = random_start(&mut rng, &base);
        // The campaign's range of image noise.
        s.noise.pixel_sigma_px = rng.range(0.0, 6.0);
        // Half the frames have an obstacle somewhere on one image.
        if rng.next() < 0.5 {
            let (x0, y0) = (rng.range(0.0, 300.0), rng.range(0.0, 220.0));
            s.occlusions = vec![Occlusion {
                camera: if rng.next() < 0.5 {
                    CameraSide::Left
                } else {
                    CameraSide::Right
                },
                from_s: 0.0,
                to_s: None,
                rect_px: [
                    x0,
                    y0,
                    (x0 + rng.range(20.0, 150.0)).min(384.0),
                    (y0 + rng.range(20.0, 120.0)).min(288.0),
                ],
            }];
        }
        let Ok(world) = World::build(&s, seed) else {
            continue;
        };
        // The filter's prediction: the true pose off by a few mm and 0.02 rad.
        let off = from_rotation_vector(
            Vector3::new(
                rng.range(-0.004, 0.004),
                rng.range(-0.004, 0.004),
                rng.range(-0.004, 0.004),
            ),
            Vector3::new(
                rng.range(-0.02, 0.02),
                rng.range(-0.02, 0.02),
                rng.range(-0.02, 0.02),
            ),
        );
        let w_h_e_pred = world.w_h_e() * off;
        let c_h_w = world.gaze.w_h_c().inverse();
        let e_g = world.gripper.e_g();
        for side in [CameraSide::Left, CameraSide::Right] {
            frames += 1;
            let (img, truth) = render(&world, &mut renderer, side);
            let cam = world.calibrated_rig.camera(side);
            let predicted: [Option<[f64; 2]>; LED_COUNT] = std::array::from_fn(|i| {
                project_led(&cam, &c_h_w, &w_h_e_pred, 1.0, &e_g[i])
                    .filter(|p| cam.intrinsics.contains(p))
                    .map(|p| [p.x, p.y])
            });
            found.clear();
            let roi = Roi::around(predicted.iter().flatten().copied(), 30.0, 384, 288);
            detector.detect(&img, roi, &mut found);
            let assoc = matcher.associate(&predicted, &found);
            let loose = unruled.associate(&predicted, &found);
            pulled += pulled_off(&assoc, &found, &truth);
            pulled_unruled += pulled_off(&loose, &found, &truth);
            for a in &loose {
                let c = found[a.candidate];
                if truth.leds[a.led].is_some_and(|[u, v]| (c.x - u).hypot(c.y - v) < 1.0) {
                    good += 1;
                    good_lost += usize::from(!assoc.contains(a));
                }
            }
            let outcome = judge(&assoc, &found, &truth);
            let visible = truth.visible.iter().filter(|&&v| v).count();
            match outcome {
                Outcome::Wrong => wrong += 1,
                Outcome::None => none += 1,
                Outcome::Right => {}
            }
            if visible >= 3 {
                eligible += 1;
                right += (outcome == Outcome::Right) as u32;
            }
        }
    }
    let (right_rate, wrong_rate) = (right as f64 / eligible as f64, wrong as f64 / frames as f64);
    eprintln!(
        "{frames} frames, {eligible} with >= 3 LEDs: right {right_rate:.4}, wrong {wrong_rate:.4} ({wrong}), none {none}"
    );
    eprintln!(
        "LEDs pulled 1 to 3 px off: {pulled} ({pulled_unruled} without the box rule); \
         LEDs within 1 px left out: {good_lost} of {good}"
    );
    assert!(eligible >= 700, "{eligible}");
    assert!(
        pulled * 4 <= pulled_unruled.max(1),
        "{pulled} LEDs pulled off, {pulled_unruled} without the box rule"
    );
    assert!(
        good_lost * 100 <= good,
        "{good_lost} of {good} LEDs within 1 px left out"
    );
    assert!(
        right_rate >= 0.99,
        "right in {right_rate:.4} of frames with >= 3 LEDs visible"
    );
    assert!(wrong_rate <= 0.001, "wrong in {wrong_rate:.4} of frames");
}

#[test]
fn too_few_consistent_pairs_give_none() {
    let predicted = [
        Some([100.0, 100.0]),
        Some([140.0, 100.0]),
        None,
        None,
        None,
        None,
    ];
    let found = vec![blob(101.0, 99.0, 9, [3, 3]), blob(141.0, 99.0, 9, [3, 3])];
    assert!(Matcher::default().associate(&predicted, &found).is_empty());
}

fn blob(x: f64, y: f64, area_px: u32, size_px: [u32; 2]) -> Candidate {
    Candidate {
        x,
        y,
        area_px,
        size_px,
        at_edge: false,
    }
}

/// Campaign seed 5551212's s0021, left image at 0.4 s: the gripper nearly
/// edge-on, G3 and G6 merged into one blob. Either LED explains it, so two
/// sets of four disagree; both hold G2, G4 and G5, which is the answer. When
/// the rivals refused everything, the camera tracked nothing for the whole
/// task, which ended 0.13 rad truly off and failed.
#[test]
fn rivals_as_large_keep_the_pairs_they_share() {
    let predicted = [
        None,
        Some([192.539, 59.766]),
        Some([183.290, 107.908]),
        Some([184.443, 87.434]),
        Some([181.380, 127.435]),
        Some([182.593, 105.508]),
    ];
    let found = vec![
        blob(192.528, 59.795, 14, [4, 4]),
        blob(184.402, 87.436, 12, [4, 4]),
        blob(182.885, 106.636, 31, [6, 7]),
        blob(181.342, 127.442, 13, [4, 4]),
    ];
    let mut got: Vec<(usize, usize)> = Matcher::default()
        .associate(&predicted, &found)
        .iter()
        .map(|a| (a.led, a.candidate))
        .collect();
    got.sort_unstable();
    assert_eq!(got, [(1, 0), (3, 1), (4, 3)]);
}

/// Three LEDs on an evenly spaced line and four blobs along it: shifted by
/// one spacing, the pattern fits as well, and the two sets share no pair.
#[test]
fn rivals_that_share_nothing_give_none() {
    let mut predicted = [None; LED_COUNT];
    for (i, p) in predicted.iter_mut().take(3).enumerate() {
        *p = Some([110.0 + 20.0 * i as f64, 100.0]);
    }
    let found: Vec<Candidate> = (0..4)
        .map(|i| blob(100.0 + 20.0 * i as f64, 100.0, 12, [4, 4]))
        .collect();
    assert!(Matcher::default().associate(&predicted, &found).is_empty());
}

/// The simulated head and gripper, driven by the initialisation.
struct Sim<'a> {
    world: &'a mut World,
    renderer: Renderer,
    images: [RgbImage; 2],
}

impl StereoSource for Sim<'_> {
    fn capture(&mut self, gaze: Gaze, lit: [bool; LED_COUNT]) -> [&RgbImage; 2] {
        self.world.gaze = gaze;
        self.world.gripper.lit = lit;
        self.world.step(&vservo_geometry::Screw::ZERO);
        let [l, r] = &mut self.images;
        self.world.render(&mut self.renderer, CameraSide::Left, l);
        self.world.render(&mut self.renderer, CameraSide::Right, r);
        [&self.images[0], &self.images[1]]
    }
}

/// The pose and scale the calibrated cameras imply: the similarity that best
/// maps the LED model onto the LEDs triangulated from their true projections.
fn implied(world: &World, gaze: Gaze) -> (nalgebra::Isometry3<f64>, f64) {
    let cams = world.calibrated_rig.cameras();
    let w_h_c = gaze.w_h_c();
    let true_cams = world.true_rig.cameras();
    let e_g = world.gripper.e_g();
    let w_h_e = world.w_h_e();
    let pts: Vec<(Point3<f64>, Point3<f64>)> = (0..LED_COUNT)
        .map(|i| {
            let uv = |c: &vservo_sim::Camera| c.project_w(&w_h_c, &(w_h_e * e_g[i])).unwrap();
            let (l, r) = (uv(&true_cams[0]), uv(&true_cams[1]));
            (
                e_g[i],
                vservo_vision::triangulate(
                    &cams[0],
                    &cams[1],
                    &w_h_c,
                    &Point2::new(l.x, l.y),
                    &Point2::new(r.x, r.y),
                )
                .unwrap(),
            )
        })
        .collect();
    // Scale from spreads, pose from the centroids and a least-squares rotation.
    let n = pts.len() as f64;
    let (ma, mb) = (
        pts.iter().map(|p| p.0.coords).sum::<Vector3<f64>>() / n,
        pts.iter().map(|p| p.1.coords).sum::<Vector3<f64>>() / n,
    );
    type Pair = (Point3<f64>, Point3<f64>);
    let spread = |f: &dyn Fn(&Pair) -> f64| pts.iter().map(f).sum::<f64>();
    let k = (spread(&|p| (p.1.coords - mb).norm_squared())
        / spread(&|p| (p.0.coords - ma).norm_squared()))
    .sqrt();
    let t = mb - w_h_e.rotation * (ma * k);
    (nalgebra::Isometry3::from_parts(t.into(), w_h_e.rotation), k)
}

fn cold_start(baseline_scale: f64) {
    let mut s = crate::calibrated_table1();
    s.camera_error.baseline_scale = baseline_scale;
    let mut world = World::new(&s, 1).unwrap();
    let truth = world.w_h_e();
    let rig = world.calibrated_rig;
    let e_g = world.gripper.e_g();
    let mut sim = Sim {
        world: &mut world,
        renderer: Renderer::new(1),
        images: [RgbImage::new(1, 1), RgbImage::new(1, 1)],
    };
    // Cold: the head looks up and away to the left, nothing is known of the gripper.
    let init = initialise(
        &mut sim,
        &rig,
        &e_g,
        Gaze {
            pan: -0.6,
            tilt: -0.2,
        },
        true,
    )
    .unwrap();
    let (implied_pose, implied_k) = implied(&world, init.gaze);
    let dt = (init.w_h_e.translation.vector - implied_pose.translation.vector).norm();
    // The implied rotation of a similarity fit equals the true one up to the
    // calibration's shear; compare with the truth.
    let dr = init.w_h_e.rotation.angle_to(&truth.rotation);
    eprintln!(
        "baseline x{baseline_scale}: {} frames, rms {:.3} px, |dt| {:.2} mm, rot {:.4} rad, K1 {:.4} (implied {implied_k:.4})",
        init.frames,
        init.rms_px,
        dt * 1e3,
        dr,
        init.k1
    );
    assert!(
        init.leds.iter().all(|cam| cam.iter().all(|l| l.is_some())),
        "every LED identified"
    );
    assert!(
        (init.k1 / implied_k - 1.0).abs() < 0.02,
        "K1 {} vs implied {implied_k}",
        init.k1
    );
    assert!(dr < 0.05, "rotation off by {dr}");
    assert!(dt < 0.005, "translation off the implied one by {dt}");
    if baseline_scale == 1.0 {
        let dt_true = (init.w_h_e.translation.vector - truth.translation.vector).norm();
        assert!(dt_true < 0.005, "translation off by {dt_true}");
        // And the hand-eye transform from the kinematic pose.
        let q = world.encoders();
        let b_h_w = init.b_h_w(&world.kinematic_pose(&q));
        assert!((b_h_w.translation.vector - world.b_h_w.translation.vector).norm() < 0.05);
    }
}

#[test]
fn cold_start_initialisation_on_table1() {
    cold_start(1.0);
}

#[test]
fn cold_start_initialisation_with_a_short_calibrated_baseline() {
    cold_start(0.8);
}
