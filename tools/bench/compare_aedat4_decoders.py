#!/usr/bin/env python3
"""Decode speed of AEDAT 4.0 readers on one file, in events per second.

Each library decodes the whole file repeatedly (the file stays in the page cache) for at least
``--min-seconds``; the events of the first event stream are counted, and each library's count
must equal the first one's. The Rust decoder (ereformer-core ``Aedat4Stream``) is measured by its
own bench; pass its figure with ``--rust`` so one run prints them side by side.

    python tools/bench/compare_aedat4_decoders.py FILE.aedat4 [--rust EVENTS_PER_S]

Libraries (each skipped with a note when not installed): ``aedat`` (2.3.0), ``faery`` (0.7.1,
its ``faery.aedat.Decoder`` packet reader), ``dv_processing`` (``MonoCameraRecording``).
"""

from __future__ import annotations

import argparse
import time
from typing import Callable


def decode_aedat(path: str) -> int:
    import aedat

    n = 0
    decoder = aedat.Decoder(path)
    stream = next(i for i, s in decoder.id_to_stream().items() if s["type"] == "events")
    for packet in decoder:
        if packet["stream_id"] == stream and "events" in packet:
            n += len(packet["events"])
    return n


def decode_faery(path: str) -> int:
    import faery

    n = 0
    decoder = faery.aedat.Decoder(path)
    track = next(t.id for t in decoder.tracks() if t.data_type == "events")
    for t, packet in decoder:
        if t.id == track:
            n += len(packet)
    return n


def decode_dv_processing(path: str) -> int:
    import dv_processing as dv

    n = 0
    reader = dv.io.MonoCameraRecording(path)
    while True:
        batch = reader.getNextEventBatch()
        if batch is None:
            break
        n += len(batch)
    return n


LIBRARIES: list[tuple[str, Callable[[str], int]]] = [
    ("aedat", decode_aedat),
    ("faery", decode_faery),
    ("dv_processing", decode_dv_processing),
]


def measure(decode: Callable[[str], int], path: str, min_seconds: float) -> tuple[int, int, float]:
    """(events per run, runs, seconds) over at least `min_seconds` and 3 runs."""
    events = decode(path)  # warm-up: imports, page cache
    runs = 0
    start = time.perf_counter()
    while True:
        if decode(path) != events:
            raise RuntimeError("event count changed between runs")
        runs += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds and runs >= 3:
            return events, runs, elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="an AEDAT 4.0 file")
    parser.add_argument("--rust", type=float, help="the Rust decoder's events/s, for the table")
    parser.add_argument("--min-seconds", type=float, default=0.5, help="per library (default 0.5)")
    args = parser.parse_args()

    rows: list[tuple[str, float, str]] = []
    reference = None
    for name, decode in LIBRARIES:
        try:
            events, runs, seconds = measure(decode, args.path, args.min_seconds)
        except ImportError as e:
            print(f"{name}: not installed ({e.name})")
            continue
        except Exception as e:  # a library that cannot read the file is reported, not fatal
            print(f"{name}: failed: {type(e).__name__}: {e}")
            continue
        if reference is None:
            reference = events
        elif events != reference:
            print(f"{name}: WARNING: {events} events, {reference} from the first library")
        rate = events * runs / seconds
        rows.append((name, rate, f"{events} events x {runs} runs in {seconds:.2f} s"))
    if args.rust is not None:
        rows.insert(0, ("ereformer (Rust)", args.rust, "from its own bench"))
    base = rows[0][1] if rows else 0.0
    print(f"{'decoder':<18} {'events/s':>14} {'vs first':>9}  detail")
    for name, rate, detail in rows:
        ratio = f"{rate / base:.2f}x" if base else "-"
        print(f"{name:<18} {rate:>14,.0f} {ratio:>9}  {detail}")


if __name__ == "__main__":
    main()
