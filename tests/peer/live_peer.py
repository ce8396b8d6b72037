#!/usr/bin/env python3
"""A second, independent stand-in autopilot written with pymavlink.

Plays a .tlog with a real GPS loss over UDP at SPEED x real time to
`magbridge run`, answers COMMAND_LONG with COMMAND_ACK, and checks what comes
back against the log's SIMSTATE truth: heartbeats from component 197 of type
18, interval requests for RAW_IMU, ATTITUDE and GPS_RAW_INT, a stream from
the start (the ODOMETRY keep-alive, then headings) with no gap over 0.3 s of
message time, headings at >= 8 Hz of log time through the outage with RMS <= 1.5 deg, source set 2
within 2 s of the outage's start and set 1 after it, exit 0 on SIGTERM.

With --sign PASSPHRASE the bridge is given the passphrase as its
link.signing.key_file with require = true, the peer signs everything it sends
with SHA-256(PASSPHRASE) (MAVProxy's `signing setup`) and checks that every
packet that comes back carries a good signature. With --unsigned PASSPHRASE
the bridge requires signing but the peer does not sign: the bridge must hear
nothing (no stream requests, no heading) while its signed heartbeats go on.

usage: live_peer.py MAGBRIDGE LOG.tlog [SPEED] [--sign PASSPHRASE | --unsigned PASSPHRASE]
"""

