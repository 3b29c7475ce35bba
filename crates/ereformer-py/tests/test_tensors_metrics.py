"""Representations against `tiny_events.safetensors` (exact for frame and histogram,
|a − b| ≤ 1e-5·max(1, |b|) otherwise) and metrics against its reference `metrics` (1e-6
relative, 1e-7 absolute floor for the *_median_diff keys)."""

from __future__ import annotations

import numpy as np
import pytest

import ereformer
from ereformer import representations as R


def _bins(tensors, meta):
    """The golden bins' events (in-sensor, [start, end))."""
    w, h = int(meta["sensor_width"]), int(meta["sensor_height"])
    t, x, y, p = (tensors[f"events.{k}"] for k in "txyp")
    inside = (x < w) & (y < h)
    out = []
    for k, (s, e) in enumerate(zip(tensors["bins.start_us"], tensors["bins.end_us"])):
        m = inside & (t >= s) & (t < e)
        assert m.sum() == tensors["bins.num_events"][k]
        ev = np.zeros(int(m.sum()), dtype=ereformer.EVENT_DTYPE)
        ev["t"], ev["x"], ev["y"], ev["p"] = t[m], x[m], y[m], p[m]
        out.append((int(s), int(e), ev))
    return (w, h), out


def _close(got, want):
    assert got.shape == want.shape and got.dtype == np.float32
    assert np.all(np.abs(got - want) <= 1e-5 * np.maximum(1.0, np.abs(want)))


def test_frame_and_histogram_exact(tiny_events):
    tensors, meta = tiny_events
    sensor, bins = _bins(tensors, meta)
    for k, (_, _, ev) in enumerate(bins):
        np.testing.assert_array_equal(R.histogram(ev, sensor), tensors["histogram"][k])
        # The golden frame is the top-left of the MVSEC crop of a placed 260x346 canvas.
        placed = ev.copy()
        placed["x"] += 121
        placed["y"] += 33
        f = R.frame(placed, (346, 260), crop="mvsec")
        assert f.shape == (3, 224, 224)
        np.testing.assert_array_equal(f[:, :64, :96], tensors["frame"][k])
        plain = R.frame(ev, sensor)
        np.testing.assert_array_equal(plain, tensors["frame"][k])


def test_voxel_and_time_surface(tiny_events):
    tensors, meta = tiny_events
    sensor, bins = _bins(tensors, meta)
    for k, (_, end, ev) in enumerate(bins):
        _close(R.voxel_grid(ev, sensor, bins=5, normalize=False), tensors["voxel5.raw"][k])
        _close(R.voxel_grid(ev, sensor), tensors["voxel5.normalized"][k])
        _close(R.build("voxel", ev, sensor), tensors["voxel5.normalized"][k])
        # Memory across bins = every event since the start, evaluated at the bin's end.
        since_start = np.concatenate([b[2] for b in bins[: k + 1]])
        _close(R.time_surface(since_start, sensor, t_ref_us=end), tensors["time_surface"][k])


def test_representation_errors():
    ev = (np.array([0]), np.array([1]), np.array([1]), np.array([1]))
    with pytest.raises(ereformer.TensorsError, match="unknown representation"):
        R.build("rgb", ev, (4, 4))
    with pytest.raises(ereformer.TensorsError, match="does not fit"):
        R.frame(ev, (4, 4), crop=(0, 8, 0, 2))
    with pytest.raises(ValueError):
        R.voxel_grid(ev, (4, 4), bins=0)
    assert issubclass(ereformer.TensorsError, ValueError)


def _check_metrics(got, reference):
    assert len(reference) == 56
    assert got["frames"] == 3
    for name, want in reference.items():
        value = got[name.lstrip("_")]
        floor = 1e-7 if name.endswith("median_diff") else 0.0
        assert abs(value - want) <= max(1e-6 * abs(want), floor), (name, value, want)


def test_metrics_match_the_reference(tiny_events):
    tensors, meta = tiny_events
    pred, target = tensors["depth.pred"], tensors["depth.target"]
    got = ereformer.evaluate(pred, target)
    assert len(got) == 57
    _check_metrics(got, meta["metrics"])
    # [N, 1, H, W] (as test.py writes) and float64 give the same.
    again = ereformer.evaluate(pred[:, None].astype(np.float64), target[:, None])
    assert again == got
    # One frame at a time: [H, W].
    one = ereformer.evaluate(pred[0], target[0])
    assert one["frames"] == 1


def test_constant_baseline_is_scored_beside_the_prediction(tiny_events):
    tensors, _ = tiny_events
    pred, target = tensors["depth.pred"], tensors["depth.target"]
    got = ereformer.evaluate(pred, target, constant_baseline=0.4)
    assert {k: v for k, v in got.items() if k != "baseline"} == ereformer.evaluate(pred, target)
    baseline = got["baseline"]
    assert baseline["constant_normalized"] == pytest.approx(0.4)
    assert baseline["constant_m"] == pytest.approx(80.0 * np.exp(3.70378 * (0.4 - 1.0)), rel=1e-5)
    by_hand = ereformer.evaluate(np.full_like(pred, 0.4), target)
    for name, value in by_hand.items():
        other = baseline["metrics"][name]
        assert (np.isnan(value) and np.isnan(other)) or other == pytest.approx(value, rel=1e-9), name


def test_metrics_errors():
    a = np.zeros((2, 4, 5), np.float32)
    with pytest.raises(ereformer.EvalError):
        ereformer.evaluate(a, np.zeros((2, 5, 4), np.float32))
    with pytest.raises(ereformer.EvalError):
        ereformer.evaluate(a, np.zeros((3, 4, 5), np.float32))
    with pytest.raises(TypeError):
        ereformer.evaluate(a.astype(np.int32), a)
    with pytest.raises(ValueError):
        ereformer.evaluate(a, a, units="feet")
    empty = ereformer.evaluate(np.full((4, 4), 0.5, np.float32), np.full((4, 4), np.nan, np.float32))
    assert np.isnan(empty["abs_rel_diff"])
