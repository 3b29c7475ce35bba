"""A job that fails midway keeps its finished bins and leaves the Model in a known state."""

from __future__ import annotations

import struct
from pathlib import Path
from typing import List, Tuple

import numpy as np
import pytest

import ereformer
from conftest import REPO_ROOT

DEMO = REPO_ROOT / "examples" / "recordings" / "davis346_dvs_ros1.mcap"


def _chunks(data: bytes) -> List[Tuple[int, int]]:
    """(offset, length) of the top-level Chunk records of an MCAP file."""
    at, found = 8, []
    while at + 9 <= len(data):
        op = data[at]
        (length,) = struct.unpack_from("<Q", data, at + 1)
        if op == 0x06:
            found.append((at, length))
        if op == 0x02:
            break
        at += 9 + length
    return found


def _damaged_demo(tmp_path: Path) -> Path:
    data = bytearray(DEMO.read_bytes())
    chunks = _chunks(bytes(data))
    at, length = chunks[len(chunks) * 2 // 3]
    middle = at + 9 + length // 2
    for i in range(middle, middle + 64):
        data[i] ^= 0xA5
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    return path


def test_an_error_midway_keeps_the_bins_and_resets_the_model(tmp_path, tiny_model_path):
    damaged = _damaged_demo(tmp_path)
    model = ereformer.Model.load(tiny_model_path)
    with pytest.raises(ereformer.IncompleteError) as caught:
        ereformer.infer(damaged, tmp_path / "out", weights=model, format="npy", resize=(48, 64))
    summary = caught.value.summary
    assert summary is not None
    assert summary["complete"] is False and summary["error"]
    assert "marked incomplete" in str(caught.value)
    bins = summary["bins"]
    assert 0 < bins < 20
    out = tmp_path / "out"
    assert len(list(out.glob("*.npy"))) == bins
    assert summary["error"] in (out / "INCOMPLETE").read_text()
    # The Model is reset, not left in the failed job's state, and runs the next job.
    assert model.steps_since_reset == 0
    whole = ereformer.infer(DEMO, tmp_path / "whole", weights=model, format="npy", resize=(48, 64))
    assert whole["complete"] is True and whole["error"] is None and whole["bins"] == 20
    assert not (tmp_path / "whole" / "INCOMPLETE").exists()
    # The bins kept are the ones the whole recording gives.
    for k in range(bins):
        name = f"{k:010d}.npy"
        np.testing.assert_array_equal(np.load(out / name), np.load(tmp_path / "whole" / name))
