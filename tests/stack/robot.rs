//! The robot behind ROS 2: `vservo robot` (the sim, speaking only the robot's
//! ROS 2 topics) in a process of its own, driven by an independent ROS 2
//! client and by `vservo up --robot ros2` through a whole task.

use std::time::Duration;

use serde_json::{Value, json};

use crate::common::{
    Robot, Up, free_port, post_task, python, reach, run_embedded, strings, wait_task,
};

fn f(v: &Value, field: &str) -> f64 {
    v[field]
        .as_f64()
        .unwrap_or_else(|| panic!("{field} in {v}"))
}

#[test]
fn a_ros2_client_drives_the_sim_robot_by_its_topics_alone() {
    let _cores = crate::common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let _robot = Robot::start(&["--listen", &zenoh, "--ros-domain", "12", "--seed", "3"]);
    let script = format!("{}/tests/stack/robot_client.py", env!("CARGO_MANIFEST_DIR"));
    let out = python().args([&script, &zenoh, "12"]).output().unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let s: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(s["problems"].as_array().unwrap().is_empty(), "{s}");
    let (before, after, asked) = (&s["before"], &s["after"], &s["asked"]);
    // One frame later, stamped 40 ms on, with what was asked.
    assert_eq!(
        after["truth_frame"].as_u64(),
        before["truth_frame"].as_u64().map(|n| n + 1)
    );
    assert!((f(after, "t") - f(before, "t") - 0.04).abs() < 1e-9, "{s}");
    assert_eq!(after["lit"], asked["lit"]);
    for k in 0..2 {
        let (got, want) = (
            after["head"][k].as_f64().unwrap(),
            asked["head"][k].as_f64().unwrap(),
        );
        assert!((got - want).abs() < 1e-12, "head {k}: {got} for {want}");
    }
    // The twist moved E by v·dt (0.8 mm), within the robot's own
    // controller's tracking, and the encoders saw the arm move.
    let moved: f64 = (0..3)
        .map(|k| {
            (after["w_p_e"][k].as_f64().unwrap() - before["w_p_e"][k].as_f64().unwrap()).powi(2)
        })
        .sum::<f64>()
        .sqrt();
    let expected = f(asked, "v") * 0.04;
    assert!(
        (moved - expected).abs() < 0.1 * expected,
        "moved {moved} m for {expected}"
    );
    assert_ne!(after["arm"], before["arm"]);
    for frame in [before, after] {
        assert_eq!(
            frame["image"],
            json!(["rgb8", 384, 288, 1152, 384 * 288 * 3])
        );
        assert_eq!(frame["right_image"], json!([384, 288]));
    }
    assert_eq!(s["stepped_on_replay_or_garbage"], false, "{s}");
    assert_eq!(
        s["stepped_after"], true,
        "the robot stopped after the garbage"
    );
    // The graph as `ros2 topic list` reads it: the sim node and its publishers and subscriptions.
    let tokens = strings(&s["tokens"]);
    assert!(
        tokens.iter().any(|t| t.ends_with("/NN/%/%robot/sim")),
        "{tokens:?}"
    );
    for (kind, topic) in [
        (
            "MP",
            "%robot%camera%left%image_raw/sensor_msgs::msg::dds_::Image_",
        ),
        (
            "MP",
            "%robot%joint_states/sensor_msgs::msg::dds_::JointState_",
        ),
        (
            "MP",
            "%robot%gripper%led_states/sensor_msgs::msg::dds_::JointState_",
        ),
        (
            "MS",
            "%robot%arm%cmd_twist/geometry_msgs::msg::dds_::TwistStamped_",
        ),
        (
            "MS",
            "%robot%head%command/sensor_msgs::msg::dds_::JointState_",
        ),
    ] {
        let wanted = format!("/{kind}/%/%robot/sim/{topic}/RIHS01_");
        assert!(
            tokens.iter().any(|t| t.contains(&wanted)),
            "no {wanted} in {tokens:?}"
        );
    }
}

#[test]
fn a_whole_task_runs_with_the_sim_behind_ros2_and_fails_loudly_without_it() {
    let _cores = crate::common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let up = Up::start(&[
        "--listen",
        &zenoh,
        "--http",
        "127.0.0.1:0",
        "--robot",
        "ros2",
        "--ros-domain",
        "13",
    ]);
    assert!(
        up.log()
            .contains("the robot is the ROS 2 robot on /robot in domain 13 (not the sim)"),
        "{}",
        up.log()
    );
    let robot = Robot::start(&["--connect", &zenoh, "--ros-domain", "13", "--seed", "1"]);
    let id = post_task(&up, &json!({"seed": 1}));
    reach(&up, &id, 20);
    let ros = wait_task(&up, &id, Duration::from_secs(120));
    // The embedded stack on the same world: the same pipeline with the sim
    // in-process. The bridge adds a frame per capture, so the runs are
    // close rather than equal.
    let embedded = run_embedded(&["--seed", "1"]);
    assert_eq!(ros["state"], "converged", "{ros}");
    assert_eq!(embedded["state"], "converged", "{embedded}");
    for (field, tolerance) in [
        ("true_e_t_mm", 0.5),
        ("true_e_theta_rad", 0.005),
        ("k1", 0.01),
        ("sim_time_s", 1.0),
    ] {
        let (a, b) = (f(&ros, field), f(&embedded, field));
        assert!(
            (a - b).abs() < tolerance,
            "{field}: {a} over ROS 2, {b} embedded"
        );
    }
    assert_eq!(ros["measured_by"], "stereo");
    // Without its robot a task fails, and says why.
    drop(robot);
    let id = post_task(&up, &json!({"seed": 1}));
    let lost = wait_task(&up, &id, Duration::from_secs(60));
    assert_eq!(lost["state"], "failed", "{lost}");
    let error = lost["error"].as_str().unwrap();
    assert!(
        error.contains("the robot on /robot (ROS 2 domain 13) published no whole frame"),
        "{error}"
    );
}
