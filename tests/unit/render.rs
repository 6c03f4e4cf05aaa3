//! The renderer: LED blobs at their true sub-pixel projections, determinism,
//! obstacles and noise.

use image::RgbImage;
use vservo_schemas::{CameraSide, Occlusion, Preset, Scenario};
use vservo_sim::{LED_COUNT, Renderer, World};

/// A noise-free table1 world with a different start pose per `k`.
fn posed_world(k: u64) -> World {
    let mut s: Scenario = Preset::Table1.scenario();
    s.noise.pixel_sigma_px = 0.0;
    // A spread of start poses within the paper's 100 mm / 0.25 rad.
    let f = |i: u64| ((k * 7 + i * 13) % 17) as f64 / 8.0 - 1.0;
    s.initial_error.translation_m = [0.07 * f(1), 0.07 * f(2), 0.07 * f(3)];
    s.initial_error.rotation_rad = [0.15 * f(4), 0.15 * f(5), 0.15 * f(6)];
    World::build(&s, k).unwrap()
}

fn render(
    world: &World,
    renderer: &mut Renderer,
    side: CameraSide,
) -> (RgbImage, vservo_sim::CameraTruth) {
    let mut img = RgbImage::new(1, 1);
    let truth = world.render(renderer, side, &mut img);
    (img, truth)
}

#[test]
fn led_centroids_lie_on_their_true_projections() {
    const R: i64 = 13;
    let (mut tested, mut worst) = (0, 0.0f64);
    for k in 0..24 {
        let mut world = posed_world(k);
        let mut renderer = Renderer::new(k);
        for side in [CameraSide::Left, CameraSide::Right] {
            world.gripper.lit = [false; LED_COUNT];
            let (dark, _) = render(&world, &mut renderer, side);
            for i in 0..LED_COUNT {
                // One LED lit at a time, as the autonomous initialisation does.
                world.gripper.lit = std::array::from_fn(|j| j == i);
                let (lit, truth) = render(&world, &mut renderer, side);
                let Some([u, v]) = truth.leds[i] else {
                    continue;
                };
                let inside =
                    u > R as f64 && v > R as f64 && u < 383.0 - R as f64 && v < 287.0 - R as f64;
                if !truth.visible[i] || !inside {
                    continue;
                }
                // The LED's own light: the lit frame minus the dark one.
                let (cu, cv) = (u.round() as i64, v.round() as i64);
                let (mut sum, mut su, mut sv) = (0.0, 0.0, 0.0);
                for y in cv - R..=cv + R {
                    for x in cu - R..=cu + R {
                        let d = lit.get_pixel(x as u32, y as u32)[0] as f64
                            - dark.get_pixel(x as u32, y as u32)[0] as f64;
                        sum += d;
                        su += d * x as f64;
                        sv += d * y as f64;
                    }
                }
                assert!(sum > 500.0, "LED {i} is drawn");
                let err = (su / sum - u).hypot(sv / sum - v);
                worst = worst.max(err);
                tested += 1;
                assert!(
                    err < 0.05,
                    "pose {k} {side:?} LED {}: centroid off by {err:.4} px",
                    i + 1
                );
            }
        }
    }
    assert!(tested >= 100, "only {tested} LEDs tested");
    eprintln!("{tested} LEDs, worst centroid error {worst:.4} px");
}

#[test]
fn same_seed_same_pixels_other_seed_other_noise() {
    let s = Preset::Table1.scenario();
    let frame = |seed| {
        let world = World::new(&s, seed).unwrap();
        render(&world, &mut Renderer::new(seed), CameraSide::Left).0
    };
    assert_eq!(frame(5), frame(5));
    let (a, b) = (frame(5), frame(6));
    let differing = a.pixels().zip(b.pixels()).filter(|(p, q)| p != q).count();
    assert!(
        differing > 10_000,
        "noise follows the seed: {differing} pixels differ"
    );
}

#[test]
fn occlusion_preset_starts_out_of_view_then_blinds_the_left_camera() {
    let s = Preset::Occlusion.scenario();
    let mut world = World::new(&s, 1).unwrap();
    for side in [CameraSide::Left, CameraSide::Right] {
        assert!(
            world.led_truth(side).visible.iter().all(|v| !v),
            "{side:?} sees the gripper at t = 0"
        );
    }
    world.set_time(7.0);
    // Bring the gripper to the goal to see what the obstacle hides.
    let goal = World::new(&Preset::Table1.scenario(), 1).unwrap();
    world.q = goal
        .true_arm
        .inverse(
            &(world.b_h_w * world.target.w_h_o() * world.gripper.e_h_g().inverse()),
            &goal.q,
        )
        .unwrap();
    let mut renderer = Renderer::new(1);
    let (left, lt) = render(&world, &mut renderer, CameraSide::Left);
    let (_, rt) = render(&world, &mut renderer, CameraSide::Right);
    assert!(lt.visible.iter().all(|v| !v), "left is occluded from 6 s");
    assert!(
        rt.visible.iter().filter(|&&v| v).count() >= 3,
        "right still sees the LEDs: {:?}",
        rt.visible
    );
    let redness = left
        .pixels()
        .filter(|p| p[0] as i32 - p[1] as i32 > 40)
        .count();
    assert_eq!(redness, 0, "no LED light shows through the obstacle");
}

