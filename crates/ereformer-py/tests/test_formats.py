"""Every recording format through the package: `read_events`, `info`, `infer` and `Stream` on
the real files of `shared/fixtures/formats/` against their EXPECTED.json, and float-second
event times (`time_unit="s"`) as MVSEC users hold them."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

import ereformer
from conftest import FIXTURES, need

FORMATS = FIXTURES / "formats"
PACKED = np.dtype([("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")])

# name -> the format `read_events` reports
READABLE = {
    "prophesee_evt3_ros1.bag": "ros1_bag",
    "prophesee_evt3_db3": "rosbag2",
    "libcaer_rollover_db3": "rosbag2",
    "davis346_mcap_split": "rosbag2",
    "evt3_vga.raw": "prophesee_raw",
    "evt2_gen3.raw": "prophesee_raw",
    "damaged_truncated_evt2.raw": "prophesee_raw",
    "damaged_bad_geometry_evt3.raw": "prophesee_raw",
    "cd_vga.dat": "prophesee_dat",
    "davis346.aedat4": "aedat4",
    "dsec_events.h5": "hdf5",
    "mvsec_style.hdf5": "hdf5",
    "mvsec_sim_data.hdf5": "hdf5",
}


@pytest.fixture(scope="module")
def formats_expected():
    return json.loads(need(FORMATS / "EXPECTED.json").read_text())


def _sha(ev):
    packed = np.empty(len(ev), PACKED)
    for f in "txyp":
        packed[f] = ev[f]
    return hashlib.sha256(packed.tobytes()).hexdigest()


def test_read_events_every_format(formats_expected):
    for name, fmt in READABLE.items():
        want = formats_expected["files"][name]["topics"][0]
        with ereformer.read_events(FORMATS / name, chunk_events=40_000) as r:
            assert r.format == fmt, name
            chunks = list(r)
            warnings = r.warnings
            topic = r.topic
        ev = np.concatenate(chunks)
        assert len(ev) == want["events"], name
        assert int((ev["p"] == 1).sum()) == want["on"], name
        assert int(ev["t"][0]) == want["first_t_us"], name
        assert int(ev["t"][-1]) == want["last_t_us"], name
        assert _sha(ev) == want["sha256"], name
        assert topic == want.get("topic"), name
        truncated = formats_expected["files"][name]["outcome"] == "truncated"
        assert any("truncated" in w for w in warnings) == truncated, name


def test_info_every_format(formats_expected):
    for name in READABLE:
        want = formats_expected["files"][name]["topics"][0]
        got = ereformer.info(FORMATS / name)["topics"][0]
        for key in ("events", "on", "off", "triggers", "first_t_us", "last_t_us"):
            assert got[key] == want[key], (name, key)
        assert got["topic"] == want.get("topic"), name
        assert ("messages" in got) == ("messages" in want), name


def test_damaged_aedat4_raises_with_offset(formats_expected):
    want = formats_expected["files"]["damaged_packet_size.aedat4"]
    with pytest.raises(ereformer.EventsError) as e:
        list(ereformer.read_events(FORMATS / "damaged_packet_size.aedat4"))
    assert str(want["offset"]) in str(e.value)
    info = ereformer.info(FORMATS / "damaged_packet_size.aedat4")
    assert info["error"]["kind"] == want["error"]
    assert info["error"]["offset"] == want["offset"]
    with pytest.raises(ereformer.EventsError):
        ereformer.info(FORMATS / "damaged_packet_size.aedat4", strict=True)


def test_sensor_size_for_files_that_state_none():
    with ereformer.read_events(FORMATS / "dsec_events.h5", sensor_size=(1280, 720)) as r:
        assert r.sensor_size == (1280, 720)
    with ereformer.read_events(FORMATS / "dsec_events.h5") as r:
        w, h = r.sensor_size
        assert any("states no sensor size" in x for x in r.warnings)
        assert w <= 1280 and h <= 720


def test_infer_and_stream_on_a_raw_file(tmp_path, tiny_model_path):
    path = need(FORMATS / "evt3_vga.raw")
    model = ereformer.Model.load(tiny_model_path)
    summary = ereformer.infer(
        path, tmp_path / "out", weights=model, format="npy", units="normalized",
        resize=(48, 64), max_bins=4,
    )
    assert summary["bins"] == 4
    # The file's events pushed into a Stream give the same maps.
    stream = ereformer.Stream(model, (640, 480), 50_000, resize=(48, 64))
    frames = []
    with ereformer.read_events(path, chunk_events=20_000) as chunks:
        for ev in chunks:
            frames += stream.push(ev)
            if len(frames) >= 4:
                break
    assert len(frames) >= 4
    for f in frames[:4]:
        np.testing.assert_array_equal(f.depth[0], np.load(tmp_path / "out" / f"{f.index:010d}.npy"))
    windowed = ereformer.infer(
        path, tmp_path / "win", weights=model, format="npy", resize=(48, 64),
        start_us=100_000, end_us=300_000,
    )
    assert windowed["bins"] == 4 and windowed["events"] < summary["events"] * 2


def test_mvsec_float_seconds(tiny_model_path):
    """MVSEC rows `x, y, t (s), p (±1)` pushed as they are give what the integer-µs events give."""
    with ereformer.read_events(need(FORMATS / "mvsec_sim_data.hdf5")) as r:
        ev = np.concatenate(list(r))[:60_000]
    rows = np.empty((len(ev), 4), np.float64)
    rows[:, 0], rows[:, 1] = ev["x"], ev["y"]
    rows[:, 2] = ev["t"] / 1e6
    rows[:, 3] = np.where(ev["p"] == 1, 1.0, -1.0)
    t, x, y, p = ereformer.as_event_arrays(rows, time_unit="s")
    np.testing.assert_array_equal(t, ev["t"])
    np.testing.assert_array_equal(p, ev["p"])
    np.testing.assert_array_equal(x, ev["x"])
    model = ereformer.Model.load(tiny_model_path)
    a = ereformer.Stream(model, (128, 96), 50_000)
    fa = a.push(rows, time_unit="s") + a.flush()
    b = ereformer.Stream(model, (128, 96), 50_000)
    fb = b.push(ev) + b.flush()
    assert len(fa) == len(fb) > 2
    for u, v in zip(fa, fb):
        assert (u.start_us, u.end_us, u.num_events) == (v.start_us, v.end_us, v.num_events)
        np.testing.assert_array_equal(u.depth, v.depth)
    frame_s = ereformer.representations.frame(rows, (128, 96), time_unit="s")
    frame_us = ereformer.representations.frame(ev, (128, 96))
    np.testing.assert_array_equal(frame_s, frame_us)


def test_time_units_are_checked():
    t = np.array([0.5, 1.0])
    with pytest.raises(TypeError, match="time_unit='s'"):
        ereformer.as_event_arrays(t=t, x=[1, 2], y=[1, 2], p=[1, 0])
    with pytest.raises(ValueError, match="time_unit"):
        ereformer.as_event_arrays(t=t, x=[1, 2], y=[1, 2], p=[1, 0], time_unit="hours")
    with pytest.raises(ValueError, match="finite"):
        ereformer.as_event_arrays(t=[0.0, np.nan], x=[1, 2], y=[1, 2], p=[1, 0], time_unit="s")
    t_us, *_ = ereformer.as_event_arrays(t=[1.5e-3, 2.0], x=[1, 2], y=[1, 2], p=[1, 0], time_unit="ms")
    assert t_us.tolist() == [2, 2000]
    t_us, *_ = ereformer.as_event_arrays(t=[1499, 1501], x=[1, 2], y=[1, 2], p=[1, 0], time_unit="ns")
    assert t_us.tolist() == [1, 2]
