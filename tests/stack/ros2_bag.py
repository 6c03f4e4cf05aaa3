"""Reads a vservo ROS 2 bag as ROS 2 tools do, independently of vservo.

rosbags opens the bag with the types its own schemas define (an empty
typestore), and their RIHS01 hashes must equal ROS 2 Jazzy's; mcap-ros2-support
decodes every message too. The values must be those of the recording the bag
came from, read with the mcap package. Prints a JSON summary.

usage: ros2_bag.py RECORDING.mcap BAG.mcap
"""

import json
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

recording, bag = Path(sys.argv[1]), Path(sys.argv[2])
jazzy = get_typestore(Stores.ROS2_JAZZY)

# The recording's own JSON messages, by kind and frame.
truth = {"estimate": {}, "screw": {}, "kinematics": {}, "image": {}, "truth": {}}
spec = None
# The recording's JSON messages compared, by the key's ending.
JSON_KINDS = {
    "truth": "/sim/truth",
    "estimate": "/fusion/estimate",
    "screw": "/control/screw",
    "kinematics": "/sim/kinematics",
}
with open(recording, "rb") as f:
    for _, channel, message in make_reader(f).iter_messages():
        key = channel.topic
        if key.endswith("/task"):
            spec = json.loads(message.data)
        elif kind := next((k for k, suffix in JSON_KINDS.items() if key.endswith(suffix)), None):
            m = json.loads(message.data)
            truth[kind][round(m["t"], 6)] = m
        elif key.endswith("/sim/image/left"):
            # vservo.Image: u32 header length, JSON header, RGB bytes.
            n = int.from_bytes(message.data[:4], "little")
            header = json.loads(message.data[4 : 4 + n])
            truth["image"][round(header["t"], 6)] = (header, message.data[4 + n :])

# rosbags: a store holding only what the bag's schemas define.
store = get_typestore(Stores.EMPTY)
summary = {"topics": {}, "hash_mismatch": [], "value_mismatch": [], "compared": {}}
with AnyReader([bag]) as reader:
    for c in reader.connections:
        sections = c.msgdef.data.split("=" * 80 + "\n")
        types = dict(get_types_from_msg(sections[0], c.msgtype))
        for section in sections[1:]:
            head, text = section.split("\n", 1)
            name = head.removeprefix("MSG: ").strip()
            pkg, base = name.split("/")
            types.update(get_types_from_msg(text, f"{pkg}/msg/{base}"))
        store.register(types)
        summary["topics"][c.topic] = {"type": c.msgtype, "count": c.msgcount}
        qos = c.ext.offered_qos_profiles
        if qos:
            summary["topics"][c.topic]["durability"] = qos[0].durability.name.lower()
    for c in reader.connections:
        if store.hash_rihs01(c.msgtype) != jazzy.hash_rihs01(c.msgtype):
            summary["hash_mismatch"].append(c.msgtype)

    def differ(what, a, b):
        if a != b and len(summary["value_mismatch"]) < 20:
            summary["value_mismatch"].append(f"{what}: {a} != {b}")
        summary["compared"][what] = summary["compared"].get(what, 0) + 1

    head = spec["scenario"]["head"]
    focal = head["focal_px"]

    decoded = 0
    frames = set()
    for c, _, raw in reader.messages():
        m = store.deserialize_cdr(raw, c.msgtype)
        decoded += 1
        t = round(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, 6) if hasattr(m, "header") else None
        if c.topic == "/estimate" and t in truth["estimate"]:
            w = truth["estimate"][t]["w_h_e"]
            p, q = m.pose.pose.position, m.pose.pose.orientation
            differ("estimate position", [p.x, p.y, p.z], [w["position"][k] for k in "xyz"])
            differ("estimate orientation", [q.x, q.y, q.z, q.w], [w["orientation"][k] for k in "xyzw"])
            cov = truth["estimate"][t]["covariance"]
            if len(cov) == 21 * 21:
                differ("estimate covariance", list(m.pose.covariance), [cov[21 * r + k] for r in range(6) for k in range(6)])
        elif c.topic == "/screw" and t in truth["screw"]:
            s = truth["screw"][t]["e_screw"]
            differ("screw linear", [m.twist.linear.x, m.twist.linear.y, m.twist.linear.z], s["v"])
            differ("screw angular", [m.twist.angular.x, m.twist.angular.y, m.twist.angular.z], s["omega"])
        elif c.topic == "/joint_states" and list(m.name) == ["head_pan", "head_tilt"]:
            if t in truth["image"]:
                differ("head", list(m.position), truth["image"][t][0]["gaze"])
        elif c.topic == "/joint_states" and t in truth["kinematics"]:
            differ("joints", list(m.position), truth["kinematics"][t]["encoders_rad"])
            differ("joint names", list(m.name), [f"joint{i}" for i in range(1, 7)])
        elif c.topic == "/camera/left/image_raw" and t in truth["image"]:
            header, rgb = truth["image"][t]
            differ("image size", [m.width, m.height, m.step, m.encoding], [header["width"], header["height"], 3 * header["width"], "rgb8"])
            differ("image pixels", bytes(m.data) == rgb, True)
        elif c.topic in ("/camera/left/camera_info", "/camera/right/camera_info"):
            # The true camera of the task's head: centred, focal_px.
            differ("camera_info", [m.width, m.height, list(m.k)], [384, 288, [focal, 0, 191.5, 0, focal, 143.5, 0, 0, 1]])
        elif c.topic == "/robot_description":
            summary["robot_description"] = {"joints": m.data.count("<joint "), "xml": m.data.startswith("<?xml")}
        elif c.topic == "/tf":
            for tr in m.transforms:
                frames.add(tr.child_frame_id)
                stamp = round(tr.header.stamp.sec + tr.header.stamp.nanosec * 1e-9, 6)
                g = truth["truth"].get(stamp)
                if tr.child_frame_id == "E" and g is not None:
                    p, q = tr.transform.translation, tr.transform.rotation
                    w = g["w_h_e"]
                    differ("tf E", [tr.header.frame_id, p.x, p.y, p.z, q.x, q.y, q.z, q.w],
                           ["W"] + [w["position"][k] for k in "xyz"] + [w["orientation"][k] for k in "xyzw"])
    summary["rosbags_decoded"] = decoded
    summary["tf_frames"] = sorted(frames)

with open(bag, "rb") as f:
    n = 0
    for _schema, _channel, _message, ros_msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        n += 1
    summary["mcap_ros2_decoded"] = n

print(json.dumps(summary))
