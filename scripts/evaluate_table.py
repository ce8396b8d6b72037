#!/usr/bin/env python3
"""Pivots `magbridge evaluate --json` into the README's Accuracy tables: one
row per log, one column per model, each cell "sent RMS (outage RMS)" in
degrees, the sent figure (what the autopilot would have received, scored from
the sent messages) first; "-" where the model never became ready in the window.
The last columns give the default model's share within 1 sigma / 2 sigma.

usage: python3 scripts/evaluate_table.py LOG... [--models a,b,...]   (after cargo build --release)
"""
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "magbridge")
DEFAULT = "field"


def main(argv):
    models = "raw,paper,deviation5,field,hybrid,residual"
    logs = []
    it = iter(argv)
    for a in it:
        if a == "--models":
            models = next(it)
        else:
            logs.append(a)
    if not logs:
        sys.exit(__doc__)
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "e.json")
        subprocess.run([BIN, "evaluate", *logs, "--models", models, "--json", out],
                       check=True, stdout=subprocess.DEVNULL)
        rows = json.load(open(out))
    names = models.split(",")
    by_log = {}
    for r in rows:
        by_log.setdefault(r["log"], {})[r["model"]] = r

    def cell(r):
        if r is None or r.get("outage_rms") is None:
            return "-"
        o = "%.2f" % r["outage_rms"]
        if r.get("sent_rms") is None:
            return "- (%s)" % o
        return "%.2f (%s)" % (r["sent_rms"], o)

    print("| log | window (s) | " + " | ".join(names) + " | %s within 1σ / 2σ |" % DEFAULT)
    print("|---|---|" + "---|" * len(names) + "---|")
    for log, d in by_log.items():
        any_row = next(iter(d.values()))
        win = ", ".join("%.0f–%.0f" % (a, b) for a, b in any_row["outages"])
        if any_row.get("masked_tail"):
            win += "*"
        dr = d.get(DEFAULT)
        cov = "-"
        if dr and dr.get("within_1sigma") is not None:
            cov = "%.0f %% / %.0f %%" % (100 * dr["within_1sigma"], 100 * dr["within_2sigma"])
        label = os.path.basename(os.path.dirname(log)) + "/" + os.path.basename(log)
        print("| %s | %s | %s | %s |" % (label, win, " | ".join(cell(d.get(m)) for m in names), cov))


if __name__ == "__main__":
    main(sys.argv[1:])
