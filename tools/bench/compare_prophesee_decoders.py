#!/usr/bin/env python3
"""Decode speed of Prophesee RAW (EVT 2.0, EVT 3.0) and DAT files: ereformer against the Python
packages faery, expelliarmus and evt3.

Each input file's data words are repeated after its header into a temporary file of about
--target-mib MiB (so that every library decodes enough events to be timed), then each library
decodes that file again and again for at least --seconds. Rates are events per second of this
process's CPU time (on a shared machine the wall clock also counts other people's work; it is
shown too).

The Rust figure comes from the `prophesee_decode` bench (`cargo bench -p ereformer-core --bench
prophesee_decode -- FILE...`, one JSON object per line), given as --rust-json FILE, or as
--rust ENCODING=EVENTS_PER_S, or measured here with --rust-bin PATH_TO_THE_BENCH_BINARY (under
target/release/deps/prophesee_decode-*) on the same temporary files.

    python3 -m venv /tmp/venv-prophesee
    /tmp/venv-prophesee/bin/pip install faery==0.7.1 expelliarmus==1.1.12 evt3==0.4.1 numpy
    /tmp/venv-prophesee/bin/python tools/bench/compare_prophesee_decoders.py \
        shared/fixtures/formats/{evt3_vga.raw,evt2_gen3.raw,cd_vga.dat} --rust-bin target/release/deps/prophesee_decode-HASH

Library notes (found while building the fixtures): expelliarmus rejects EXT_TRIGGER words in EVT
3.0, so for an EVT3 file with triggers it decodes a copy without them (marked in the table);
faery's EVT decoder needs a sensor size for files that state none (640x480 is passed); evt3 reads
EVT 3.0 only.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def read_header(data: bytes) -> tuple[int, dict[str, str]]:
    """Length of the `%` header (new style up to `% end`, old style up to the first byte that
    does not start a `%` line) and its key/values."""
    pos, keys = 0, {}
    while pos < len(data) and data[pos : pos + 1] == b"%":
        end = data.find(b"\n", pos)
        end = len(data) if end < 0 else end + 1
        line = data[pos:end].decode("utf-8", "replace").strip()[1:].strip()
        pos = end
        if line == "end":
            break
        key, _, value = line.partition(" ")
        keys[key.lower()] = value.strip()
    return pos, keys


def encoding_of(path: Path, keys: dict[str, str]) -> str:
    if path.suffix.lower() == ".dat" or "version" in keys and "evt" not in keys:
        return "dat"
    fmt = keys.get("format", "").split(";")[0].upper()
    if fmt:
        return {"EVT2": "evt2", "EVT21": "evt21", "EVT3": "evt3"}.get(fmt, fmt.lower())
    return {"2.0": "evt2", "2.1": "evt21", "3.0": "evt3"}.get(keys.get("evt", ""), "unknown")


def word_bytes(encoding: str) -> int:
    return {"evt3": 2, "evt2": 4}.get(encoding, 8)


def sensor_size(keys: dict[str, str]) -> tuple[int, int] | None:
    fmt = dict(p.split("=", 1) for p in keys.get("format", "").split(";")[1:] if "=" in p)
    if "width" in fmt and "height" in fmt:
        return int(fmt["width"]), int(fmt["height"])
    if "geometry" in keys and "x" in keys["geometry"]:
        w, h = keys["geometry"].split("x", 1)
        return int(w), int(h)
    if "width" in keys and "height" in keys:
        return int(keys["width"]), int(keys["height"])
    return None


def repeated_copy(src: Path, out_dir: Path, target_bytes: int, drop_triggers: bool = False) -> Path:
    """Header + data words repeated to about target_bytes (whole words only). For DAT the two
    type/size bytes stay in the header part."""
    data = src.read_bytes()
    header_len, keys = read_header(data)
    enc = encoding_of(src, keys)
    if enc == "dat":
        header_len += 2
    head, body = data[:header_len], data[header_len:]
    wb = word_bytes(enc)
    body = body[: len(body) // wb * wb]
    if drop_triggers and enc == "evt3":
        kept = [w for w in struct.unpack(f"<{len(body) // 2}H", body) if w >> 12 != 0xA]
        body = struct.pack(f"<{len(kept)}H", *kept)
    copies = max(1, target_bytes // max(1, len(body)))
    suffix = "_notrig" if drop_triggers else ""
    out = out_dir / f"{src.stem}_x{copies}{suffix}{src.suffix}"
    with open(out, "wb") as f:
        f.write(head)
        for _ in range(copies):
            f.write(body)
    return out


class quiet_stderr:
    """Silences the C-level stderr of a library (expelliarmus warns on every repeated copy)."""

    def __enter__(self):
        sys.stderr.flush()
        self.saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)

    def __exit__(self, *exc):
        os.dup2(self.saved, 2)
        os.close(self.saved)


def timed(fn, seconds: float) -> tuple[int, float, float]:
    """(events per call, cpu seconds per call, wall seconds per call)."""
    n = fn()  # warm-up, page cache
    calls, c0, w0 = 0, time.process_time(), time.perf_counter()
    while True:
        m = fn()
        calls += 1
        if m != n:
            raise RuntimeError(f"event count changed between runs ({n} then {m})")
        if time.perf_counter() - w0 >= seconds:
            break
    return n, (time.process_time() - c0) / calls, (time.perf_counter() - w0) / calls


def lib_faery(path: Path, enc: str, size):
    import faery

    dims = size or (640, 480)
    if enc == "dat":
        return lambda: sum(len(p) for p in faery.dat.Decoder(str(path), dims, None))
    return lambda: sum(len(p["events"]) for p in faery.evt.Decoder(str(path), dims, None))


def lib_expelliarmus(path: Path, enc: str, size):
    import expelliarmus

    name = {"evt2": "EVT2", "evt3": "EVT3", "dat": "DAT"}.get(enc)
    if name is None:
        return None
    return lambda: len(expelliarmus.Wizard(name, str(path), buff_size=1 << 16).read())


def lib_evt3(path: Path, enc: str, size):
    if enc != "evt3":
        return None
    import evt3

    return lambda: len(evt3.decode_file(str(path)))


def rust_results(args, files: list[tuple[Path, Path, str]]) -> dict[str, dict]:
    """Rust figures by encoding (and by original file name)."""
    out: dict[str, dict] = {}
    lines: list[str] = []
    if args.rust_json:
        lines += Path(args.rust_json).read_text().splitlines()
    if args.rust_bin:
        cmd = [args.rust_bin, *[str(rep) for _, rep, _ in files], "--seconds", str(args.seconds)]
        lines += subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()
    for line in lines:
        line = line.strip()
        if not line.startswith("{"):
            continue
        r = json.loads(line)
        key = Path(r.get("file", "")).name
        out[key] = r
        out.setdefault(r.get("encoding", ""), r)
    for item in args.rust or []:
        enc, _, value = item.partition("=")
        out[enc] = {"encoding": enc, "events_per_cpu_s": float(value), "events": None}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", type=Path, help="RAW / DAT files")
    ap.add_argument("--seconds", type=float, default=0.5, help="time each library at least this long")
    ap.add_argument("--target-mib", type=float, default=64, help="size of the repeated copy")
    ap.add_argument("--rust-json", help="JSON lines printed by the prophesee_decode bench")
    ap.add_argument("--rust-bin", help="the prophesee_decode bench binary: run it on the same copies")
    ap.add_argument("--rust", action="append", metavar="ENCODING=EVENTS_PER_S",
                    help="a Rust figure given by hand (events per CPU second)")
    ap.add_argument("--json", help="also write the rows as JSON here")
    args = ap.parse_args()

    rows = []
    with tempfile.TemporaryDirectory(prefix="prophesee_bench_") as tmp:
        tmpdir = Path(tmp)
        files = []
        for f in args.files:
            data = f.read_bytes()
            _, keys = read_header(data)
            enc = encoding_of(f, keys)
            files.append((f, repeated_copy(f, tmpdir, int(args.target_mib * (1 << 20))), enc))
        rust = rust_results(args, files)
        for src, rep, enc in files:
            _, keys = read_header(rep.read_bytes()[:65536])
            size = sensor_size(keys)
            r = rust.get(rep.name) or rust.get(src.name) or rust.get(enc)
            base = None
            if r is not None:
                base = r.get("events_per_cpu_s") or r.get("events_per_s")
                rows.append(dict(file=src.name, encoding=enc, library="ereformer (Rust)", note="",
                                 events=r.get("events_per_pass", r.get("events")), cpu_rate=base,
                                 wall_rate=r.get("events_per_s")))
            for name, make in [("faery 0.7.1", lib_faery), ("expelliarmus 1.1.12", lib_expelliarmus),
                               ("evt3 0.4.1", lib_evt3)]:
                target, note = rep, ""
                try:
                    fn = make(target, enc, size)
                    if fn is None:
                        continue
                    if name.startswith("expelliarmus") and enc == "evt3":
                        # It stops at EXT_TRIGGER words; time it on a copy without them.
                        target = repeated_copy(src, tmpdir, int(args.target_mib * (1 << 20)), True)
                        fn, note = make(target, enc, size), "copy without EXT_TRIGGER words"
                    with quiet_stderr():
                        n, cpu, wall = timed(fn, args.seconds)
                    rows.append(dict(file=src.name, encoding=enc, library=name, note=note,
                                     events=n, cpu_rate=n / cpu if cpu > 0 else None, wall_rate=n / wall))
                except Exception as e:  # a library that refuses a file is a result, not a crash
                    rows.append(dict(file=src.name, encoding=enc, library=name,
                                     note=f"error: {type(e).__name__}: {e}"[:80], events=None,
                                     cpu_rate=None, wall_rate=None))
            for row in rows:
                if row["file"] == src.name and base and row["cpu_rate"]:
                    row["vs_rust"] = row["cpu_rate"] / base

    def fmt(v, scale=1e6):
        return f"{v / scale:9.1f}" if isinstance(v, (int, float)) else f"{'-':>9}"

    fw = max([len("file")] + [len(r["file"]) for r in rows])
    print(f"{'file':<{fw}} {'enc':<5} {'library':<20} {'events':>11} {'Mev/s cpu':>9} {'Mev/s wall':>10} "
          f"{'vs Rust':>7}  note")
    for r in rows:
        vs = r.get("vs_rust")
        print(f"{r['file']:<{fw}} {r['encoding']:<5} {r['library']:<20} "
              f"{r['events'] if r['events'] is not None else '-':>11} {fmt(r['cpu_rate'])} "
              f"{fmt(r['wall_rate']):>10} {f'{vs:7.2f}' if vs else '      -'}  {r['note']}")
    print(f"(machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; rates per CPU second of"
          " the decoding process, wall clock beside)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
