#!/usr/bin/env python3
"""Receive swarmloc's MAVLink stream with pymavlink and print what arrived as JSON.

Usage: receive.py PORT [IDLE_S] [MAX_S]. Listens on udpin:127.0.0.1:PORT (as a ground-station
tool would), prints "ready" on stderr once bound, and exits IDLE_S seconds after the last
GPS_INPUT (once one arrived) or after MAX_S. Stdout: one JSON array, one object per message
(name, id, source system and component, the receive time, the message's fields).
Used by tests/server_mavlink.rs; the checks are there.
"""
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

port = int(sys.argv[1])
idle_s = float(sys.argv[2]) if len(sys.argv) > 2 else 3.0
max_s = float(sys.argv[3]) if len(sys.argv) > 3 else 90.0

conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common", source_system=254)
print("ready", file=sys.stderr, flush=True)
out = []
start = time.time()
last_fix = None
bad = 0
while True:
    now = time.time()
    if now - start > max_s or (last_fix is not None and now - last_fix > idle_s):
        break
    m = conn.recv_match(blocking=True, timeout=0.2)
    if m is None:
        continue
    if m.get_type() == "BAD_DATA":
        bad += 1
        continue
    d = m.to_dict()
    fields = {}
    for k, v in d.items():
        if k == "mavpackettype":
            continue
        if isinstance(v, float) and not math.isfinite(v):
            v = None if math.isnan(v) else str(v)
        elif isinstance(v, list):
            v = [None if isinstance(x, float) and math.isnan(x) else x for x in v]
        fields[k] = v
    out.append({
        "name": m.get_type(),
        "id": m.get_msgId(),
        "sysid": m.get_srcSystem(),
        "compid": m.get_srcComponent(),
        "rx": now,
        "fields": fields,
    })
    if m.get_type() == "GPS_INPUT":
        last_fix = time.time()
json.dump({"messages": out, "bad_data": bad, "pymavlink": mavutil.mavlink.WIRE_PROTOCOL_VERSION}, sys.stdout)
