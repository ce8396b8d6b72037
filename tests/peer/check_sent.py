#!/usr/bin/env python3
"""Independent check of a replay, with pymavlink as the reference MAVLink peer.

Reads the input log and the --sent tlog that `magbridge replay` wrote, and
checks, without trusting magbridge's own parser or report:
  - the sent file holds exactly the VISION_POSITION_ESTIMATE count the report claims;
  - every sent heading is well formed (component 197, finite zero position,
    positive yaw variance at covariance index 20); every ODOMETRY is the
    keep-alive ArduPilot counts but never fuses (frames 20/12, quality -1) and
    comes before the first heading; the rest is NAMED_VALUE_FLOAT and STATUSTEXT;
  - the yaw sent inside the outages, against the log's SIMSTATE truth
    interpolated at the record time, has the RMS the report claims (within
    0.25 deg) and at most MAX_RMS.

usage: check_sent.py INPUT.tlog SENT.tlog REPORT.json MAX_RMS_DEG
"""
import bisect
import json
import math
import sys

from pymavlink import mavutil


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def main():
    log, sent, report_path, max_rms = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
    report = json.load(open(report_path))

    first = None
    truth_t, truth_yaw = [], []
    m = mavutil.mavlink_connection(log, dialect="ardupilotmega")
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        if first is None:
            first = msg._timestamp
        if msg.get_type() == "SIMSTATE":
            truth_t.append(msg._timestamp)
            truth_yaw.append(msg.yaw)
    assert truth_t, f"{log}: no SIMSTATE truth"

    outages = [(o["start_s"], o["end_s"]) for o in report["outages"]]
    s = mavutil.mavlink_connection(sent, dialect="ardupilotmega")
    errs, n, keepalives = [], 0, 0
    while True:
        msg = s.recv_match()
        if msg is None:
            break
        if msg.get_type() == "BAD_DATA":
            raise AssertionError(f"{sent}: bad data {msg}")
        kind = msg.get_type()
        assert msg.get_srcComponent() == 197, msg.get_srcComponent()
        if kind == "ODOMETRY":
            assert n == 0, "a keep-alive after the first heading"
            assert (msg.frame_id, msg.child_frame_id, msg.quality) == (20, 12, -1), msg
            keepalives += 1
            continue
        if kind in ("NAMED_VALUE_FLOAT", "STATUSTEXT"):
            continue
        assert kind == "VISION_POSITION_ESTIMATE", kind
        n += 1
        assert (msg.x, msg.y, msg.z) == (0.0, 0.0, 0.0)
        assert msg.covariance[20] > 0 and math.isfinite(msg.covariance[20])
        t = msg._timestamp - first
        if not any(a - 1e-3 <= t <= b + 1.0 for a, b in outages):
            continue
        i = bisect.bisect_left(truth_t, msg._timestamp)
        if i == 0 or i == len(truth_t):
            continue
        t0, t1 = truth_t[i - 1], truth_t[i]
        f = (msg._timestamp - t0) / (t1 - t0) if t1 > t0 else 0.0
        y = truth_yaw[i - 1] + f * wrap(truth_yaw[i] - truth_yaw[i - 1])
        errs.append(math.degrees(wrap(msg.yaw - y)))

    claimed = report["sent"].get("VISION_POSITION_ESTIMATE", 0)
    assert n == claimed, f"sent file has {n} VISION_POSITION_ESTIMATE, report says {claimed}"
    assert errs, "nothing sent"
    rms = math.sqrt(sum(e * e for e in errs) / len(errs))
    mx = max(abs(e) for e in errs)
    rep = report["sent_heading_error_deg"]["rms"]
    print(f"pymavlink: {keepalives} keep-alives, {n} headings sent ({len(errs)} in outages), RMS {rms:.3f} deg, max {mx:.3f} deg (report: RMS {rep:.3f})")
    assert abs(rms - rep) <= 0.25, f"RMS from the sent file {rms:.3f} vs report {rep:.3f}"
    assert rms <= max_rms, f"RMS {rms:.3f} deg above {max_rms}"
    print("1 passed, 0 failed")


if __name__ == "__main__":
    main()
