#!/usr/bin/env python3
"""Checks a magbridge .deb: unpacked into a scratch root (dpkg -x), every path
the systemd unit names is in the package, the config is a conffile, and the
packaged binary replays a log with the packaged config.

    python3 scripts/check_deb.py target/debian/magbridge_*.deb [LOG]
"""
import os
import subprocess
import sys
import tempfile


def fail(why):
    sys.exit(f"check_deb: {why}")


def unit_paths(unit_text):
    """The absolute paths the unit runs (`binary`), reads (`config`) and
    documents (`doc`)."""
    paths = {}
    for line in unit_text.splitlines():
        key, _, value = line.partition("=")
        if key == "ExecStart":
            words = value.split()
            paths["binary"] = words[0]
            for flag, arg in zip(words, words[1:]):
                if flag == "--config":
                    paths["config"] = arg
        elif key == "Documentation" and value.startswith("file://"):
            paths["doc"] = value[len("file://"):]
    return paths


def main():
    if len(sys.argv) < 2:
        fail("usage: check_deb.py PACKAGE.deb [LOG]")
    deb = sys.argv[1]
    log = sys.argv[2] if len(sys.argv) > 2 else "sitl-logs/car-loop_seed1.tlog"
    with tempfile.TemporaryDirectory() as root:
        subprocess.run(["dpkg-deb", "-x", deb, root], check=True)
        name = subprocess.run(["dpkg-deb", "-f", deb, "Package"], check=True,
                              capture_output=True, text=True).stdout.strip()
        if name != "magbridge":
            fail(f"{deb}: package name {name!r}, expected 'magbridge'")
        with tempfile.TemporaryDirectory() as control:
            subprocess.run(["dpkg-deb", "-e", deb, control], check=True)
            listed = open(os.path.join(control, "conffiles")).read().split()
        if "/etc/magbridge/magbridge.toml" not in listed:
            fail(f"{deb}: /etc/magbridge/magbridge.toml is not a conffile (conffiles: {listed})")

        unit = os.path.join(root, "usr/lib/systemd/system/magbridge.service")
        if not os.path.isfile(unit):
            fail(f"{deb}: no systemd unit at /usr/lib/systemd/system/magbridge.service")
        paths = unit_paths(open(unit).read())
        if sorted(paths) != ["binary", "config", "doc"]:
            fail(f"{unit}: expected ExecStart, --config and Documentation paths, found {paths}")
        for p in paths.values():
            if not os.path.exists(os.path.join(root, p.lstrip("/"))):
                fail(f"{deb}: the unit names {p}, which the package does not install")
        binary = os.path.join(root, paths["binary"].lstrip("/"))
        if not os.access(binary, os.X_OK):
            fail(f"{deb}: {paths['binary']} is not executable")
        for example in ("ardupilot-rover", "ardupilot-copter", "ardupilot-plane", "px4-copter"):
            p = os.path.join(root, f"usr/share/doc/magbridge/examples/{example}.toml")
            if not os.path.isfile(p):
                fail(f"{deb}: no example config {example}.toml")

        config = os.path.join(root, paths["config"].lstrip("/"))
        with tempfile.TemporaryDirectory() as out:
            report = os.path.join(out, "report.json")
            r = subprocess.run([binary, "replay", log, "--config", config, "--report", report],
                               capture_output=True, text=True)
            if r.returncode != 0 or not os.path.isfile(report):
                fail(f"{paths['binary']} replay {log} --config {paths['config']}: "
                     f"exit {r.returncode}: {r.stderr}")
        print(f"check_deb: {os.path.basename(deb)}: {len(paths)} unit paths installed "
              f"({', '.join(paths.values())}), config is a conffile, the packaged binary replays {log}")


if __name__ == "__main__":
    main()
