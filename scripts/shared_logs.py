#!/usr/bin/env python3
"""Regenerates the README's table for the shared logs (../shared/logs, beside
the project root): each log gets a hard/soft-iron distortion (`magbridge
distort`), its last third is masked as a GPS outage (`--outage`), and the
replay report gives raw and compensated heading errors in that window.

With --bundled, the logs in sitl-logs/ are replayed as they are (no
distortion), last third masked likewise: the README's table for them.

usage: python3 scripts/shared_logs.py [--config FILE] [--bundled | SHARED_LOGS_DIR]
       (after cargo build --release; --config: replay with that configuration)
"""
import glob
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "magbridge")
HARD = "80,-60,40"
SOFT = "1.06,0.04,0.02;0.04,0.95,-0.03;0.02,-0.03,1.01"


CONFIG = []


def replay(log, tmp, outage=None):
    rep = os.path.join(tmp, "r.json")
    cmd = [BIN, "replay", log, "--report", rep] + CONFIG
    if outage:
        cmd += ["--outage", "%.1f:%.1f" % outage]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.load(open(rep))


def fmt(v):
    return "-" if v is None else "%.2f" % v


def main():
    args = sys.argv[1:]
    if args[:1] == ["--config"] and len(args) >= 2:
        CONFIG.extend(["--config", os.path.abspath(args[1])])
        args = args[2:]
    bundled = args == ["--bundled"]
    if bundled:
        shared = os.path.join(ROOT, "sitl-logs")
        logs = sorted(glob.glob(os.path.join(shared, "*.tlog")))
    else:
        shared = args[0] if args else os.path.join(ROOT, "..", "shared", "logs")
        logs = sorted(glob.glob(os.path.join(shared, "sitl", "*.tlog"))) + sorted(
            glob.glob(os.path.join(shared, "real", "*.tlog"))
        )
    print("| log | truth | masked window (s) | raw RMS | compensated RMS | sent RMS / max | sent in outage | within 1σ / 2σ | ready after (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for log in logs:
            d = log
            if not bundled:
                d = os.path.join(tmp, "d.tlog")
                subprocess.run([BIN, "distort", log, "--out", d, "--hard", HARD, "--soft", SOFT],
                               check=True, stdout=subprocess.DEVNULL)
            dur = replay(d, tmp)["duration_s"]
            w = (round(dur * 2 / 3, 1), round(dur, 1) + 1.0)
            r = replay(d, tmp, w)
            e = r["heading_error_deg"]
            s = r["sent_heading_error_deg"]
            name = os.path.relpath(log, shared)
            share = lambda v: "-" if v is None else "%.0f %%" % (100 * v)
            print("| %s | %s | %.0f–%.0f | %s | %s | %s / %s | %d | %s / %s | %s |" % (
                name, r["truth"], w[0], dur, fmt(e["raw"]["outage"]["rms"]),
                fmt(e["compensated"]["outage"]["rms"]), fmt(s["rms"]), fmt(s["max_abs"]),
                s["n"],
                share(s["within_1sigma"]), share(s["within_2sigma"]),
                fmt(r["time_to_ready_s"])))


if __name__ == "__main__":
    main()
