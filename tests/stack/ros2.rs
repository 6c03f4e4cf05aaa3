//! ROS 2's view: `vservo up --ros2` read live by a client in rmw_zenoh's
//! format (Python Zenoh plus rosbags), and `vservo bag` read by rosbags and
//! mcap-ros2-support, each value checked against vservo's own messages.

use serde_json::Value;

use crate::common::{Up, free_port, python, run_embedded, strings, vservo};

const TOPICS: [(&str, &str); 8] = [
    ("tf", "tf2_msgs/msg/TFMessage"),
    ("camera/left/image_raw", "sensor_msgs/msg/Image"),
    ("camera/left/camera_info", "sensor_msgs/msg/CameraInfo"),
    ("camera/right/image_raw", "sensor_msgs/msg/Image"),
    ("camera/right/camera_info", "sensor_msgs/msg/CameraInfo"),
    ("joint_states", "sensor_msgs/msg/JointState"),
    ("estimate", "geometry_msgs/msg/PoseWithCovarianceStamped"),
    ("screw", "geometry_msgs/msg/TwistStamped"),
];

/// Messages per frame: `/tf` from ground truth, an image and an estimate;
/// `joint_states` from the encoders and the head.
fn per_frame(leaf: &str) -> u64 {
    match leaf {
        "tf" => 3,
        "joint_states" => 2,
        _ => 1,
    }
}

fn script(name: &str) -> String {
    format!("{}/tests/stack/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn summary(out: std::process::Output) -> Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the client's JSON summary")
}

#[test]
fn a_live_task_reads_as_ros2_topics_in_rmw_zenohs_format() {
    let _cores = crate::common::shared();
    let zenoh = format!("tcp/127.0.0.1:{}", free_port());
    let up = Up::start(&[
        "--listen",
        &zenoh,
        "--http",
        "127.0.0.1:0",
        "--ros2",
        "--ros-domain",
        "7",
    ]);
    assert!(up.log().contains("ROS 2 topics (rmw_zenoh) in domain 7"));
    let out = python()
        .args([&script("ros2_live.py"), &zenoh, &up.url(""), "7"])
        .output()
        .unwrap();
    let s = summary(out);
    let task = s["task"].as_str().unwrap();
    assert!(s["bad"].as_array().unwrap().is_empty(), "{}", s["bad"]);
    let frames = s["own"]["sim/kinematics"].as_u64().unwrap();
    assert!(frames > 100, "{s}");
    let tokens = strings(&s["tokens"]);
    assert!(
        tokens.iter().any(|t| t.ends_with("/NN/%/%vservo/bridge")),
        "no node token: {tokens:?}"
    );
    for (leaf, ty) in TOPICS {
        let topic = format!("/vservo/{task}/{leaf}");
        let t = &s["topics"][&topic];
        assert_eq!(t["type"], ty, "{topic}: {s}");
        // Keep-all: nothing is dropped to a slow reader.
        let per_frame = per_frame(leaf);
        assert_eq!(
            t["count"].as_u64(),
            Some(per_frame * frames),
            "{topic} of {frames} frames"
        );
        let (package, name) = ty.split_once("/msg/").unwrap();
        let token = format!(
            "%vservo%{task}%{}/{package}::msg::dds_::{name}_/RIHS01_",
            leaf.replace('/', "%")
        );
        assert!(
            tokens.iter().any(|t| t.contains(&token)),
            "no token for {topic}: {tokens:?}"
        );
    }
    for what in [
        "estimate",
        "screw",
        "joints",
        "head",
        "image",
        "camera_info",
    ] {
        assert_eq!(
            s["compared"][what].as_u64(),
            Some(frames),
            "{what}: {}",
            s["compared"]
        );
    }
}

#[test]
fn a_recording_becomes_a_ros2_bag_that_rosbags_and_mcap_ros2_decode() {
    let _cores = crate::common::shared();
    let dir = std::env::temp_dir().join(format!("vservo-bag-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let recording = dir.join("task.mcap");
    let result = run_embedded(&["--seed", "2", "--record", recording.to_str().unwrap()]);
    let bag = dir.join("task.ros2.mcap");
    let (ok, out, err) = vservo(&["bag", recording.to_str().unwrap(), "--json"]);
    assert!(ok, "{err}");
    let written: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(written["path"], bag.to_str().unwrap());
    assert_eq!(written["task_id"], result["id"]);
    // The bag never takes the recording's place.
    let (ok, _, err) = vservo(&[
        "bag",
        recording.to_str().unwrap(),
        "--out",
        recording.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("would overwrite its recording"),
        "{err}"
    );

    let out = python()
        .args([
            &script("ros2_bag.py"),
            recording.to_str().unwrap(),
            bag.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let s = summary(out);
    assert!(s["hash_mismatch"].as_array().unwrap().is_empty(), "{s}");
    assert!(s["value_mismatch"].as_array().unwrap().is_empty(), "{s}");
    let frames = s["topics"]["/estimate"]["count"].as_u64().unwrap();
    assert!(frames > 100, "{s}");
    let mut total = 0;
    for (leaf, ty) in TOPICS {
        let t = &s["topics"][format!("/{leaf}")];
        assert_eq!(t["type"], ty, "{leaf}: {s}");
        let per_frame = per_frame(leaf);
        assert_eq!(t["count"].as_u64(), Some(per_frame * frames), "{leaf}: {s}");
        total += per_frame * frames;
    }
    // The robot's URDF, once, latched as rosbag2 records robot_description.
    let description = &s["topics"]["/robot_description"];
    assert_eq!(description["type"], "std_msgs/msg/String", "{s}");
    assert_eq!(description["count"], 1);
    assert_eq!(description["durability"], "transient_local");
    assert_eq!(s["robot_description"]["xml"], true);
    // 2 head, 6 arm, mount, 2 cameras, flange, grasp.
    assert_eq!(s["robot_description"]["joints"], 13);
    total += 1;
    assert_eq!(written["messages"].as_u64(), Some(total));
    assert_eq!(s["rosbags_decoded"].as_u64(), Some(total));
    assert_eq!(s["mcap_ros2_decoded"].as_u64(), Some(total));
    // Every frame's value compared, each kind of it.
    for (what, per_frame) in [
        ("estimate position", 1),
        ("estimate orientation", 1),
        ("estimate covariance", 1),
        ("screw linear", 1),
        ("screw angular", 1),
        ("joints", 1),
        ("head", 1),
        ("image pixels", 1),
        ("camera_info", 2),
        ("tf E", 1),
    ] {
        assert_eq!(
            s["compared"][what].as_u64(),
            Some(per_frame * frames),
            "{what}: {}",
            s["compared"]
        );
    }
    let frames_seen: Vec<&str> = s["tf_frames"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    assert_eq!(
        frames_seen,
        [
            "B",
            "B_estimated",
            "C",
            "E",
            "E_estimated",
            "G",
            "L",
            "O",
            "R"
        ]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
