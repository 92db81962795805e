#!/usr/bin/env python3
"""An independent PX4 stand-in for the tests, written with pymavlink (PyPI), not with the
Rust `mavlink` crate p2m uses.

On one end of a pty it plays an armed PX4 in OFFBOARD hovering at START (HEARTBEAT 1 Hz,
LOCAL_POSITION_NED and ATTITUDE_QUATERNION 50 Hz, COMMAND_ACK for every command) and decodes
every frame `p2m fly` sends for SECONDS. It checks what PX4 requires of an onboard controller
(px4-offboard.md: MAVLink 2, 1/191, onboard-controller heartbeats, acceleration-only
SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED to 1/1 with all three accelerations finite,
OBSTACLE_DISTANCE in LOCAL_NED with 10-degree sectors) and prints a JSON report; exit 1 if a
check fails.

Usage: px4_peer.py PTY START_X,START_Y,START_Z SECONDS [READY [DEAF]]   (START in ENU, m)

READY, if given, is a file created once the port is open (opening it discards what was
buffered, so the test starts `p2m fly` only after that). The first DEAF commands (default 0)
are decoded and counted but not acknowledged, as if they had been lost on the way.
"""
import json
import math
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

dev, start, seconds = sys.argv[1], [float(x) for x in sys.argv[2].split(",")], float(sys.argv[3])
m = mavutil.mavlink_connection(dev, baud=921600, source_system=1, source_component=1, dialect="common")
mav = m.mav
if len(sys.argv) > 4:
    open(sys.argv[4], "w").close()
deaf = int(sys.argv[5]) if len(sys.argv) > 5 else 0
C = mavutil.mavlink

north, east, down = start[1], start[0], -start[2]
t0 = time.monotonic()
next_state, next_beat = t0, t0
seen = {}
problems = []
setpoints = []
obstacles = 0
texts = []
v1_frames = 0


def problem(text):
    if len(problems) < 20:
        problems.append(text)


while time.monotonic() - t0 < seconds:
    now = time.monotonic()
    ms = int((now - t0) * 1000)
    if now >= next_beat:
        mav.heartbeat_send(C.MAV_TYPE_QUADROTOR, C.MAV_AUTOPILOT_PX4,
                           C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | C.MAV_MODE_FLAG_SAFETY_ARMED,
                           6 << 16, C.MAV_STATE_ACTIVE)
        next_beat += 1.0
    if now >= next_state:
        mav.local_position_ned_send(ms, north, east, down, 0.0, 0.0, 0.0)
        mav.attitude_quaternion_send(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        next_state += 0.02
    msg = m.recv_match(blocking=True, timeout=0.005)
    if msg is None:
        continue
    kind = msg.get_type()
    if kind == "BAD_DATA":
        problem("undecodable bytes from p2m fly")
        continue
    seen[kind] = seen.get(kind, 0) + 1
    if msg.get_msgbuf()[0] != 0xFD:
        v1_frames += 1
    if (msg.get_srcSystem(), msg.get_srcComponent()) != (1, 191):
        problem(f"{kind} from {msg.get_srcSystem()}/{msg.get_srcComponent()}, not 1/191")
    if kind == "HEARTBEAT":
        if msg.type != C.MAV_TYPE_ONBOARD_CONTROLLER or msg.autopilot != C.MAV_AUTOPILOT_INVALID:
            problem(f"heartbeat type {msg.type} autopilot {msg.autopilot}")
    elif kind == "SET_POSITION_TARGET_LOCAL_NED":
        a = (msg.afx, msg.afy, msg.afz)
        if msg.coordinate_frame != C.MAV_FRAME_LOCAL_NED:
            problem(f"setpoint frame {msg.coordinate_frame}")
        if msg.type_mask != 0x083F:
            problem(f"setpoint mask {msg.type_mask:#06x}")
        if (msg.target_system, msg.target_component) != (1, 1):
            problem(f"setpoint to {msg.target_system}/{msg.target_component}")
        if not all(math.isfinite(x) for x in a + (msg.yaw,)):
            problem(f"setpoint not finite: {a} yaw {msg.yaw}")
        if math.sqrt(sum(x * x for x in a)) > 15.0:
            problem(f"setpoint above the action limit: {a}")
        setpoints.append(a)
    elif kind == "OBSTACLE_DISTANCE":
        obstacles += 1
        d = list(msg.distances)
        if len(d) != 72 or any(x != 65535 for x in d[36:]):
            problem("obstacle sectors 36.. must be unknown (65535)")
        if msg.increment != 10 or abs(msg.increment_f - 10.0) > 1e-6 or abs(msg.angle_offset - 5.0) > 1e-6:
            problem(f"obstacle increment {msg.increment}/{msg.increment_f} offset {msg.angle_offset}")
        if msg.frame != C.MAV_FRAME_LOCAL_NED:
            problem(f"obstacle frame {msg.frame}")
        if (msg.min_distance, msg.max_distance) != (10, 1000):
            problem(f"obstacle range {msg.min_distance}..{msg.max_distance}")
        if any(x != 65535 and not (10 <= x <= 1001) for x in d[:36]):
            problem(f"obstacle distance out of range: {d[:36]}")
    elif kind == "STATUSTEXT":
        texts.append(msg.text)
    elif kind == "COMMAND_LONG":
        if (msg.target_system, msg.target_component) != (1, 1):
            problem(f"command to {msg.target_system}/{msg.target_component}")
        if seen[kind] > deaf:
            mav.command_ack_send(msg.command, C.MAV_RESULT_ACCEPTED)

if seen.get("HEARTBEAT", 0) < 2:
    problem(f"{seen.get('HEARTBEAT', 0)} heartbeats")
if len(setpoints) < 50 * (seconds - 2):
    problem(f"{len(setpoints)} setpoints in {seconds} s")
if obstacles < 5 * (seconds - 2):
    problem(f"{obstacles} OBSTACLE_DISTANCE messages")
if v1_frames:
    problem(f"{v1_frames} MAVLink 1 frames")
moving = sum(1 for a in setpoints if math.sqrt(sum(x * x for x in a)) > 0.05)
print(json.dumps({"seen": seen, "setpoints": len(setpoints), "moving_setpoints": moving,
                  "obstacle_messages": obstacles, "texts": texts, "problems": problems}))
sys.exit(1 if problems else 0)
