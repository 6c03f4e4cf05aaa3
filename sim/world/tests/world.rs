//! The world's models: errors enter only as true-versus-nominal differences.

use nalgebra::Vector3;
use vservo_geometry::Screw;
use vservo_schemas::{CameraSide, Preset, Scenario};
use vservo_sim::{FRAME_DT_S, Puma560, World};

fn perfect() -> Scenario {
    let mut s = Preset::Table1.scenario();
    s.hand_eye_error = Default::default();
    s.kinematic_error = Default::default();
    s.camera_error = Default::default();
    s
}

#[test]
fn without_scenario_errors_the_believed_models_are_the_true_ones() {
    let mut world = World::new(&perfect(), 1).unwrap();
    assert_eq!(world.true_arm, Puma560::nominal());
    assert_eq!(world.controller.model, world.true_arm);
    assert_eq!(world.calibrated_rig, world.true_rig);
    assert_eq!(world.b_h_w_prior, world.b_h_w);
    let q = world.encoders();
    assert_eq!(q, world.q);
    let w_h_e = world.b_h_w_prior.inverse() * world.kinematic_pose(&q);
    assert!((w_h_e.translation.vector - world.w_h_e().translation.vector).norm() < 1e-12);
}

#[test]
fn the_start_pose_is_the_scenario_initial_error() {
    let s = Preset::Table1.scenario();
    let world = World::new(&s, 1).unwrap();
    let o_h_g = world.target.w_h_o().inverse() * world.w_h_g();
    let t = Vector3::from(s.initial_error.translation_m);
    assert!((o_h_g.translation.vector - t).norm() < 1e-9);
    assert!(
        (o_h_g.rotation.scaled_axis() - Vector3::from(s.initial_error.rotation_rad)).norm() < 1e-9
    );
}

#[test]
fn kinematic_and_hand_eye_errors_show_only_through_the_models() {
    let s = Preset::Table1.scenario();
    let mut world = World::new(&s, 1).unwrap();
    let q = world.encoders();
    // What the rest of the system would believe: nominal FK through the prior hand-eye.
    let believed = world.b_h_w_prior.inverse() * world.kinematic_pose(&q);
    let truth = world.w_h_e();
    let dt = (believed.translation.vector - truth.translation.vector).norm();
    assert!(
        dt > 0.005 && dt < 0.1,
        "a few cm of error from 0.02 rad joint offsets and the hand-eye prior: {dt}"
    );
    // The nominal model read through the true hand-eye differs only by the joint offsets.
    let mut q_shifted = world.q;
    for (qi, e) in q_shifted.iter_mut().zip(s.kinematic_error.joint_offset_rad) {
        *qi -= e;
    }
    let shifted = world.b_h_w.inverse() * world.kinematic_pose(&q_shifted);
    assert!((shifted.translation.vector - truth.translation.vector).norm() < 1e-12);
}

#[test]
fn the_arm_follows_a_tool_screw_frame_by_frame() {
    let mut world = World::new(&perfect(), 1).unwrap();
    let start = world.w_h_e();
    // 20 mm/s along the tool's z for 25 frames (1 s).
    let screw = Screw::new(Vector3::zeros(), Vector3::new(0.0, 0.0, 0.02));
    for _ in 0..25 {
        let report = world.step(&screw);
        assert!(!report.saturated());
        assert_eq!(report.substeps, 20, "500 Hz between 25 Hz frames");
    }
    assert!((world.t - 25.0 * FRAME_DT_S).abs() < 1e-12);
    let moved = start.inverse() * world.w_h_e();
    assert!((moved.translation.vector - Vector3::new(0.0, 0.0, 0.02)).norm() < 1e-5);
}

#[test]
fn encoder_noise_follows_the_scenario_and_the_seed() {
    let mut s = perfect();
    s.noise.joint_sigma_rad = 0.001;
    let mut a = World::new(&s, 2).unwrap();
    let mut b = World::new(&s, 2).unwrap();
    let mut sq = 0.0;
    for _ in 0..500 {
        let (qa, qb) = (a.encoders(), b.encoders());
        assert_eq!(qa, qb, "same seed, same readings");
        sq += qa
            .iter()
            .zip(&a.q)
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>();
    }
    let sd = (sq / 3000.0).sqrt();
    assert!((sd - 0.001).abs() < 0.0001, "{sd}");
}

#[test]
fn camera_errors_move_only_the_calibrated_model() {
    let mut s = perfect();
    s.camera_error.baseline_scale = 1.5;
    s.camera_error.verge_offset_rad = 0.05;
    let world = World::new(&s, 1).unwrap();
    let clean = World::new(&perfect(), 1).unwrap();
    assert_eq!(world.true_rig, clean.true_rig);
    assert!(
        (world.calibrated_rig.half_baseline - 1.5 * world.true_rig.half_baseline).abs() < 1e-15
    );
    // What is rendered depends only on the true rig.
    for side in [CameraSide::Left, CameraSide::Right] {
        assert_eq!(world.led_truth(side), clean.led_truth(side));
    }
}

#[test]
fn a_start_pose_that_contradicts_the_visibility_flag_is_refused() {
    let mut s = Preset::Table1.scenario();
    s.gripper_visible_at_start = false;
    let err = World::new(&s, 1).err().expect("refused").to_string();
    assert!(err.contains("gripper_visible_at_start"), "{err}");
}
