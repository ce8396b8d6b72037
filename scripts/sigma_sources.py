#!/usr/bin/env python3
"""What the error and the σ of an outage are made of, on the simulator.

Simulates each scenario on the seeds and the outage of tests/it/uncertainty.rs
three ways: as it is; with a perfect reference (ATTITUDE's GPS-aided yaw
error set to 0, `--attitude-yaw-error-deg 0`); and with a perfect reference
and a magnetometer that does not drift (`--mag-drift-mg 0`). Each run goes
through `magbridge evaluate` with the default model, and the table pools the
seeds: sent RMS / max and the share of sent headings within 1σ and 2σ.

Where σ follows the error, the error falls and σ with it. Where the share
within 1σ rises as the reference gets better, the reference's own error was
in σ; where it falls, σ was carried by the reference's error rather than by
what the model does not know.

usage: scripts/sigma_sources.py [--seeds 31,...,40] [--bin target/release/magbridge]
           [--write docs/accuracy.md [--section sigma_sources]]
"""
import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from outage_table import evaluate_simulated, publish  # noqa: E402

SCENARIOS = ["car-loop", "figure8", "copter-survey", "plane-orbit", "rover-course", "rover-gentle"]
OUTAGE = "360:480"
SETTINGS = [
    ("as simulated", []),
    ("perfect reference", ["--attitude-yaw-error-deg", "0"]),
    ("perfect reference, no drift", ["--attitude-yaw-error-deg", "0", "--mag-drift-mg", "0"]),
]


# The seeds of tests/it/uncertainty.rs.
DEFAULT_SEEDS = ",".join(str(s) for s in range(31, 41))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default=DEFAULT_SEEDS)
    ap.add_argument("--bin", default="target/release/magbridge")
    ap.add_argument("--write")
    ap.add_argument("--section", default="sigma_sources")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    runs = [(f"{k}_{sc}_s{seed}", ["--scenario", sc, "--seed", str(seed), "--outage", OUTAGE] + extra)
            for k, (_, extra) in enumerate(SETTINGS) for sc in SCENARIOS for seed in seeds]
    rows = {}
    for r in evaluate_simulated(a.bin, runs, ["field"]):
        k, sc, _ = os.path.basename(r["log"]).split("_")
        rows.setdefault((int(k), sc), []).append(r)
    publish(table(rows), a, "sigma_sources.py", DEFAULT_SEEDS)


def table(rows):
    out = ["| scenario | " + " | ".join(name for name, _ in SETTINGS) + " |",
           "|---|" + "---|" * len(SETTINGS)]
    for sc in SCENARIOS:
        cells = []
        for k in range(len(SETTINGS)):
            v = [x for x in rows.get((k, sc), []) if x.get("sent")]
            n = sum(x["sent"] for x in v)
            if not n or any(x.get("sent_rms") is None for x in v):
                cells.append("-")
                continue
            rms = math.sqrt(sum(x["sent_rms"] ** 2 * x["sent"] for x in v) / n)
            c1 = sum(x["within_1sigma"] * x["sent"] for x in v) / n
            c2 = sum(x["within_2sigma"] * x["sent"] for x in v) / n
            cells.append(f"{rms:.2f} / {max(x['sent_max'] for x in v):.2f}, "
                         f"{c1 * 100:.0f} % / {c2 * 100:.0f} %")
        out.append(f"| {sc} | " + " | ".join(cells) + " |")
    out.append("\n(each cell: sent RMS / max, degrees; within 1σ / 2σ. `-`: nothing sent or scored)")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
