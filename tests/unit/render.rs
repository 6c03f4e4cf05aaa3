//! The renderer: LED blobs at their true sub-pixel projections, determinism,
//! obstacles and noise.

use image::RgbImage;
use vservo_schemas::{CameraSide, Preset, Scenario};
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
fn pixel_noise_has_the_scenario_sigma() {
    let mut s = Preset::Table1.scenario();
    s.noise.pixel_sigma_px = 6.0;
    let noisy = World::new(&s, 9).unwrap();
    s.noise.pixel_sigma_px = 0.0;
    let clean = World::new(&s, 9).unwrap();
    let (a, _) = render(&noisy, &mut Renderer::new(9), CameraSide::Right);
    let (b, _) = render(&clean, &mut Renderer::new(9), CameraSide::Right);
    let d: Vec<f64> = a
        .as_raw()
        .iter()
        .zip(b.as_raw())
        .map(|(&x, &y)| x as f64 - y as f64)
        .collect();
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
    assert!(mean.abs() < 0.05, "unbiased: {mean}");
    assert!(
        (sd - 6.0).abs() < 0.15,
        "sigma 6 grey levels, measured {sd}"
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
