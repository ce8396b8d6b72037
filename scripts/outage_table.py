#!/usr/bin/env python3
"""Sent-heading accuracy and coverage through simulated GPS outages.

Simulates each scenario with several seeds and outage windows (the
autopilot's yaw drifts through each outage and swings back after it, as
`magbridge simulate --outage` does), runs `magbridge evaluate` on them, and
prints a markdown table pooled over the seeds: sent RMS / max per model, and
the default model's share of sent headings within 1 sigma and 2 sigma.

usage: scripts/outage_table.py [--seeds 11,12,13,14,15,16] [--bin target/release/magbridge]
"""
import argparse
import collections
import json
import math
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor

SCENARIOS = ["car-loop", "figure8", "copter-survey", "plane-orbit"]
OUTAGES = ["250:370", "360:480", "480:600"]
MODELS = ["raw", "paper", "deviation5", "field", "hybrid", "residual"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="11,12,13,14,15,16")
    ap.add_argument("--bin", default="target/release/magbridge")
    ap.add_argument("--default-model", default="field")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    with tempfile.TemporaryDirectory() as d:
        jobs = []
        for sc in SCENARIOS:
            for seed in seeds:
                for o in OUTAGES:
                    out = os.path.join(d, f"{sc}_s{seed}_{o.replace(':', '-')}.tlog")
                    jobs.append([a.bin, "simulate", "--scenario", sc, "--seed", str(seed),
                                 "--seconds", "620", "--outage", o, "--out", out])
        with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as ex:
            for r in ex.map(lambda j: subprocess.run(j, capture_output=True), jobs):
                if r.returncode != 0:
                    sys.exit(r.stderr.decode())
        js = os.path.join(d, "eval.json")
        logs = sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".tlog"))
        subprocess.run([a.bin, "evaluate", *logs, "--models", ",".join(MODELS), "--json", js],
                       check=True, capture_output=True)
        rows = json.load(open(js))
    agg = collections.defaultdict(list)
    for r in rows:
        name = os.path.basename(r["log"])
        sc, o = name.split("_")[0], name.rsplit("_", 1)[1].removesuffix(".tlog")
        agg[(sc, o, r["model"])].append(r)
    print(f"| scenario | outage (s) | runs | {' | '.join(MODELS)} | {a.default_model} within 1σ / 2σ |")
    print("|---|---|---|" + "---|" * len(MODELS) + "---|")
    for sc in SCENARIOS:
        for o in OUTAGES:
            o = o.replace(":", "-")
            cells = []
            for m in MODELS:
                v = agg[(sc, o, m)]
                if not v or any(not x.get("sent") for x in v):
                    cells.append("-")
                    continue
                n = sum(x["sent"] for x in v)
                rms = math.sqrt(sum(x["sent_rms"] ** 2 * x["sent"] for x in v) / n)
                cells.append(f"{rms:.2f} / {max(x['sent_max'] for x in v):.2f}")
            f = [x for x in agg[(sc, o, a.default_model)] if x.get("sent")]
            n = sum(x["sent"] for x in f)
            cov = "-"
            if n:
                c1 = sum(x["within_1sigma"] * x["sent"] for x in f) / n
                c2 = sum(x["within_2sigma"] * x["sent"] for x in f) / n
                cov = f"{c1 * 100:.0f} % / {c2 * 100:.0f} %"
            print(f"| {sc} | {o.replace('-', '–')} | {len(agg[(sc, o, a.default_model)])} | "
                  + " | ".join(cells) + f" | {cov} |")
    print("\n(`-`: a run where the model never became ready, or sent nothing)")


if __name__ == "__main__":
    main()
