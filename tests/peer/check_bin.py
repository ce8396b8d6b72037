#!/usr/bin/env python3
"""Independent check of `magbridge simulate --format bin`, with pymavlink's
DFReader as the reference DataFlash reader.

Reads the .bin and the tlog of the same simulated run (same options), and
checks, without trusting magbridge's writer or its reader:
  - every RAW_IMU with a field has a MAG at the same TimeUS (= time_usec) with
    the same MagX/Y/Z, milligauss, and an IMU with GyrX/Y/Z = gyro/1000 rad/s
    and AccX/Y/Z = acc * 9.80665/1000 m/s^2;
  - every ATTITUDE has an ATT at TimeUS = time_boot_ms * 1000 with Roll, Pitch,
    Yaw in degrees within a centidegree (Yaw 0..360);
  - every GPS_RAW_INT has a GPS (and a GPA) at its time_usec: Status = fix
    type, Lat/Lng to 1e-7 deg, Alt to the centimetre, Spd m/s, GCrs deg,
    HDop = eph/100, GPA HAcc = h_acc/1000 m, and GWk/GMS a UTC time within a
    second of the record's (GPS time leads UTC by 18 s);
  - the SIMSTATE and SIM sequences match one to one, degrees against radians,
    and so do SYS_STATUS with a current and BAT (Curr, amperes);
  - the firmware string in MSG names the vehicle of the HEARTBEAT.

usage: check_bin.py RUN.bin RUN.tlog
"""
import math
import sys

from pymavlink import mavutil

GPS_EPOCH_UNIX_S = 315964800
LEAP_S = 18


def fail(msg):
    print(f"check_bin: FAIL: {msg}")
    sys.exit(1)


def close(a, b, tol, what):
    if not abs(a - b) <= tol:
        fail(f"{what}: {a} vs {b} (tolerance {tol})")


def angle_close(a_deg, b_deg, tol, what):
    d = (a_deg - b_deg + 180.0) % 360.0 - 180.0
    if not abs(d) <= tol:
        fail(f"{what}: {a_deg} vs {b_deg} deg (tolerance {tol})")


def read_bin(path):
    by_type = {}
    m = mavutil.mavlink_connection(path)
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        t = msg.get_type()
        if t in ("MAG", "IMU", "ATT", "GPS", "GPA"):
            by_type.setdefault(t, {})[msg.TimeUS] = msg
        elif t in ("SIM", "MSG", "BAT"):
            by_type.setdefault(t, []).append(msg)
    return by_type


