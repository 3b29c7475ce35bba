#!/usr/bin/env python3
"""Events/s of HDF5 event reading: h5py (+ hdf5plugin for DSEC's Blosc) against ereformer's
reader, on the same files in the same run.

    python3 -m venv /tmp/venv-h5 && /tmp/venv-h5/bin/pip install h5py hdf5plugin numpy
    /tmp/venv-h5/bin/python tools/bench/compare_hdf5_readers.py \
        --rust 'target/release/examples/bench_hdf5' [--synthetic DIR] [FILE ...]

FILE defaults to the HDF5 fixtures in shared/fixtures/formats. `--synthetic DIR` also writes
two larger files there, built from the fixtures' real events: a DSEC `events.h5` of 10 M
events written as DSEC's own writer does (unlimited 1-D datasets, `chunks=True`, Blosc zstd
level 1 with bit shuffle, appended in slices) and an MVSEC `data.hdf5` of 4 M rows
(contiguous float64, as MVSEC ships them).

Both sides do the same work: every event's x, y, t (µs, with DSEC's t_offset added or MVSEC's
round(t·1e6)) and p, read in blocks of 65,536 events. Each file is read repeatedly until at
least `--min-seconds` have passed; the reported rate is events / (elapsed / runs). `--rust`
names a command run as `CMD FILE MIN_SECONDS`: a small release binary that opens FILE with
`events::formats::hdf5::open_events`, reads every batch, repeats until MIN_SECONDS have
passed, and prints one JSON line `{"events": N, "runs": R, "seconds": S, "events_per_s": E}`.
"""

import argparse
import json
import os
import shlex
import subprocess
import sys
import time

import h5py
import hdf5plugin  # noqa: F401  (registers the Blosc filter with h5py)
import numpy as np

BATCH = 1 << 16
HERE = os.path.dirname(os.path.abspath(__file__))
FIXTURES = os.path.join(HERE, "..", "..", "..", "shared", "fixtures", "formats")


def read_dsec(f):
    ev = f["events"]
    x, y, p, t = ev["x"], ev["y"], ev["p"], ev["t"]
    off = int(f["t_offset"][()])
    n = t.shape[0]
    total = 0
    for s in range(0, n, BATCH):
        e = min(n, s + BATCH)
        xs, ys, ps = x[s:e], y[s:e], p[s:e]
        ts = t[s:e].astype(np.int64) + off
        total += len(ts) + int(xs[:1].sum() + ys[:1].sum() + ps[:1].sum()) * 0
    return total


def read_mvsec(f, camera="davis/left"):
    ds = f[camera + "/events"]
    n = ds.shape[0]
    total = 0
    for s in range(0, n, BATCH):
        rows = ds[s : min(n, s + BATCH)]
        x = rows[:, 0].astype(np.uint16)
        y = rows[:, 1].astype(np.uint16)
        t = np.round(rows[:, 2] * 1e6).astype(np.int64)
        p = (rows[:, 3] > 0).astype(np.uint8)
        total += len(t) + int(x[:1].sum() + y[:1].sum() + p[:1].sum()) * 0
    return total


def h5py_rate(path, min_seconds):
    with h5py.File(path, "r") as f:
        reader = read_dsec if "events" in f and "x" in f["events"] else read_mvsec
    runs, events, start = 0, 0, time.perf_counter()
    while True:
        with h5py.File(path, "r") as f:
            events = reader(f)
        runs += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            break
    return {"events": events, "runs": runs, "seconds": elapsed, "events_per_s": events * runs / elapsed}


def rust_rate(cmd, path, min_seconds):
    out = subprocess.run(
        shlex.split(cmd) + [path, str(min_seconds)], check=True, capture_output=True, text=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def make_synthetic(folder):
    os.makedirs(folder, exist_ok=True)
    dsec_out = os.path.join(folder, "dsec_10M_events.h5")
    mvsec_out = os.path.join(folder, "mvsec_4M_data.hdf5")
    if not os.path.exists(dsec_out):
        with h5py.File(os.path.join(FIXTURES, "dsec_events.h5"), "r") as f:
            x, y, p = f["events/x"][:], f["events/y"][:], f["events/p"][:]
            t = f["events/t"][:].astype(np.int64)
            off = int(f["t_offset"][()])
        span = int(t[-1]) + 1
        reps = -(-10_000_000 // len(t))
        blosc = hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.BITSHUFFLE)
        with h5py.File(dsec_out, "w") as g:
            dsets = {}
            for name, dtype in (("x", "u2"), ("y", "u2"), ("p", "u1"), ("t", "u4")):
                dsets[name] = g.create_dataset(
                    "events/" + name, (0,), dtype, chunks=True, maxshape=(None,), **blosc
                )
            n = 0
            for r in range(reps):
                part = {"x": x, "y": y, "p": p, "t": (t + r * span).astype(np.uint32)}
                for name, data in part.items():
                    d = dsets[name]
                    d.resize((n + len(data),))
                    d[n:] = data
                n += len(t)
            tt = np.concatenate([t + r * span for r in range(reps)])
            ms = np.searchsorted(tt, np.arange(0, tt[-1] // 1000 + 1) * 1000, side="left")
            g.create_dataset("ms_to_idx", data=ms.astype(np.uint64), **blosc)
            g.create_dataset("t_offset", data=np.int64(off))
    if not os.path.exists(mvsec_out):
        with h5py.File(os.path.join(FIXTURES, "mvsec_sim_data.hdf5"), "r") as f:
            rows = f["davis/left/events"][:]
        reps = -(-4_000_000 // len(rows))
        span = rows[-1, 2] - rows[0, 2] + 1e-3
        big = np.concatenate([rows + np.array([0, 0, r * span, 0]) for r in range(reps)])
        with h5py.File(mvsec_out, "w") as g:
            g.create_dataset("davis/left/events", data=big)
    return [dsec_out, mvsec_out]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="*")
    ap.add_argument("--rust", help="command printing the Rust reader's rate for a file")
    ap.add_argument("--synthetic", help="folder for the two larger files (made once)")
    ap.add_argument("--min-seconds", type=float, default=0.5)
    args = ap.parse_args()
    files = args.files or [
        os.path.join(FIXTURES, n)
        for n in ("dsec_events.h5", "mvsec_style.hdf5", "mvsec_sim_data.hdf5")
    ]
    if args.synthetic:
        files += make_synthetic(args.synthetic)
    print(f"{'file':32} {'events':>10} {'h5py Mev/s':>11} {'rust Mev/s':>11} {'ratio':>6}")
    for path in files:
        h = h5py_rate(path, args.min_seconds)
        r = rust_rate(args.rust, path, args.min_seconds) if args.rust else None
        rr = r["events_per_s"] / 1e6 if r else float("nan")
        if r and r["events"] != h["events"]:
            print(f"  event counts differ: rust {r['events']}, h5py {h['events']}", file=sys.stderr)
        print(
            f"{os.path.basename(path):32} {h['events']:>10} {h['events_per_s'] / 1e6:>11.1f} "
            f"{rr:>11.1f} {rr / (h['events_per_s'] / 1e6):>6.2f}"
        )


if __name__ == "__main__":
    main()
