"""The MCAP depth writer, decoded by the reference tooling: Python `mcap` + `mcap-ros2-support`.

Runs `cargo run -p ereformer-core --example write_depth_mcap -- OUTDIR` (honouring
CARGO_TARGET_DIR), then decodes every message with the schema text the file carries and compares
it with the `.npy` copy of the frame the example writes beside it.

    pip install mcap mcap-ros2-support numpy pytest
    pytest tests/python/test_output_mcap.py
"""

import inspect
import os
import pathlib
import subprocess

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

REPO = pathlib.Path(__file__).resolve().parents[2]
FRAMES = 4
T0 = 1_700_000_000_250_000_000
PERIOD = 248_000_000


def _built(kind, name):
    """A binary cargo already built (`cargo test` builds bins and examples), else None."""
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    path = target / "debug" / kind / name if kind else target / "debug" / name
    return path if path.exists() else None


@pytest.fixture(scope="module")
def outdir(tmp_path_factory):
    out = tmp_path_factory.mktemp("depth")
    example = _built("examples", "write_depth_mcap")
    command = [str(example)] if example else ["cargo", "run", "--quiet", "-p", "ereformer-core", "--example", "write_depth_mcap", "--"]
    subprocess.run(
        [*command, str(out)],
        cwd=REPO,
        env=os.environ.copy(),
        check=True,
    )
    return out


def expected_frames(outdir):
    exp = outdir / "expected"
    frames = [np.load(exp / f"{k:010d}.npy") for k in range(FRAMES)]
    stamps = [int(line.split()[1]) for line in (exp / "timestamps.txt").read_text().splitlines()]
    assert stamps == [T0 + k * PERIOD for k in range(FRAMES)]
    return frames, stamps


def decoded(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        msgs = list(reader.iter_decoded_messages())
    return header, summary, msgs


def test_metres_and_preview(outdir):
    frames, stamps = expected_frames(outdir)
    header, summary, msgs = decoded(outdir / "depth.mcap")
    assert header.profile == "ros2"
    # Seekable: chunk indexes (zstd), message indexes, statistics.
    assert summary is not None and summary.statistics.message_count == 2 * FRAMES
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(c.message_index_offsets for c in summary.chunk_indexes)
    depth = [m for m in msgs if m[1].topic == "/cam/depth"]
    preview = [m for m in msgs if m[1].topic == "/cam/depth/preview"]
    assert len(depth) == FRAMES and len(preview) == FRAMES
    for k, (schema, channel, message, img) in enumerate(depth):
        assert schema.name == "sensor_msgs/msg/Image" and schema.encoding == "ros2msg"
        assert channel.message_encoding == "cdr"
        assert message.data[:4] == b"\x00\x01\x00\x00"
        assert message.log_time == stamps[k] == message.publish_time
        assert img.header.stamp.sec * 1_000_000_000 + img.header.stamp.nanosec == stamps[k]
        assert img.header.frame_id == "cam_optical"
        assert (img.height, img.width, img.step) == (12, 16, 64)
        assert img.encoding == "32FC1" and img.is_bigendian == 0
        got = np.frombuffer(bytes(img.data), dtype="<f4").reshape(12, 16)
        np.testing.assert_array_equal(got, frames[k])  # NaN == NaN here
    for k, (_, _, message, img) in enumerate(preview):
        assert img.encoding == "rgb8"
        assert (img.height, img.width, img.step) == (12, 16, 48)
        rgb = np.frombuffer(bytes(img.data), dtype=np.uint8).reshape(12, 16, 3)
        # No depth is black; near is brighter than far (magma by inverse depth).
        nan = np.isnan(frames[k])
        assert (rgb[nan] == 0).all()
        lum = rgb.astype(int).sum(axis=2)
        assert lum[1, 0] > lum[11, 13]


def test_seek_by_time(outdir):
    """The summary's chunk and message indexes let a reader start in the middle."""
    _, stamps = expected_frames(outdir)
    with open(outdir / "depth.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        # `starting_at` replaced `start_time` in mcap 1.3; accept either.
        params = inspect.signature(reader.iter_decoded_messages).parameters
        start = {"starting_at" if "starting_at" in params else "start_time": stamps[2]}
        later = list(reader.iter_decoded_messages(topics=["/cam/depth"], **start))
    assert [m.log_time for _, _, m, _ in later] == stamps[2:]


def test_millimetres(outdir):
    frames, stamps = expected_frames(outdir)
    _, _, msgs = decoded(outdir / "depth_mm.mcap")
    assert len(msgs) == FRAMES
    for k, (_, channel, _, img) in enumerate(msgs):
        assert channel.topic == "/cam/depth"
        assert img.encoding == "16UC1" and img.step == 32 and img.is_bigendian == 0
        got = np.frombuffer(bytes(img.data), dtype="<u2").reshape(12, 16)
        with np.errstate(invalid="ignore"):
            want = np.where(np.isnan(frames[k]), 0, np.clip(np.round(frames[k] * 1000), 1, 65535))
        np.testing.assert_array_equal(got, want.astype(np.uint16))
        assert got[0, 15] == 65535