def main():
    bin_path, tlog_path = sys.argv[1], sys.argv[2]
    b = read_bin(bin_path)
    for t in ("MAG", "IMU", "ATT", "GPS", "GPA", "SIM", "MSG"):
        if not b.get(t):
            fail(f"{bin_path}: no {t}")
    counts = {"RAW_IMU": 0, "ATTITUDE": 0, "GPS_RAW_INT": 0, "SIMSTATE": 0, "SYS_STATUS": 0}
    vehicle = None
    sims = iter(b["SIM"])
    bats = iter(b.get("BAT", []))
    m = mavutil.mavlink_connection(tlog_path, dialect="ardupilotmega")
    while True:
        msg = m.recv_match()
        if msg is None:
            break
        t = msg.get_type()
        if t == "HEARTBEAT" and vehicle is None:
            vehicle = msg.type
        elif t == "RAW_IMU":
            counts[t] += 1
            imu = b["IMU"].get(msg.time_usec)
            if imu is None:
                fail(f"no IMU at {msg.time_usec}")
            for ax in "xyz":
                close(getattr(imu, f"Gyr{ax.upper()}"), getattr(msg, f"{ax}gyro") / 1000.0, 1e-6, "gyro")
                close(getattr(imu, f"Acc{ax.upper()}"), getattr(msg, f"{ax}acc") * 9.80665e-3, 1e-4, "acc")
            if (msg.xmag, msg.ymag, msg.zmag) != (0, 0, 0):
                mag = b["MAG"].get(msg.time_usec)
                if mag is None:
                    fail(f"no MAG at {msg.time_usec}")
                if (mag.MagX, mag.MagY, mag.MagZ) != (msg.xmag, msg.ymag, msg.zmag):
                    fail(f"MAG {mag} vs RAW_IMU {msg}")
        elif t == "ATTITUDE":
            counts[t] += 1
            att = b["ATT"].get(msg.time_boot_ms * 1000)
            if att is None:
                fail(f"no ATT at {msg.time_boot_ms} ms")
            close(att.Roll, math.degrees(msg.roll), 0.006, "ATT.Roll")
            close(att.Pitch, math.degrees(msg.pitch), 0.006, "ATT.Pitch")
            if not 0.0 <= att.Yaw < 360.0:
                fail(f"ATT.Yaw {att.Yaw} outside 0..360")
            angle_close(att.Yaw, math.degrees(msg.yaw), 0.006, "ATT.Yaw")
        elif t == "GPS_RAW_INT":
            counts[t] += 1
            gps = b["GPS"].get(msg.time_usec)
            gpa = b["GPA"].get(msg.time_usec)
            if gps is None or gpa is None:
                fail(f"no GPS/GPA at {msg.time_usec}")
            if gps.Status != msg.fix_type:
                fail(f"GPS.Status {gps.Status} vs fix_type {msg.fix_type}")
            close(gps.Lat, msg.lat * 1e-7, 1e-9, "GPS.Lat")
            close(gps.Lng, msg.lon * 1e-7, 1e-9, "GPS.Lng")
            close(gps.Alt, msg.alt / 1000.0, 0.006, "GPS.Alt")
            close(gps.HDop, msg.eph / 100.0, 1e-9, "GPS.HDop")
            close(gps.Spd, msg.vel / 100.0, 1e-4, "GPS.Spd")
            close(gps.GCrs, msg.cog / 100.0, 1e-3, "GPS.GCrs")
            close(gpa.HAcc, min(msg.h_acc / 1000.0, 655.35), 0.006, "GPA.HAcc")
            utc_s = GPS_EPOCH_UNIX_S + gps.GWk * 604800 + gps.GMS / 1000.0 - LEAP_S
            close(utc_s, m.timestamp, 1.0, "GPS week time against the tlog record time")
        elif t == "SIMSTATE":
            counts[t] += 1
            sim = next(sims, None)
            if sim is None:
                fail("fewer SIM than SIMSTATE")
            close(sim.Roll, math.degrees(msg.roll), 0.006, "SIM.Roll")
            close(sim.Pitch, math.degrees(msg.pitch), 0.006, "SIM.Pitch")
            angle_close(sim.Yaw, math.degrees(msg.yaw), 0.006, "SIM.Yaw")
        elif t == "SYS_STATUS" and msg.current_battery >= 0:
            counts[t] += 1
            bat = next(bats, None)
            if bat is None:
                fail("fewer BAT than SYS_STATUS with a current")
            close(bat.Curr, msg.current_battery / 100.0, 1e-4, "BAT.Curr")
            close(bat.Volt, msg.voltage_battery / 1000.0, 1e-4, "BAT.Volt")
    if next(sims, None) is not None:
        fail("more SIM than SIMSTATE")
    if next(bats, None) is not None:
        fail("more BAT than SYS_STATUS with a current")
    names = {10: "ArduRover", 2: "ArduCopter", 1: "ArduPlane"}
    firmware = b["MSG"][0].Message
    if vehicle in names and names[vehicle] not in firmware:
        fail(f"MSG {firmware!r} for HEARTBEAT type {vehicle}")
    if min(v for k, v in counts.items() if k != "SYS_STATUS") == 0:
        fail(f"nothing compared: {counts}")
    print(f"check_bin: {bin_path} matches {tlog_path}: {counts}, firmware {firmware!r}")


if __name__ == "__main__":
    main()
