"""An outside Zenoh peer that replays a running task's commands.

It subscribes to every screw, gaze and status of the task, and puts each one
again, unchanged, a few frames later and over and over, as a recorder of the
link would. Usage: replay.py ENDPOINT TASK_ID SECONDS. Prints how many it put.
"""
import sys
import threading
import time

import zenoh

endpoint, task, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
seen = []
lock = threading.Lock()


def keep(sample):
    with lock:
        seen.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))


subs = [
    session.declare_subscriber(f"vservo/{task}/{k}", keep)
    for k in ("control/screw", "control/head", "status")
]
put = 0
until = time.time() + seconds
while time.time() < until:
    with lock:
        old = list(seen[:-6])  # a few frames behind the newest
    for key, payload in old[-30:]:
        session.put(key, payload)
        put += 1
    time.sleep(0.005)
print(put)
session.close()
