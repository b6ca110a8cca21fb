#!/usr/bin/env python3
"""Send vehicle telemetry to swarmloc's --mavlink-in with pymavlink, as autopilots would.

Usage: send.py PORT, then JSON lines on stdin. The first line declares the vehicles:
{"vehicles": [{"sysid": N, "boot": UNIX_S, "now": UNIX_S}]}: each sends a SYSTEM_TIME saying that
its boot time `now - boot` is Unix time `now`. Each further line {"samples": [{"sysid", "t", "vn",
"ve", "vd", "alt_amsl"}]} (Unix s, NED m/s, m or null) sends per sample an ALTITUDE (µs since boot,
when alt_amsl is given) and a LOCAL_POSITION_NED (ms since boot, NED velocity), in the order
given, and answers {"sent": N} on stdout. Used by tests/server_mavlink.rs.
"""
import json
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

port = int(sys.argv[1])
links = {}
boots = {}
decl = json.loads(sys.stdin.readline())
for v in decl["vehicles"]:
    sid = v["sysid"]
    links[sid] = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=sid, source_component=1, dialect="common")
    boots[sid] = v["boot"]
    links[sid].mav.system_time_send(int(round(v["now"] * 1e6)), int(round((v["now"] - v["boot"]) * 1000)))
print(json.dumps({"sent": len(links)}), flush=True)
for line in sys.stdin:
    if not line.strip():
        continue
    sent = 0
    for s in json.loads(line)["samples"]:
        m = links[s["sysid"]].mav
        ms = int(round((s["t"] - boots[s["sysid"]]) * 1000))
        if s["alt_amsl"] is not None:
            m.altitude_send(ms * 1000, s["alt_amsl"], s["alt_amsl"], 0.0, 0.0, 0.0, 0.0)
            sent += 1
        m.local_position_ned_send(ms, 0.0, 0.0, 0.0, s["vn"], s["ve"], s["vd"])
        sent += 1
        if sent % 50 == 0:
            time.sleep(0.01)
    print(json.dumps({"sent": sent}), flush=True)
