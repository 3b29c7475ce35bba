"""`read_events` and `info` against `shared/fixtures/EXPECTED.json`, and the event dtypes."""

from __future__ import annotations

import hashlib
import json
import subprocess

import numpy as np
import pytest

import ereformer
from conftest import FIXTURES, REPO_ROOT

PACKED = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])  # 13 bytes


def _files(expected, outcomes):
    return sorted(k for k, v in expected["files"].items() if v["outcome"] in outcomes)


def _read_all(path, topic):
    with ereformer.read_events(path, topic=topic, chunk_events=50_000) as r:
        chunks = list(r)
        warnings = r.warnings
    for c in chunks:
        assert c.dtype == ereformer.EVENT_DTYPE
    ev = np.concatenate(chunks) if chunks else np.empty(0, ereformer.EVENT_DTYPE)
    return ev, warnings


def test_fixture_counts(expected):
    names = _files(expected, ("ok", "truncated"))
    assert len(names) >= 20
    for name in names:
        want = expected["files"][name]
        for topic in want["topics"]:
            ev, warnings = _read_all(FIXTURES / name, topic["topic"])
            where = f"{name} {topic['topic']}"
            assert len(ev) == topic["events"], where
            if not len(ev):
                continue
            assert int((ev["p"] == 1).sum()) == topic["on"], where
            assert int((ev["p"] == 0).sum()) == topic["off"], where
            assert int(ev["t"][0]) == topic["first_t_us"], where
            assert int(ev["t"][-1]) == topic["last_t_us"], where
            assert int(ev["x"].astype(np.int64).sum()) == topic["sum_x"], where
            assert int(ev["y"].astype(np.int64).sum()) == topic["sum_y"], where
            assert sum(int(t) for t in ev["t"]) == int(topic["sum_t_us"]), where
            packed = np.empty(len(ev), PACKED)
            for f in "txyp":
                packed[f] = ev[f]
            assert hashlib.sha256(packed.tobytes()).hexdigest() == topic["sha256"], where
            assert bool(warnings) == (want["outcome"] == "truncated"), where


def test_damaged_files_raise_events_error_with_kind(expected):
    names = _files(expected, ("error",))
    assert names
    for name in names:
        want = expected["files"][name]
        with pytest.raises(ereformer.EventsError) as info:
            _read_all(FIXTURES / name, None)
        assert info.value.kind == want["error"], name
        if "offset" in want:
            assert info.value.offset == want["offset"], name
        assert isinstance(info.value, ereformer.EreformerError)
        assert ereformer.DecodingError is ereformer.EventsError


def test_chunks_and_reader_api(expected):
    path = FIXTURES / "davis346_dvs_cdr.mcap"
    if "davis346_dvs_cdr.mcap" not in expected["files"]:
        pytest.skip("fixture missing")
    r = ereformer.read_events(path, chunk_events=100_000)
    assert r.topic == "/dvs/events"
    assert r.sensor_size == (346, 260)
    sizes = [len(c) for c in r]
    assert sizes[:-1] == [100_000] * (len(sizes) - 1) and 0 < sizes[-1] <= 100_000
    assert sum(sizes) == 571266
    assert list(r) == []  # exhausted
    r.close()
    with pytest.raises(ereformer.EventsError) as e:
        ereformer.read_events(path, topic="/nope")
    assert e.value.kind == "topic_not_found"
    with pytest.raises(FileNotFoundError):
        ereformer.read_events(FIXTURES / "does_not_exist.mcap")


def test_info_matches_cli_json(expected):
    path = FIXTURES / "davis346_dvs_cdr.mcap"
    got = ereformer.info(path)
    assert got["topics"][0]["topic"] == "/dvs/events"
    assert got["topics"][0]["events"] == 571266
    assert got["error"] is None
    cli = REPO_ROOT / "target" / "debug" / "ereformer"
    import os

    target = os.environ.get("CARGO_TARGET_DIR")
    if target:
        cli = __import__("pathlib").Path(target) / "debug" / "ereformer"
    if cli.exists():
        out = subprocess.run([str(cli), "info", str(path), "--json"], capture_output=True, check=True)
        assert json.loads(out.stdout) == got
    damaged = ereformer.info(FIXTURES / "damaged_bad_chunk_crc.mcap")
    assert damaged["error"]["kind"] == "chunk_crc_mismatch"
    with pytest.raises(ereformer.EventsError):
        ereformer.info(FIXTURES / "damaged_bad_chunk_crc.mcap", strict=True)
    with pytest.raises(FileNotFoundError):
        ereformer.info(FIXTURES / "nope.mcap")


def test_foreign_dtypes_convert_alike():
    rng = np.random.default_rng(1)
    n = 100
    t = np.sort(rng.integers(0, 10_000, n))
    x = rng.integers(0, 32, n)
    y = rng.integers(0, 24, n)
    p = rng.integers(0, 2, n)
    tonic = np.zeros(n, dtype=[("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "?")])
    faery = np.zeros(n, dtype=[("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
    metavision = np.zeros(n, dtype=[("x", "<u2"), ("y", "<u2"), ("p", "<i2"), ("t", "<i8")])
    for a, pol in ((tonic, "p"), (faery, "on"), (metavision, "p")):
        a["t"], a["x"], a["y"], a[pol] = t, x, y, p
    want = ereformer.as_event_arrays((t, x, y, p))
    for a in (tonic, faery, metavision, {"t": t, "x": x, "y": y, "polarity": p * 2 - 1}):
        got = ereformer.as_event_arrays(a)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
    assert [a.dtype for a in want] == [np.int64, np.uint16, np.uint16, np.uint8]
    with pytest.raises(TypeError, match="integer microseconds"):
        ereformer.as_event_arrays((t * 1e-6, x, y, p))
    with pytest.raises(ValueError, match="polarity"):
        ereformer.as_event_arrays(np.zeros(3, dtype=[("t", "<i8"), ("x", "<u2"), ("y", "<u2")]))
    with pytest.raises(ValueError, match="length"):
        ereformer.as_event_arrays((t, x[:-1], y, p))