#[test]
fn distractors_are_red_blobs_in_both_views() {
    let mut s = Preset::Table1.scenario();
    s.noise.pixel_sigma_px = 0.0;
    let plain = World::new(&s, 4).unwrap();
    s.distractors = 5;
    let cluttered = World::new(&s, 4).unwrap();
    assert_eq!(cluttered.distractors.len(), 5);
    let red = |img: &RgbImage| {
        img.pixels()
            .filter(|p| p[0] as i32 - p[1] as i32 > 60)
            .count()
    };
    for side in [CameraSide::Left, CameraSide::Right] {
        let (a, _) = render(&plain, &mut Renderer::new(4), side);
        let (b, _) = render(&cluttered, &mut Renderer::new(4), side);
        assert!(
            red(&b) > red(&a) + 10,
            "{side:?}: {} vs {}",
            red(&b),
            red(&a)
        );
    }
}

#[test]
fn the_backdrop_never_passes_a_red_filter() {
    let mut s = Preset::Table1.scenario();
    s.noise.pixel_sigma_px = 0.0;
    let mut world = World::new(&s, 11).unwrap();
    world.gripper.lit = [false; LED_COUNT];
    for side in [CameraSide::Left, CameraSide::Right] {
        let (img, _) = render(&world, &mut Renderer::new(11), side);
        assert!(
            img.pixels().all(|p| p[0] <= p[1].saturating_add(8)),
            "{side:?}"
        );
        assert!(
            img.pixels().all(|p| p[0] <= 105),
            "{side:?}: the LEDs' headroom"
        );
    }
}

/// The golden scene (table1 with distractors and an obstacle over one LED of
/// the right camera, noise-free) and its images from the renderer of c136254,
/// before the backdrop and the noise were made faster.
fn golden() -> (World, [RgbImage; 2]) {
    let dir = crate::repo().join("tests/data/golden");
    let text = std::fs::read_to_string(dir.join("scene.json")).unwrap();
    let world = World::new(&Scenario::from_json(&text).unwrap(), 7).unwrap();
    let load = |name: &str| image::open(dir.join(name)).unwrap().to_rgb8();
    (world, [load("left.png"), load("right.png")])
}

#[test]
fn the_renderer_draws_the_golden_images() {
    let (world, golden) = golden();
    let mut renderer = Renderer::new(7);
    let mut detector = vservo_vision::Detector::default();
    for (side, old) in [CameraSide::Left, CameraSide::Right]
        .into_iter()
        .zip(golden)
    {
        let (new, _) = render(&world, &mut renderer, side);
        let diffs: Vec<u8> = new
            .as_raw()
            .iter()
            .zip(old.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .collect();
        let off = diffs.iter().filter(|d| **d > 0).count();
        let worst = diffs.iter().max().copied().unwrap_or(0);
        eprintln!(
            "{side:?}: {off} of {} channels differ, by at most {worst}",
            diffs.len()
        );
        assert!(
            worst <= 1,
            "{side:?}: a channel differs by {worst} grey levels"
        );
        assert!(
            off * 1000 < diffs.len(),
            "{side:?}: {off} of {} channels differ",
            diffs.len()
        );
        // Every blob the detector finds, LEDs and distractors, where it was.
        let (mut a, mut b) = (Vec::new(), Vec::new());
        detector.detect(&new, None, &mut a);
        detector.detect(&old, None, &mut b);
        assert_eq!(a.len(), b.len(), "{side:?}: blobs found");
        assert!(a.len() >= 6, "{side:?}: LEDs and distractors in view");
        for (p, q) in a.iter().zip(&b) {
            let d = (p.x - q.x).hypot(p.y - q.y);
            assert!(
                d < 0.01,
                "{side:?}: blob at ({}, {}) moved {d} px",
                q.x,
                q.y
            );
            assert_eq!(p.area_px, q.area_px);
        }
    }
}

/// The noise of one frame: the noisy image minus the noise-free one. Both
/// cameras look at a full-frame obstacle, whose colours are whole grey levels,
/// so the residual is exactly the rounded deviate, with no rounding of the scene.
fn noise_of(noisy: &mut World, clean: &mut World, frame: u64, side: CameraSide) -> Vec<i32> {
    let t = frame as f64 * vservo_sim::FRAME_DT_S;
    noisy.set_time(t);
    clean.set_time(t);
    let (a, _) = render(noisy, &mut Renderer::new(3), side);
    let (b, _) = render(clean, &mut Renderer::new(3), side);
    a.as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(x, y)| *x as i32 - *y as i32)
        .collect()
}

