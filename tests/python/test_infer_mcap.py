"""`ereformer infer` output, decoded by the reference tooling (Python `mcap` + `mcap-ros2-support`),
equals the engine's own output written as `.npy` for the same bins.

Runs the `ereformer` binary that `cargo test` built (CARGO_TARGET_DIR honoured; else `cargo run`)
on the bundled DAVIS346 recording with untrained tiny weights, once to MCAP and once to npy.
"""

import os
import pathlib
import subprocess

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

REPO = pathlib.Path(__file__).resolve().parents[2]
RECORDING = REPO / "examples" / "recordings" / "davis346_dvs_ros1.mcap"


def _built(kind, name):
    """A binary cargo already built (`cargo test` builds bins and examples), else None."""
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    path = target / "debug" / kind / name if kind else target / "debug" / name
    return path if path.exists() else None


def ereformer(*args):
    binary = _built(None, "ereformer")
    command = [str(binary)] if binary else ["cargo", "run", "--quiet", "-p", "ereformer-cli", "--"]
    subprocess.run(
        [*command, *map(str, args)],
        cwd=REPO,
        env=os.environ.copy(),
        check=True,
    )


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    out = tmp_path_factory.mktemp("infer")
    weights = out / "tiny.safetensors"
    ereformer("init", "--preset", "tiny", "-o", weights)
    common = ["--weights", weights, "--crop", "60..200,100..300", "--end", "0.4", "-q"]
    ereformer("infer", RECORDING, *common, "-o", out / "depth.mcap", "--preview")
    ereformer("infer", RECORDING, *common, "-o", out / "npy", "--format", "npy")
    return out


def test_every_message_decodes_to_the_engine_output(outputs):
    stamps = [
        [int(v) for v in line.split()]
        for line in (outputs / "npy" / "timestamps.txt").read_text().splitlines()
        if line and not line.startswith("#")
    ]
    frames = {i: np.load(outputs / "npy" / f"{i:010d}.npy") for i, _ in stamps}
    with open(outputs / "depth.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        msgs = list(reader.iter_decoded_messages(topics=["/dvs/depth"]))
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert len(msgs) == len(stamps) == 8
    previous = 0
    for (schema, channel, message, img), (index, stamp) in zip(msgs, stamps):
        assert schema.name == "sensor_msgs/msg/Image"
        assert channel.message_encoding == "cdr"
        assert message.log_time == stamp > previous
        previous = stamp
        assert img.header.stamp.sec * 1_000_000_000 + img.header.stamp.nanosec == stamp
        assert (img.height, img.width, img.encoding) == (140, 200, "32FC1")
        got = np.frombuffer(bytes(img.data), dtype="<f4").reshape(140, 200)
        np.testing.assert_array_equal(got, frames[index].reshape(140, 200))
        assert np.isfinite(got).all() and got.min() >= 1.9 and got.max() <= 80.0
