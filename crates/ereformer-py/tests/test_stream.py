"""The streaming API equals the batch result (the core binner + tensor builder + engine on all
the events at once), however the events are split, and equals the offline job (`infer`)."""

from __future__ import annotations

import numpy as np
import pytest

import ereformer
from ereformer import representations as R
from conftest import FIXTURES, need


def _events(tensors):
    t, x, y, p = (tensors[f"events.{k}"] for k in "txyp")
    ev = np.zeros(len(t), dtype=ereformer.EVENT_DTYPE)
    ev["t"], ev["x"], ev["y"], ev["p"] = t, x, y, p
    return ev


def _batch(model, tensors, meta):
    """Bins from the golden boundaries, frames from `representations`, one step each."""
    w, h = int(meta["sensor_width"]), int(meta["sensor_height"])
    ev = _events(tensors)
    inside = (ev["x"] < w) & (ev["y"] < h)
    model.reset()
    out = []
    for s, e in zip(tensors["bins.start_us"], tensors["bins.end_us"]):
        b = ev[inside & (ev["t"] >= s) & (ev["t"] < e)]
        out.append((int(e), model.step(R.frame(b, (w, h)))))
    return out


def test_stream_equals_batch_whatever_the_split(tiny_events, tiny_model_path):
    tensors, meta = tiny_events
    sensor = (int(meta["sensor_width"]), int(meta["sensor_height"]))
    model = ereformer.Model.load(tiny_model_path)
    want = _batch(model, tensors, meta)
    ev = _events(tensors)
    rng = np.random.default_rng(0)
    for trial in range(3):
        stream = ereformer.Stream(model, sensor_size=sensor, bin_us=50_000)
        assert stream.input_shape == (3, 64, 96)
        cuts = np.sort(rng.integers(0, len(ev), 5 + trial * 20))
        frames = []
        for part in np.split(ev, cuts):
            frames += stream.push(part)
        frames += stream.flush()
        assert stream.finished
        assert [f.index for f in frames] == list(range(len(want)))
        assert frames[0].reset and not any(f.reset for f in frames[1:])
        assert [f.num_events for f in frames] == list(tensors["bins.num_events"])
        for f, (end, depth) in zip(frames, want):
            t, d = f  # unpacks as (end_us, depth)
            assert t == end == f.end_us and f.start_us == end - 50_000
            assert d.shape == (1, 64, 96)
            np.testing.assert_array_equal(d, depth[0] if depth.ndim == 4 else depth)
        with pytest.raises(ereformer.BinningError):
            stream.push(ev[:10])


def test_stream_input_forms_and_units(tiny_events, tiny_model_path):
    tensors, meta = tiny_events
    sensor = (int(meta["sensor_width"]), int(meta["sensor_height"]))
    model = ereformer.Model.load(tiny_model_path)
    ev = _events(tensors)
    a = ereformer.Stream(model, sensor, 50_000)
    fa = a.push(ev) + a.flush()
    b = ereformer.Stream(model, sensor, 50_000, units="metres")
    fb = b.push(t=ev["t"], x=ev["x"], y=ev["y"], p=ev["p"].astype(bool)) + b.flush()
    assert len(fa) == len(fb) == 3
    for x, y in zip(fa, fb):
        np.testing.assert_allclose(y.depth, ereformer.to_metres(x.depth), rtol=1e-6)
    c = ereformer.Stream(model, sensor, bin_events=5000)
    fc = c.push(ev) + c.flush()
    assert [f.num_events for f in fc][:-1] == [5000] * (len(fc) - 1)


def test_stream_errors(tiny_model_path):
    model = ereformer.Model.load(tiny_model_path)
    with pytest.raises(ereformer.EngineError, match="channels"):
        ereformer.Stream(model, (96, 64), representation="histogram")
    with pytest.raises(ereformer.BinningError):
        ereformer.Stream(model, (96, 64), bin_us=0)
    with pytest.raises(ereformer.BinningError):
        ereformer.Stream(model, (96, 64), stamps_us=[10, 5])
    with pytest.raises(ereformer.TensorsError):
        ereformer.Stream(model, (96, 64), representation="nope")
    with pytest.raises(ValueError):
        ereformer.Stream(model, (0, 64))
    with pytest.raises(TypeError):
        ereformer.Stream("model", (96, 64))  # type: ignore[arg-type]