fn worlds(sigma: f64) -> (World, World) {
    let mut s = Preset::Table1.scenario();
    s.occlusions = [CameraSide::Left, CameraSide::Right]
        .map(|camera| Occlusion {
            camera,
            rect_px: [0.0, 0.0, 384.0, 288.0],
            from_s: 0.0,
            to_s: None,
        })
        .to_vec();
    s.noise.pixel_sigma_px = sigma;
    let noisy = World::build(&s, 3).unwrap();
    s.noise.pixel_sigma_px = 0.0;
    (noisy, World::build(&s, 3).unwrap())
}

#[test]
fn measured_noise_is_normal_with_the_scenario_sigma() {
    for sigma in [1.0, 2.0, 6.0] {
        let (mut noisy, mut clean) = worlds(sigma);
        let d: Vec<f64> = noise_of(&mut noisy, &mut clean, 4, CameraSide::Left)
            .into_iter()
            .map(f64::from)
            .collect();
        let n = d.len() as f64;
        let mean = d.iter().sum::<f64>() / n;
        let m2 = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let m4 = d.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n;
        // Rounding to whole levels adds 1/12 of a level² (Sheppard).
        let measured = (m2 - 1.0 / 12.0).sqrt();
        let kurtosis = m4 / (m2 * m2);
        eprintln!("sigma {sigma}: mean {mean:.4}, measured {measured:.4}, kurtosis {kurtosis:.3}");
        // The standard errors: sigma / sqrt(n) = 0.0017 sigma for the mean,
        // 0.12 % for sigma, 0.009 for the kurtosis.
        assert!(mean.abs() < 0.01 * sigma, "sigma {sigma}: biased by {mean}");
        assert!(
            (measured / sigma - 1.0).abs() < 0.01,
            "sigma {sigma}: measured {measured}"
        );
        // A normal's is 3; a uniform's 1.8, a sum of two uniforms' 2.4.
        if sigma >= 2.0 {
            assert!(
                (kurtosis - 3.0).abs() < 0.06,
                "sigma {sigma}: kurtosis {kurtosis}"
            );
        }
    }
}

fn correlation(a: &[i32], b: &[i32]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (
        a.iter().map(|x| *x as f64).sum::<f64>() / n,
        b.iter().map(|x| *x as f64).sum::<f64>() / n,
    );
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (*x as f64 - ma, *y as f64 - mb);
        ab += x * y;
        aa += x * x;
        bb += y * y;
    }
    ab / (aa * bb).sqrt()
}

#[test]
fn noise_is_independent_across_pixels_channels_and_frames() {
    let (mut noisy, mut clean) = worlds(2.0);
    let f1 = noise_of(&mut noisy, &mut clean, 10, CameraSide::Right);
    let f2 = noise_of(&mut noisy, &mut clean, 11, CameraSide::Right);
    let left = noise_of(&mut noisy, &mut clean, 10, CameraSide::Left);
    let (w, n) = (3 * 384, f1.len());
    // Neighbours: the next channel, the next pixel, the next row; the same
    // pixel in the next frame and in the other camera.
    for (what, a, b) in [
        ("channel", &f1[..n - 1], &f1[1..]),
        ("pixel", &f1[..n - 3], &f1[3..]),
        ("row", &f1[..n - w], &f1[w..]),
        ("frame", &f1[..], &f2[..]),
        ("camera", &f1[..], &left[..]),
    ] {
        let r = correlation(a, b);
        // 1/sqrt(n) is 0.0017: 0.01 is six standard errors.
        assert!(r.abs() < 0.01, "{what}: correlation {r}");
    }
    // A reused or shifted noise table repeats runs of deviates: look for any
    // run of 16 of the next frame anywhere in this one, at any offset.
    let runs = |f: &[i32]| -> std::collections::HashSet<[i32; 16]> {
        f.windows(16).map(|r| r.try_into().unwrap()).collect()
    };
    let seen = runs(&f1);
    let repeated_within = f1.windows(16).count() - seen.len();
    let repeated_across = f2
        .windows(16)
        .filter(|r| seen.contains(<&[i32; 16]>::try_from(*r).unwrap()))
        .count();
    assert!(
        repeated_within < 10,
        "{repeated_within} runs repeat within a frame"
    );
    assert!(
        repeated_across < 10,
        "{repeated_across} runs of frame 11 recur in frame 10"
    );
}
