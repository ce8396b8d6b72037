#!/usr/bin/env python3
"""pymavlink as the ground station: magbridge's MB_* parameters through the
autopilot's routing.

Runs `magbridge demo --gcs 127.0.0.1:PORT --state-dir DIR` (the stand-in
autopilot sends its telemetry to PORT, as SITL's --out, and routes between
the ground station and magbridge), then, as Mission Planner or MAVProxy
would: waits for magbridge's heartbeat (component 197), asks for the whole
list, reads one by name, sets MB_RATE_HZ to 5, sets it to 80 (out of range:
refused, with a STATUSTEXT), and checks that a second demo run on the same
state directory starts with MB_RATE_HZ = 5.

Exit 0 when every check holds, 1 with the first that does not.

usage: gcs_params.py MAGBRIDGE_BINARY
"""

import subprocess
import sys
import tempfile
import time

from pymavlink import mavutil

OURS = 197


def fail(why):
    print(f"gcs_params: FAIL: {why}")
    sys.exit(1)


def start(binary, state_dir):
    """A ground station listening, then the demo sending to it."""
    gcs = mavutil.mavlink_connection(
        "udpin:127.0.0.1:0", source_system=255, source_component=190, dialect="ardupilotmega"
    )
    port = gcs.port.getsockname()[1]
    demo = subprocess.Popen(
        [binary, "demo", "--gcs", f"127.0.0.1:{port}", "--state-dir", state_dir],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return gcs, demo


def ours(gcs, kinds, timeout, pick=lambda m: True):
    """The next message of one of `kinds` from component 197 that `pick` takes."""
    end = time.time() + timeout
    while time.time() < end:
        m = gcs.recv_match(type=kinds, blocking=True, timeout=max(0.05, end - time.time()))
        if m is not None and m.get_srcComponent() == OURS and pick(m):
            return m
    return None


def name_of(m):
    pid = m.param_id
    return pid.decode() if isinstance(pid, bytes) else pid


def first_session(binary, state_dir):
    gcs, demo = start(binary, state_dir)
    try:
        if ours(gcs, ["HEARTBEAT"], 20) is None:
            fail("no heartbeat of component 197 routed to the ground station")
        gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # The whole list, to every component of the vehicle (QGroundControl's way).
        gcs.mav.param_request_list_send(1, 0)
        seen = {}
        count = None
        while count is None or len(seen) < count:
            m = ours(gcs, ["PARAM_VALUE"], 3)
            if m is None:
                break
            count = m.param_count
            seen[m.param_index] = (name_of(m), m.param_value, m.param_type)
        if count is None or sorted(seen) != list(range(count)):
            fail(f"list: {len(seen)} of {count} indices: {sorted(seen)}")
        names = [seen[i][0] for i in range(count)]
        if any(not n.startswith("MB_") or len(n) > 16 for n in names):
            fail(f"names: {names}")
        print(f"gcs_params: listed {count} parameters: {' '.join(names)}")

        gcs.mav.param_request_read_send(1, OURS, b"MB_RATE_HZ", -1)
        m = ours(gcs, ["PARAM_VALUE"], 3, lambda m: name_of(m) == "MB_RATE_HZ")
        if m is None or abs(m.param_value - 10.0) > 1e-6 or m.param_type != mavutil.mavlink.MAV_PARAM_TYPE_REAL32:
            fail(f"read MB_RATE_HZ: {m}")

        gcs.mav.param_set_send(1, OURS, b"MB_RATE_HZ", 5.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        m = ours(gcs, ["PARAM_VALUE"], 3, lambda m: name_of(m) == "MB_RATE_HZ")
        if m is None or abs(m.param_value - 5.0) > 1e-6:
            fail(f"set MB_RATE_HZ 5: {m}")

        gcs.mav.param_set_send(1, OURS, b"MB_RATE_HZ", 80.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        text = None
        value = None
        end = time.time() + 3
        while time.time() < end and (text is None or value is None):
            m = ours(gcs, ["PARAM_VALUE", "STATUSTEXT"], end - time.time())
            if m is None:
                break
            if m.get_type() == "STATUSTEXT" and "MB_RATE_HZ" in m.text:
                text = m.text
            if m.get_type() == "PARAM_VALUE" and name_of(m) == "MB_RATE_HZ":
                value = m.param_value
        if value != 5.0 or text is None or "refused" not in text:
            fail(f"set MB_RATE_HZ 80: value {value}, STATUSTEXT {text!r}")
        print(f"gcs_params: read 10, set 5, 80 refused ({text!r})")
    finally:
        demo.terminate()
        demo.wait(timeout=10)
        gcs.close()


def second_session(binary, state_dir):
    gcs, demo = start(binary, state_dir)
    try:
        if ours(gcs, ["HEARTBEAT"], 20) is None:
            fail("after the restart: no heartbeat of component 197")
        gcs.mav.param_request_read_send(1, OURS, b"MB_RATE_HZ", -1)
        m = ours(gcs, ["PARAM_VALUE"], 3, lambda m: name_of(m) == "MB_RATE_HZ")
        if m is None or abs(m.param_value - 5.0) > 1e-6:
            fail(f"after the restart, MB_RATE_HZ: {m}")
        print("gcs_params: after the restart MB_RATE_HZ is 5")
    finally:
        demo.terminate()
        demo.wait(timeout=10)
        gcs.close()


def main():
    if len(sys.argv) != 2:
        print(__doc__)
        sys.exit(2)
    binary = sys.argv[1]
    with tempfile.TemporaryDirectory() as state_dir:
        first_session(binary, state_dir)
        second_session(binary, state_dir)
    print("gcs_params: ok")


if __name__ == "__main__":
    main()
