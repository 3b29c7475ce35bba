#!/usr/bin/env python3
"""Reading speed of the Python `rosbags` library (0.11.9) on the ROS 1 bag and rosbag2
fixtures, to compare with ereformer's own container readers in the same run.

    python3 -m venv /tmp/venv-ros && /tmp/venv-ros/bin/pip install rosbags==0.11.9
    /tmp/venv-ros/bin/python tools/bench/compare_rosbag_readers.py \
        [--fixtures shared/fixtures/formats] [--reps 20] \
        [--rust-cmd 'cargo test --release -p ereformer-core --lib containers -- --ignored --nocapture bench_']

For each recording it times, per full pass (best of --reps):
  read         every raw message (rosbags' Reader.messages()), the bytes only;
  read+deser   the same plus rosbags' typestore deserialisation of each EventPacket (the
               `events` payload stays an opaque byte array: rosbags decodes no EVT3/libcaer).
events/s is the file's CD event count (EXPECTED.json) divided by the pass time, so that it
lines up with the Rust numbers, where read+decode does decode every event.

--rust-cmd runs the Rust side first (its ignored bench tests print the same columns) so both
come from one run on one machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

EVENT_PACKET = """\
std_msgs/Header header
uint32 height
uint32 width
uint64 seq
uint64 time_base
string encoding
bool is_bigendian
uint8[] events
"""
TYPE = 'event_camera_msgs/msg/EventPacket'

RECORDINGS = [
    ('prophesee_evt3_ros1.bag', 'ros1'),
    ('prophesee_evt3_db3', 'ros2'),
    ('libcaer_rollover_db3', 'ros2'),
    ('davis346_mcap_split', 'ros2'),
]


def typestore(kind: str):
    store = get_typestore(Stores.ROS1_NOETIC if kind == 'ros1' else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(EVENT_PACKET, TYPE))
    return store


def one_pass(path: Path, kind: str, store, deserialize: bool) -> int:
    """Reads every message once; returns the number of messages."""
    n = 0
    reader_cls = Reader1 if kind == 'ros1' else Reader2
    with reader_cls(path) as reader:
        for conn, _t, raw in reader.messages():
            n += 1
            if deserialize and conn.msgtype == TYPE:
                if kind == 'ros1':
                    store.deserialize_ros1(raw, TYPE)
                else:
                    store.deserialize_cdr(raw, TYPE)
    return n


def main() -> int:
    here = Path(__file__).resolve()
    default = here.parents[2] / '..' / 'shared' / 'fixtures' / 'formats'
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--fixtures', type=Path, default=default)
    ap.add_argument('--reps', type=int, default=20)
    ap.add_argument('--rust-cmd', default=None, help='shell command printing the Rust numbers')
    args = ap.parse_args()

    if args.rust_cmd:
        print(f'== Rust: {args.rust_cmd}', flush=True)
        out = subprocess.run(args.rust_cmd, shell=True, capture_output=True, text=True, check=False)
        lines = [ln for ln in out.stdout.splitlines() if 'msg/s' in ln]
        print('\n'.join(lines) if lines else out.stdout + out.stderr, flush=True)

    expected = json.loads((args.fixtures / 'EXPECTED.json').read_text())['files']
    import rosbags  # noqa: PLC0415

    version = getattr(rosbags, '__version__', None)
    if version is None:
        from importlib.metadata import version as v  # noqa: PLC0415

        version = v('rosbags')
    print(f'== Python rosbags {version} (best of {args.reps})', flush=True)
    for name, kind in RECORDINGS:
        path = args.fixtures / name
        if not path.exists():
            print(f'{name}: missing, skipped')
            continue
        exp = expected[name]['topics'][0]
        store = typestore(kind)
        for deserialize in (False, True):
            best = float('inf')
            for _ in range(args.reps):
                t0 = time.perf_counter()
                n = one_pass(path, kind, store, deserialize)
                best = min(best, time.perf_counter() - t0)
            assert n == exp['messages'], (name, n)
            label = 'read+deser' if deserialize else 'read'
            print(
                f'{name:34} {label:16} {best * 1e3:8.2f} ms  {n / best:10.0f} msg/s  '
                f'{exp["events"] / best / 1e6:8.1f} Mev/s'
            )
    return 0


if __name__ == '__main__':
    sys.exit(main())
