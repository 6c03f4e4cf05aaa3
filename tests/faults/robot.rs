//! Garbage on a ROS 2 robot's topics, both ways, while `vservo up --robot
//! ros2` drives `vservo robot` through a task: each bad message is dropped,
//! neither process stops, and the task ends as without it.

use std::time::{Duration, Instant};

use serde_json::json;
use vservo_schemas::CameraSide;
use vservo_schemas::ros2::msg::{Bytes, Header, Image, JointState, Text, Time};
use vservo_schemas::ros2::robot::{self, RobotTopics};
use vservo_schemas::ros2::{self, RosMessage, rmw};

use crate::common::{Robot, Up, free_port, get, post_task, run_embedded, wait_task, zenoh_to};

const DOMAIN: u32 = 21;

fn cdr<T: RosMessage>(m: &T) -> Vec<u8> {
    let mut out = Vec::new();
    ros2::encode(m, &mut out);
    out
}

#[test]
fn garbage_on_the_robots_ros2_topics_is_dropped_and_the_task_ends_as_without_it() {
    let _cores = crate::common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let domain = DOMAIN.to_string();
    let mut up = Up::start(&[
        "--listen",
        &zenoh,
        "--http",
        "127.0.0.1:0",
        "--robot",
        "ros2",
        "--ros-domain",
        &domain,
    ]);
    let mut robot = Robot::start(&["--connect", &zenoh, "--ros-domain", &domain, "--seed", "1"]);
    let topics = RobotTopics::new("/robot").unwrap();
    let key = |topic: String, ty: &str| rmw::data_key(DOMAIN, &topic, ty);
    let stamp = Time { sec: 1, nanosec: 0 };
    let header = Header {
        stamp,
        frame_id: "left".into(),
    };
    let small = Image {
        header: header.clone(),
        height: 2,
        width: 2,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: 6,
        data: Bytes(vec![255; 12]),
    };
    let lying = Image {
        step: 3 * 384,
        width: 384,
        height: 288,
        data: Bytes(vec![0; 10]),
        ..small.clone()
    };
    let mut nan_joints = robot::leds(stamp, &[true; 6]);
    nan_joints.name = [
        "joint1",
        "joint2",
        "joint3",
        "joint4",
        "joint5",
        "joint6",
        "head_pan",
        "head_tilt",
    ]
    .map(String::from)
    .to_vec();
    nan_joints.position = vec![f64::NAN; 8];
    let three_leds = JointState {
        name: vec!["led_1".into(), "led_2".into(), "led_3".into()],
        position: vec![0.0; 3],
        ..robot::leds(stamp, &[false; 6])
    };
    let mut nan_twist = robot::twist_stamped(stamp, &Default::default());
    nan_twist.twist.linear.x = f64::NAN;
    let bad_truth = Text {
        data: r#"{"frame": 1, "t": -5}"#.into(),
    };
    let noise: [&[u8]; 3] = [b"\x00\x01\x00\x00", b"\xff\xff\xff\xffgarbage", b""];
    let mut puts: Vec<(String, Vec<u8>)> = Vec::new();
    let image_ty = Image::TYPE;
    let joints_ty = JointState::TYPE;
    for (topic, ty) in [
        (topics.image(CameraSide::Left), image_ty),
        (topics.image(CameraSide::Right), image_ty),
        (topics.joint_states(), joints_ty),
        (topics.led_states(), joints_ty),
        (topics.ground_truth(), Text::TYPE),
        (topics.cmd_twist(), "geometry_msgs/msg/TwistStamped"),
        (topics.head_command(), joints_ty),
        (topics.led_command(), joints_ty),
    ] {
        for n in noise {
            puts.push((key(topic.clone(), ty), n.to_vec()));
        }
    }
    let twist_ty = "geometry_msgs/msg/TwistStamped";
    for (topic, ty, payload) in [
        (topics.image(CameraSide::Left), image_ty, cdr(&small)),
        (topics.image(CameraSide::Right), image_ty, cdr(&lying)),
        (topics.joint_states(), joints_ty, cdr(&nan_joints)),
        (topics.led_states(), joints_ty, cdr(&three_leds)),
        (topics.ground_truth(), Text::TYPE, cdr(&bad_truth)),
        (topics.cmd_twist(), twist_ty, cdr(&nan_twist)),
        (topics.head_command(), joints_ty, cdr(&nan_joints)),
        (topics.led_command(), joints_ty, cdr(&three_leds)),
    ] {
        puts.push((key(topic, ty), payload));
    }
    let rt = tokio::runtime::Runtime::new().unwrap();
    let session = rt.block_on(zenoh_to(&zenoh));
    let id = post_task(&up, &json!({"seed": 1}));
    // Garbage through the initialisation and the servoing, every 0.2 s.
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut rounds = 0;
    loop {
        let (_, v) = get(&up.url(&format!("/api/v1/tasks/{id}")));
        if !matches!(v["state"].as_str(), Some("queued" | "running")) || Instant::now() > deadline {
            break;
        }
        for (key, payload) in &puts {
            rt.block_on(async {
                session.put(key.as_str(), payload.clone()).await.unwrap();
            });
        }
        rounds += 1;
        std::thread::sleep(Duration::from_millis(200));
    }
    let result = wait_task(&up, &id, Duration::from_secs(10));
    assert!(rounds >= 5, "{rounds} rounds of garbage");
    assert!(up.alive(), "vservo up stopped");
    assert!(robot.alive(), "vservo robot stopped");
    // The garbage reached the robot service, which said why it dropped it.
    let log = up.log();
    for seen in [
        "key=21/robot/camera/left/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_",
        "an image of 2x2 where the calibration's cameras are 384x288",
        "joint_states without finite joint1..joint6, head_pan and head_tilt",
        "a ground truth that does not decode",
    ] {
        assert!(log.contains(seen), "no `{seen}` in the log:\n{log}");
    }
    let embedded = run_embedded(&["--seed", "1"]);
    assert_eq!(result["state"], "converged", "{result}");
    let (a, b) = (
        result["true_e_t_mm"].as_f64().unwrap(),
        embedded["true_e_t_mm"].as_f64().unwrap(),
    );
    assert!(
        (a - b).abs() < 0.5,
        "true e_T {a} mm under garbage, {b} embedded"
    );
}