import hashlib
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as apm


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def setup_signing(mav, key, sign_outgoing):
    """What mavutil's setup_signing does, on a bare MAVLink object; unsigned
    packets are refused (they come out as BAD_DATA)."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.allow_unsigned_callback = lambda _mav, _msg_id: False
    mav.signing.link_id = 1
    mav.signing.timestamp = int((time.time() - 1420070400) * 100 * 1000)


def main():
    args = sys.argv[1:]
    mode, passphrase = None, None
    for flag in ("--sign", "--unsigned"):
        if flag in args:
            i = args.index(flag)
            mode, passphrase = flag[2:], args[i + 1]
            del args[i:i + 2]
    binary, log = args[0], args[1]
    speed = float(args[2]) if len(args) > 2 else 10.0
    key = hashlib.sha256(passphrase.encode("ascii")).digest() if passphrase else None

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    cfg = tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False)
    cfg.write("[output]\nswitch_source_set = true\n")
    key_file = None
    if key is not None:
        key_file = tempfile.NamedTemporaryFile("w", suffix=".key", delete=False)
        key_file.write(passphrase + "\n")
        key_file.close()
        cfg.write(f"[link.signing]\nkey_file = \"{key_file.name}\"\nlink_id = 7\nrequire = true\n")
    cfg.close()
    child = subprocess.Popen(
        [binary, "run", "--config", cfg.name, "--connect", f"udpout:127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
    )
    failures = []
    try:
        sock.settimeout(10.0)
        data, peer = sock.recvfrom(4096)
        sock.setblocking(False)
        parser = apm.MAVLink(None, srcSystem=1, srcComponent=1)
        parser.robust_parsing = True
        ours = apm.MAVLink(None, srcSystem=1, srcComponent=1)
        if key is not None:
            setup_signing(parser, key, sign_outgoing=False)
        if mode == "sign":
            setup_signing(ours, key, sign_outgoing=True)
        got = {"hb": [], "interval": [], "sets": [], "vpe": [], "odometry": [], "stream": [],
               "bad": 0, "signed": 0}
        state = {"log_s": 0.0}

        def handle(buf):
            for m in parser.parse_buffer(buf) or []:
                t = m.get_type()
                if t == "BAD_DATA":
                    got["bad"] += 1
                    continue
                got["signed"] += bool(getattr(m, "_signed", False))
                if t == "HEARTBEAT":
                    got["hb"].append((m.get_srcComponent(), m.type, m.autopilot))
                elif t == "COMMAND_LONG":
                    if m.command == apm.MAV_CMD_SET_MESSAGE_INTERVAL:
                        got["interval"].append(int(m.param1))
                    elif m.command == 42007:
                        got["sets"].append((state["log_s"], int(m.param1)))
                    ack = ours.command_ack_encode(
                        m.command, apm.MAV_RESULT_ACCEPTED, 0, 0,
                        m.get_srcSystem(), m.get_srcComponent())
                    sock.sendto(ack.pack(ours), peer)
                elif t == "VISION_POSITION_ESTIMATE":
                    got["vpe"].append((state["log_s"], m.usec * 1e-6, m.yaw))
                    got["stream"].append((state["log_s"], m.usec * 1e-6))
                elif t == "ODOMETRY":
                    got["odometry"].append((state["log_s"], m.frame_id, m.child_frame_id, m.quality))
                    got["stream"].append((state["log_s"], m.time_usec * 1e-6))

        handle(data)
        mlog = mavutil.mavlink_connection(log, dialect="ardupilotmega")
        truth = []  # (boot s of the ATTITUDE before it, SIMSTATE yaw)
        last_att = None
        fix_bad_since, outages = None, []
        t0, start = None, time.monotonic()
        while True:
            m = mlog.recv_msg()
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                continue
            ts = m._timestamp
            if t0 is None:
                t0 = ts
            log_s = ts - t0
            while True:
                wait = start + log_s / speed - time.monotonic()
                try:
                    handle(sock.recv(4096))
                    continue
                except BlockingIOError:
                    pass
                if wait <= 0:
                    break
                time.sleep(min(wait, 0.002))
            state["log_s"] = log_s
            t = m.get_type()
            if t == "ATTITUDE":
                last_att = m.time_boot_ms * 1e-3
            elif t == "SIMSTATE" and last_att is not None:
                truth.append((last_att, m.yaw))
            elif t == "GPS_RAW_INT":
                if m.fix_type < 3 and fix_bad_since is None:
                    fix_bad_since = log_s
                elif m.fix_type >= 3 and fix_bad_since is not None:
                    outages.append((fix_bad_since, log_s))
                    fix_bad_since = None
            if mode == "sign":
                # Re-encoded from its fields under the log's ids, and signed.
                ours.srcSystem, ours.srcComponent = m.get_srcSystem(), m.get_srcComponent()
                sock.sendto(m.pack(ours), peer)
                ours.srcSystem, ours.srcComponent = 1, 1
            else:
                sock.sendto(m.get_msgbuf(), peer)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            try:
                handle(sock.recv(4096))
            except BlockingIOError:
                time.sleep(0.005)
        wall = time.monotonic() - start

        child.send_signal(signal.SIGTERM)
        t_term = time.monotonic()
        try:
            rc = child.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            rc = None
            failures.append("still running 2 s after SIGTERM")
        if rc not in (0, None):
            failures.append(f"exit code {rc} after SIGTERM")

        hb = got["hb"]
        if key is not None:
            # Every packet from the bridge carries a signature pymavlink accepts.
            if got["bad"] or got["signed"] == 0:
                failures.append(f"{got['bad']} packets without a good signature, {got['signed']} signed")
        if mode == "unsigned":
            if got["interval"] or got["vpe"]:
                failures.append(f"an unsigned autopilot was heard: intervals {got['interval']}, "
                                f"{len(got['vpe'])} headings")
            if len(hb) < wall - 1.5:
                failures.append(f"{len(hb)} heartbeats in {wall:.1f} s")
            print(f"pymavlink peer, unsigned, bridge requires signing: {log} at {speed:g}x: "
                  f"{len(hb)} signed heartbeats, {got['bad']} unsigned packets, intervals {got['interval']}, "
                  f"{len(got['vpe'])} headings, exit {rc}")
            return finish(failures, child, cfg, key_file)
        if not hb or any(h != (197, 18, 8) for h in hb):
            failures.append(f"heartbeats {set(hb)}")
        if len(hb) < wall - 1.5:
            failures.append(f"{len(hb)} heartbeats in {wall:.1f} s")
        for want in (27, 30, 24):
            if want not in got["interval"]:
                failures.append(f"no SET_MESSAGE_INTERVAL for {want}: {got['interval']}")
        if len(outages) != 1:
            failures.append(f"expected one GPS outage in the log, found {outages}")
            outages = outages or [(0.0, 0.0)]
        a, b = outages[0]
        truth.sort()
        tt = [x[0] for x in truth]
        import bisect

        # From the first heartbeat on, a stream ArduPilot's VisOdom counts
        # (healthy for 300 ms after each message): the keep-alive until the
        # model is ready, never fused (frames LOCAL_FRD/BODY_FRD, quality -1),
        # then headings.
        first_vpe = got["vpe"][0][0] if got["vpe"] else float("inf")
        if any(o[1:] != (20, 12, -1) for o in got["odometry"]):
            failures.append(f"keep-alives not 20/12/-1: {set(o[1:] for o in got['odometry'])}")
        if any(o[0] > first_vpe for o in got["odometry"]):
            failures.append("a keep-alive after the first heading")
        # Gaps are judged on the messages' own time stamps (the autopilot's
        # boot time they are paced by), not on when this peer read them.
        stream = got["stream"]
        stamps = sorted(t for _, t in stream if t > 0)
        gap = max((y - x for x, y in zip(stamps, stamps[1:])), default=float("inf"))
        if not stream or stream[0][0] > 5.0 or gap > 0.3:
            failures.append(f"stream from {stream[0][0] if stream else None} s, "
                            f"largest gap {gap:.2f} s of message time")
        errs, inside = [], 0
        for log_s, boot_s, yaw in got["vpe"]:
            if not a <= log_s < b:
                continue
            inside += 1
            i = bisect.bisect_left(tt, boot_s)
            if 0 < i < len(truth) and truth[i][0] - truth[i - 1][0] < 1.0:
                (t0_, y0), (t1_, y1) = truth[i - 1], truth[i]
                f = (boot_s - t0_) / (t1_ - t0_) if t1_ > t0_ else 1.0
                tr = wrap(y0 + f * wrap(y1 - y0))
                errs.append(wrap(yaw - tr))
        rate = inside / (b - a) if b > a else 0.0
        rms = math.degrees(math.sqrt(sum(e * e for e in errs) / len(errs))) if errs else float("nan")
        mx = math.degrees(max(abs(e) for e in errs)) if errs else float("nan")
        if rate < 8.0:
            failures.append(f"{rate:.1f} Hz of headings in the outage")
        if not rms <= 1.5:
            failures.append(f"sent RMS {rms:.2f} deg")
        sets = got["sets"]
        if len(sets) < 2 or sets[0][1] != 2 or sets[0][0] - a > 2.0 or sets[-1][1] != 1 or sets[-1][0] < b:
            failures.append(f"source sets {sets} for outage {a:.1f}-{b:.1f} s")
        print(f"pymavlink peer{', signed' if mode else ''}: {log} at {speed:g}x: "
              f"{got['signed']} signed packets from the bridge, {got['bad']} not, {len(hb)} heartbeats (197/18), "
              f"intervals {got['interval']}, {len(got['odometry'])} keep-alives, "
              f"largest stream gap {gap:.2f} s, "
              f"outage {a:.1f}-{b:.1f} s, {len(got['vpe'])} headings "
              f"({rate:.1f} Hz in the outage), RMS {rms:.2f} deg / max {mx:.2f} deg (n = {len(errs)}), "
              f"source sets {[(round(t, 1), s) for t, s in sets]}, exit {rc} "
              f"{time.monotonic() - t_term:.2f} s after SIGTERM")
    except BaseException:
        cleanup(child, cfg, key_file)
        raise
    finish(failures, child, cfg, key_file)


def cleanup(child, cfg, key_file):
    if child.poll() is None:
        child.kill()
    for f in (cfg, key_file):
        if f is not None and os.path.exists(f.name):
            os.unlink(f.name)


def finish(failures, child, cfg, key_file):
    cleanup(child, cfg, key_file)
    if failures:
        for f in failures:
            print("FAIL:", f)
        sys.exit(1)


if __name__ == "__main__":
    main()
