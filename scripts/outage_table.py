#!/usr/bin/env python3
"""Sent-heading accuracy and coverage through simulated GPS outages.

Simulates each scenario with several seeds and outage windows (the
autopilot's yaw drifts through each outage and swings back after it, as
`magbridge simulate --outage` does), runs `magbridge evaluate` on them, and
prints a markdown table pooled over the seeds: sent RMS / max per model, and
the default model's share of sent headings within 1 sigma and 2 sigma.

usage: scripts/outage_table.py [--seeds 11,12,13,14,15,16] [--bin target/release/magbridge]
           [--json-in EVAL.json] [--write docs/accuracy.md [--section NAME]]

--json-in   use the rows of a saved `magbridge evaluate --json` over logs named
            SCENARIO_sSEED_START-END.tlog instead of simulating and evaluating
--write     also replace the doc's section between `<!-- NAME -->` and
            `<!-- /NAME -->` (NAME: --section, default outage_table) with the table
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from evaluate_table import write_section  # noqa: E402

SCENARIOS = ["car-loop", "figure8", "copter-survey", "plane-orbit"]
OUTAGES = ["250:370", "360:480", "480:600"]
MODELS = ["raw", "paper", "deviation5", "field", "hybrid", "residual"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="11,12,13,14,15,16")
    ap.add_argument("--bin", default="target/release/magbridge")
    ap.add_argument("--default-model", default="field")
    ap.add_argument("--json-in")
    ap.add_argument("--write")
    ap.add_argument("--section", default="outage_table")
    a = ap.parse_args()
    if a.json_in:
        with open(a.json_in) as f:
            rows = json.load(f)
    else:
        rows = simulate_and_evaluate(a)
    publish(table(rows, a.default_model), a, "outage_table.py", "11,12,13,14,15,16")


def publish(body, a, script, default_seeds):
    """Prints the table and, with `--write`, puts it into the doc stamped
    with the command that made it."""
    sys.stdout.write(body)
    if a.write:
        command = "python3 scripts/" + script
        if a.seeds != default_seeds:
            command += " --seeds " + a.seeds
        write_section(a.write, a.section, body, command)


def simulate_and_evaluate(a):
    seeds = [int(s) for s in a.seeds.split(",")]
    runs = [(f"{sc}_s{seed}_{o.replace(':', '-')}",
             ["--scenario", sc, "--seed", str(seed), "--outage", o])
            for sc in SCENARIOS for seed in seeds for o in OUTAGES]
    return evaluate_simulated(a.bin, runs, MODELS)


def evaluate_simulated(binary, runs, models):
    """Simulates each `(name, simulate arguments)` of `runs` for 620 s as
    NAME.tlog (both cores), runs `magbridge evaluate` on them all with
    `models`, and returns its JSON rows."""
    with tempfile.TemporaryDirectory() as d:
        jobs = [[binary, "simulate", "--seconds", "620", *args,
                 "--out", os.path.join(d, name + ".tlog")] for name, args in runs]
        with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as ex:
            for r in ex.map(lambda j: subprocess.run(j, capture_output=True), jobs):
                if r.returncode != 0:
                    sys.exit(r.stderr.decode())
        js = os.path.join(d, "eval.json")
        logs = sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".tlog"))
        subprocess.run([binary, "evaluate", *logs, "--models", ",".join(models), "--json", js],
                       check=True, capture_output=True)
        with open(js) as f:
            return json.load(f)


def table(rows, default_model):
    agg = collections.defaultdict(list)
    for r in rows:
        name = os.path.basename(r["log"])
        sc, o = name.split("_")[0], name.rsplit("_", 1)[1].removesuffix(".tlog")
        agg[(sc, o, r["model"])].append(r)
    out = [f"| scenario | outage (s) | runs | {' | '.join(MODELS)} | {default_model} within 1σ / 2σ |",
           "|---|---|---|" + "---|" * len(MODELS) + "---|"]
    for sc in SCENARIOS:
        for o in OUTAGES:
            o = o.replace(":", "-")
            cells = []
            for m in MODELS:
                v = agg[(sc, o, m)]
                if not v or any(not x.get("sent") or x.get("sent_rms") is None for x in v):
                    cells.append("-")
                    continue
                n = sum(x["sent"] for x in v)
                rms = math.sqrt(sum(x["sent_rms"] ** 2 * x["sent"] for x in v) / n)
                cells.append(f"{rms:.2f} / {max(x['sent_max'] for x in v):.2f}")
            f = [x for x in agg[(sc, o, default_model)] if x.get("sent")]
            n = sum(x["sent"] for x in f)
            cov = "-"
            if n:
                c1 = sum(x["within_1sigma"] * x["sent"] for x in f) / n
                c2 = sum(x["within_2sigma"] * x["sent"] for x in f) / n
                cov = f"{c1 * 100:.0f} % / {c2 * 100:.0f} %"
            out.append(f"| {sc} | {o.replace('-', '–')} | {len(agg[(sc, o, default_model)])} | "
                       + " | ".join(cells) + f" | {cov} |")
    out.append("\n(`-`: a run where the model never became ready, sent nothing, or sent nothing scored)")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    main()
