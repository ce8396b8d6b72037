#!/usr/bin/env python3
"""Cuts fuzz seed corpora from sitl-logs/ and config/ into fuzz/corpus/<target>/.

The seeds are not committed (fuzz/corpus/ is ignored): this script makes them
on any checkout, and .ci/run calls it before fuzzing. Each tlog seed is a run
of whole records (a few kB) from one bundled log, taken at a few places; the
core seeds are the same runs behind the core harness's 2-byte big-endian
length prefix (see tests/it/harness.rs); the config seeds are the shipped
TOML files; the binlog seeds are the head of each bundled .bin (its FMT
records and the first messages) and, after those FMT records, runs of
records from a few places.
"""
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
SEED_BYTES = {"tlog": 4096, "core": 16384, "binlog": 8192}
PLACES = (0.0, 0.3, 0.6, 0.9)


def record_starts(data):
    """Offsets of the records of a clean tlog (8-byte time, then a packet)."""
    starts, p = [], 0
    while p + 10 <= len(data):
        stx, n = data[p + 8], data[p + 9]
        if stx == 0xFE:
            size = 8 + 6 + n + 2
        elif stx == 0xFD:
            size = 8 + 10 + n + 2 + (13 if data[p + 10] & 1 else 0)
        else:
            break
        starts.append(p)
        p += size
    return starts


def cut(data, starts, at, size):
    """Whole records from the one at fraction `at` of the log, up to `size` bytes."""
    i = min(int(at * len(starts)), len(starts) - 1)
    begin = starts[i]
    end = begin
    for s in starts[i + 1:]:
        if s - begin > size:
            break
        end = s
    return data[begin:end]


def bin_record_starts(data):
    """Offsets of the records of a clean DataFlash log, and where its FMTs end."""
    lengths = {0x80: 89}
    starts, p, fmt_end = [], 0, 0
    while p + 3 <= len(data) and data[p:p + 2] == b"\xa3\x95":
        kind = data[p + 2]
        size = lengths.get(kind)
        if size is None or p + size > len(data):
            break
        if kind == 0x80:
            lengths[data[p + 3]] = data[p + 4]
            fmt_end = p + size
        starts.append(p)
        p += size
    return starts, fmt_end


def main():
    out = ROOT / "fuzz" / "corpus"
    for target in ("tlog", "core", "config", "binlog"):
        (out / target).mkdir(parents=True, exist_ok=True)
    n = 0
    for log in sorted((ROOT / "sitl-logs").glob("*.tlog")):
        data = log.read_bytes()
        starts = record_starts(data)
        if not starts:
            continue
        for k, at in enumerate(PLACES):
            seed = cut(data, starts, at, SEED_BYTES["tlog"])
            (out / "tlog" / f"{log.stem}_{k}").write_bytes(seed)
            seed = cut(data, starts, at, SEED_BYTES["core"])
            prefixed = len(seed).to_bytes(2, "big") + seed
            (out / "core" / f"{log.stem}_{k}").write_bytes(prefixed)
            n += 2
    for log in sorted((ROOT / "sitl-logs").glob("*.bin")):
        data = log.read_bytes()
        starts, fmt_end = bin_record_starts(data)
        if not starts:
            continue
        size = SEED_BYTES["binlog"]
        (out / "binlog" / f"{log.stem}_head").write_bytes(data[:size])
        n += 1
        for k, at in enumerate(PLACES):
            run = cut(data, starts, at, size)
            (out / "binlog" / f"{log.stem}_{k}").write_bytes(data[:fmt_end] + run)
            n += 1
    for toml in sorted((ROOT / "config").rglob("*.toml")):
        (out / "config" / toml.name).write_bytes(toml.read_bytes())
        n += 1
    print(f"fuzz_seeds: {n} seeds in {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
