"""A ROS 2 client in rmw_zenoh's format (Zenoh plus rosbags), independent of
vservo, driving the sim of `vservo robot` through its ROS 2 topics alone. It
reads a frame; lights two LEDs, turns the head and sends a twist stamped with
that frame; and checks that the next frame shows each. A replayed twist and
bytes that are no message move nothing, and the robot goes on after them.

usage: robot_client.py ZENOH_ENDPOINT DOMAIN
Prints a JSON summary.
"""

import json
import os
import sys
import threading
import time

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

endpoint, domain = sys.argv[1], sys.argv[2]
jazzy = get_typestore(Stores.ROS2_JAZZY)
T = jazzy.types
NS = "/robot"
LEDS = [f"led_{i}" for i in range(1, 7)]

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)


def key(topic, ty):
    pkg, _, name = ty.split("/")
    return f"{domain}/{NS.strip('/')}/{topic}/{pkg}::msg::dds_::{name}_/{jazzy.hash_rihs01(ty)}"


OUT = {
    "camera/left/image_raw": "sensor_msgs/msg/Image",
    "camera/right/image_raw": "sensor_msgs/msg/Image",
    "joint_states": "sensor_msgs/msg/JointState",
    "gripper/led_states": "sensor_msgs/msg/JointState",
    "sim/ground_truth": "std_msgs/msg/String",
}
IN = {
    "arm/cmd_twist": "geometry_msgs/msg/TwistStamped",
    "head/command": "sensor_msgs/msg/JointState",
    "gripper/led_command": "sensor_msgs/msg/JointState",
}

lock = threading.Lock()
frames = {}  # stamp (sec, nanosec) -> {topic: message}
problems = []


def stamp_of(topic, m):
    if topic == "sim/ground_truth":
        t = json.loads(m.data)["t"]
        sec = int(t // 1)
        return (sec, min(int(round((t - sec) * 1e9)), 999_999_999))
    return (m.header.stamp.sec, m.header.stamp.nanosec)


def listener(topic, ty):
    def on(sample):
        try:
            m = jazzy.deserialize_cdr(sample.payload.to_bytes(), ty)
        except Exception as e:  # a message of the robot's that is no Jazzy type
            problems.append(f"{topic}: {e}")
            return
        with lock:
            frames.setdefault(stamp_of(topic, m), {})[topic] = m

    return on


subs = [session.declare_subscriber(key(t, ty), listener(t, ty)) for t, ty in OUT.items()]
pubs = {t: session.declare_publisher(key(t, ty)) for t, ty in IN.items()}


def whole_after(after, timeout):
    """The first whole frame stamped after `after`, or None."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        with lock:
            ready = sorted(s for s, f in frames.items() if s > after and len(f) == len(OUT))
        if ready:
            return ready[0], frames[ready[0]]
        time.sleep(0.01)
    return None


def time_msg(stamp):
    return T["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1])


def header(stamp, frame_id=""):
    return T["std_msgs/msg/Header"](stamp=time_msg(stamp), frame_id=frame_id)


def joints(stamp, names, positions):
    return T["sensor_msgs/msg/JointState"](
        header=header(stamp),
        name=names,
        position=np.array(positions, dtype=np.float64),
        velocity=np.array([], dtype=np.float64),
        effort=np.array([], dtype=np.float64),
    )


def twist(stamp, vx):
    v3 = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/TwistStamped"](
        header=header(stamp, "E"),
        twist=T["geometry_msgs/msg/Twist"](linear=v3(x=vx, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.0)),
    )


def put(topic, m):
    pubs[topic].put(bytes(jazzy.serialize_cdr(m, IN[topic])))


def state(frame):
    j = frame["joint_states"]
    pos = dict(zip(j.name, j.position.tolist()))
    leds = dict(zip(frame["gripper/led_states"].name, frame["gripper/led_states"].position.tolist()))
    truth = json.loads(frame["sim/ground_truth"].data)
    image = frame["camera/left/image_raw"]
    return {
        "head": [pos["head_pan"], pos["head_tilt"]],
        "arm": [pos[f"joint{i}"] for i in range(1, 7)],
        "lit": [leds[n] > 0.5 for n in LEDS],
        "truth_frame": truth["frame"],
        "t": truth["t"],
        "w_p_e": [truth["w_h_e"]["position"][k] for k in "xyz"],
        "image": [image.encoding, image.width, image.height, image.step, len(image.data)],
        "right_image": [frame["camera/right/image_raw"].width, frame["camera/right/image_raw"].height],
    }


summary = {"problems": problems}
time.sleep(0.5)
first = whole_after((-1, 0), 10)
if first is None:
    print(json.dumps({"error": "no whole frame from the robot in 10 s"}), flush=True)
    os._exit(1)
s0, f0 = first
summary["before"] = state(f0)
lit = [True, False, True, False, False, False]
gaze = [summary["before"]["head"][0] + 0.05, summary["before"]["head"][1] - 0.02]
put("gripper/led_command", joints(s0, LEDS, [1.0 if x else 0.0 for x in lit]))
put("head/command", joints(s0, ["head_pan", "head_tilt"], gaze))
put("arm/cmd_twist", twist(s0, 0.02))
nxt = whole_after(s0, 10)
if nxt is None:
    print(json.dumps({"error": "the robot took no step on a twist stamped with its frame"}), flush=True)
    os._exit(1)
s1, f1 = nxt
summary["after"] = state(f1)
summary["asked"] = {"lit": lit, "head": gaze, "v": 0.02}

# A replay of the old twist, and bytes that are no TwistStamped: no step.
put("arm/cmd_twist", twist(s0, 0.5))
pubs["arm/cmd_twist"].put(b"\x00\x01\x00\x00garbage")
summary["stepped_on_replay_or_garbage"] = whole_after(s1, 1.5) is not None
# The robot goes on: a valid twist steps it.
put("arm/cmd_twist", twist(s1, 0.0))
summary["stepped_after"] = whole_after(s1, 10) is not None

replies = session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=5)
summary["tokens"] = [str(r.ok.key_expr) for r in replies if r.ok is not None]
print(json.dumps(summary), flush=True)
os._exit(0)
