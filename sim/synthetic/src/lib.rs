//! Measurement streams straight from the simulator's ground truth: the true
//! LED projections through the true cameras plus Gaussian image noise, and
//! the nominal kinematics at the encoders. For tests and benchmarks that
//! exercise the estimator without rendering and detecting images.

use nalgebra::{Point2, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use vservo_geometry::Screw;
use vservo_schemas::CameraSide;
use vservo_sim::{LED_COUNT, World};
use vservo_vision::{CameraView, fit_pose_and_scale};

use vservo_fusion::{Measurements, State, StereoGeometry};

/// The estimator's view of the world's head: the calibrated cameras at the
/// current gaze and the LED model at the current finger angles.
pub fn geometry(world: &World) -> StereoGeometry {
    let w_h_c = world.gaze.w_h_c();
    StereoGeometry {
        cameras: world
            .calibrated_rig
            .cameras()
            .map(|c| CameraView::new(&c, &w_h_c)),
        e_g: world.gripper.e_g(),
    }
}

/// This frame's measurements: every visible LED with σ px of noise per
/// coordinate (none from a camera that is `blind`), and the kinematic pose.
pub fn measure(
    world: &mut World,
    rng: &mut impl Rng,
    sigma_px: f64,
    blind: [bool; 2],
) -> Measurements {
    let mut z = Measurements::default();
    for (c, side) in [CameraSide::Left, CameraSide::Right]
        .into_iter()
        .enumerate()
    {
        let truth = world.led_truth(side);
        for i in 0..LED_COUNT {
            if let (false, true, Some([u, v])) = (blind[c], truth.visible[i], truth.leds[i]) {
                let (du, dv): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
                z.leds[c][i] = Some(Point2::new(u + sigma_px * du, v + sigma_px * dv));
            }
        }
    }
    let q = world.encoders();
    z.b_h_e = Some(world.kinematic_pose(&q));
    z
}

/// A gentle, bounded motion in E at time `t`: a few cm and a few degrees.
pub fn wander(t: f64) -> Screw {
    Screw::new(
        Vector3::new((0.7 * t).sin(), (0.5 * t).cos(), (0.9 * t).sin()) * 0.08,
        Vector3::new((0.8 * t).sin(), (0.6 * t).cos(), (0.4 * t).sin()) * 0.03,
    )
}

/// What the autonomous initialisation would give from these measurements:
/// the eq. 5 fit of pose and scale, and ᴮH_W = ᴮH_E (ᵂH_E)⁻¹. None when
/// fewer than 3 LEDs are seen by both cameras.
pub fn initial_state(world: &World, z: &Measurements) -> Option<State> {
    let fit = fit_pose_and_scale(
        &world.calibrated_rig,
        world.gaze,
        &world.gripper.e_g(),
        &z.leds,
    )
    .ok()?;
    Some(State {
        w_h_e: fit.w_h_e,
        velocity: Screw::ZERO,
        b_h_w: z.b_h_e? * fit.w_h_e.inverse(),
        k1: fit.k1,
        verge: 0.0,
        focal: 0.0,
    })
}