def test_stream_equals_infer(tmp_path, tiny_model_path):
    path = need(FIXTURES / "davis346_dvs_cdr.mcap")
    model = ereformer.Model.load(tiny_model_path)
    seen = []
    summary = ereformer.infer(
        path,
        tmp_path / "out",
        weights=model,
        format="npy",
        units="normalized",
        resize=(64, 96),
        max_bins=4,
        progress=seen.append,
    )
    assert summary["bins"] == 4 and not summary["interrupted"]
    assert [p["bins"] for p in seen] == [1, 2, 3, 4]
    assert set(seen[0]) == {"bins", "events", "elapsed_us", "last_step_ms", "span_us"}
    stream = ereformer.Stream(model, (346, 260), 50_000, resize=(64, 96))
    frames = []
    with ereformer.read_events(path, chunk_events=30_000) as chunks:
        for ev in chunks:
            frames += stream.push(ev)
            if len(frames) >= 4:
                break
    assert len(frames) >= 4
    for f in frames[:4]:
        want = np.load(tmp_path / "out" / f"{f.index:010d}.npy")
        np.testing.assert_array_equal(f.depth[0], want)


def test_infer_progress_exception_cancels_and_finishes(tmp_path, tiny_model_path):
    path = need(FIXTURES / "davis346_dvs_cdr.mcap")

    def stop(p):
        if p["bins"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ereformer.infer(path, tmp_path / "o", weights=tiny_model_path, format="npy",
                        resize=(64, 96), progress=stop)
    # The output was finished with the bins done.
    assert sorted(p.name for p in (tmp_path / "o").glob("*.npy")) == ["0000000000.npy", "0000000001.npy"]
    with pytest.raises(ereformer.OutputError, match="exists"):
        ereformer.infer(path, tmp_path / "o", weights=tiny_model_path, format="npy", max_bins=1)
    with pytest.raises(FileNotFoundError):
        ereformer.infer(tmp_path / "missing.mcap", tmp_path / "p", weights=tiny_model_path)
    with pytest.raises(ereformer.EngineError):
        ereformer.infer(path, tmp_path / "q", weights=tiny_model_path, representation="histogram")
    assert ereformer.FormatError is ereformer.OutputError


def test_progress_callback_cannot_step_the_busy_model(tmp_path, tiny_model_path):
    path = need(FIXTURES / "davis346_dvs_cdr.mcap")
    model = ereformer.Model.load(tiny_model_path)

    def step_it(p):
        model.step(np.zeros((3, 16, 16), np.float32))

    with pytest.raises(ereformer.EngineError, match="infer"):
        ereformer.infer(path, tmp_path / "o", weights=model, format="npy", resize=(64, 96),
                        progress=step_it)
    # Usable again afterwards (its state is the job's, at 64x96).
    model.reset()
    assert model.step(np.zeros((3, 16, 16), np.float32)).shape == (1, 16, 16)


def test_infer_mcap_output_reads_back_with_the_mcap_package(tmp_path, tiny_model_path):
    mcap_reader = pytest.importorskip("mcap.reader")
    ros2 = pytest.importorskip("mcap_ros2.decoder")
    path = need(FIXTURES / "davis346_dvs_cdr.mcap")
    model = ereformer.Model.load(tiny_model_path)
    common = dict(weights=model, resize=(64, 96), max_bins=3)
    ereformer.infer(path, tmp_path / "npy", format="npy", units="metres", **common)
    summary = ereformer.infer(path, tmp_path / "depth.mcap", **common)
    assert summary["bins"] == 3 and summary["topic"] == "/dvs/events"
    with open(tmp_path / "depth.mcap", "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[ros2.DecoderFactory()])
        msgs = [m for m in reader.iter_decoded_messages() if m[1].topic == "/dvs/depth"]
    assert len(msgs) == 3
    for k, (_, _, _, img) in enumerate(msgs):
        assert img.encoding == "32FC1" and (img.height, img.width) == (64, 96)
        got = np.frombuffer(bytes(img.data), dtype="<f4").reshape(64, 96)
        np.testing.assert_array_equal(got, np.load(tmp_path / "npy" / f"{k:010d}.npy"))
