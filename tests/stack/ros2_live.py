"""A ROS 2 client in rmw_zenoh's format (Zenoh plus rosbags), independent of
vservo: it starts a task over HTTP, reads its topics on `<domain>/**` and the
graph's liveliness tokens, and checks every sample against ROS 2 Jazzy's
types and against vservo's own JSON messages of the same frame.

usage: ros2_live.py ZENOH_ENDPOINT HTTP_BASE DOMAIN
Prints a JSON summary.
"""

import json
import os
import sys
import threading
import time
import urllib.request

import zenoh
from rosbags.typesys import Stores, get_typestore
from zenoh.ext import Int64, z_deserialize

endpoint, http, domain = sys.argv[1], sys.argv[2], sys.argv[3]
jazzy = get_typestore(Stores.ROS2_JAZZY)

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)

lock = threading.Lock()
ros, own, done = [], {}, threading.Event()


def on_ros(sample):
    attachment = sample.attachment
    with lock:
        ros.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))


def on_own(sample):
    key = str(sample.key_expr)
    with lock:
        own.setdefault(key.split("/", 2)[2], []).append(sample.payload.to_bytes())
    if key.endswith("/result"):
        done.set()


subs = [
    session.declare_subscriber(f"{domain}/**", on_ros),
    session.declare_subscriber("vservo/**", on_own),
]
time.sleep(0.5)
body = json.dumps({"seed": 2, "clock": "lockstep"}).encode()
req = urllib.request.Request(
    f"{http}/api/v1/tasks", data=body, method="POST", headers={"content-type": "application/json"}
)
try:
    task = json.loads(urllib.request.urlopen(req, timeout=30).read())["id"]
except Exception as e:
    print(f"starting the task: {e}", file=sys.stderr, flush=True)
    os._exit(1)

# The graph while the task runs: a token per topic, with its type and hash.
tokens = []
deadline = time.time() + 60
while time.time() < deadline and not done.is_set():
    with lock:
        estimates = len(own.get("fusion/estimate", []))
    if estimates >= 5:
        replies = session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=5)
        tokens = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        break
    time.sleep(0.05)
done.wait(180)
time.sleep(1.0)

summary = {"task": task, "tokens": tokens, "topics": {}, "bad": [], "compared": {}}


def bad(what):
    if len(summary["bad"]) < 20:
        summary["bad"].append(what)


def differ(what, a, b):
    summary["compared"][what] = summary["compared"].get(what, 0) + 1
    if a != b:
        bad(f"{what}: {a} != {b}")


def by_time(kind):
    out = {}
    for payload in own.get(kind, []):
        if kind.startswith("sim/image/"):
            n = int.from_bytes(payload[:4], "little")
            header = json.loads(payload[4 : 4 + n])
            out[round(header["t"], 6)] = (header, payload[4 + n :])
        else:
            m = json.loads(payload)
            out[round(m["t"], 6)] = m
    return out


estimates, screws = by_time("fusion/estimate"), by_time("control/screw")
FOCAL = json.loads(own["task"][0])["scenario"]["head"]["focal_px"]
kinematics, images = by_time("sim/kinematics"), by_time("sim/image/left")
last_sequence = {}
for key, payload, attachment in ros:
    # <domain>/<topic...>/<pkg>::msg::dds_::<Name>_/<RIHS01 hash>
    parts = key.split("/")
    topic, dds, hash_ = "/" + "/".join(parts[1:-2]), parts[-2], parts[-1]
    pkg, _, _, name = dds.split("::")
    ty = f"{pkg}/msg/{name.rstrip('_')}"
    entry = summary["topics"].setdefault(topic, {"type": ty, "count": 0})
    entry["count"] += 1
    if hash_ != jazzy.hash_rihs01(ty):
        bad(f"{key}: the hash is not Jazzy's {jazzy.hash_rihs01(ty)}")
    if attachment is None:
        bad(f"{topic}: no attachment")
    else:
        # Zenoh's own deserializer, which refuses bytes left over.
        fields = z_deserialize(tuple[str, Int64, str, Int64, str, bytes], attachment)
        if list(fields[0::2]) != ["sequence_number", "source_timestamp", "source_gid"] or len(fields[5]) != 16:
            bad(f"{topic}: attachment {fields}")
        sequence = int(fields[1])
        if sequence <= last_sequence.get(topic, 0):
            bad(f"{topic}: sequence {sequence} after {last_sequence[topic]}")
        last_sequence[topic] = sequence
    m = jazzy.deserialize_cdr(payload, ty)
    prefix = f"/vservo/{task}/"
    if not topic.startswith(prefix):
        bad(f"{topic} is not under {prefix}")
    leaf = topic[len(prefix) :]
    t = round(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, 6) if hasattr(m, "header") else None
    if leaf == "estimate" and t in estimates:
        w = estimates[t]["w_h_e"]
        p = m.pose.pose.position
        q = m.pose.pose.orientation
        differ("estimate", [p.x, p.y, p.z, q.x, q.y, q.z, q.w],
               [w["position"][k] for k in "xyz"] + [w["orientation"][k] for k in "xyzw"])
    elif leaf == "screw" and t in screws:
        tw, e = m.twist, screws[t]["e_screw"]
        differ("screw", [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z],
               e["v"] + e["omega"])
    elif leaf == "joint_states" and list(m.name) == ["head_pan", "head_tilt"]:
        if t in images:
            differ("head", list(m.position), images[t][0]["gaze"])
    elif leaf == "joint_states" and t in kinematics:
        differ("joints", list(m.position), kinematics[t]["encoders_rad"])
    elif leaf == "camera/left/image_raw" and t in images:
        header, rgb = images[t]
        differ("image", [m.width, m.height, bytes(m.data) == rgb], [header["width"], header["height"], True])
    elif leaf == "camera/left/camera_info" and t in images:
        differ("camera_info", [m.width, m.height, list(m.k)], [384, 288, [FOCAL, 0, 191.5, 0, FOCAL, 143.5, 0, 0, 1]])

summary["own"] = {k: len(v) for k, v in own.items()}
print(json.dumps(summary), flush=True)
# Zenoh's threads would keep the process; nothing is left to flush.
os._exit(0)
