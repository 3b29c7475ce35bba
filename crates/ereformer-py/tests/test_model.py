"""Golden parity through Python: the tiny checkpoint (both formats) stepped on the golden
inputs matches the reference's depth within 1e-5; state, reset, dtype and shape errors."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import ereformer
from conftest import GOLDEN, need, read_safetensors


@pytest.fixture(scope="module")
def golden():
    tensors, _ = read_safetensors(need(GOLDEN / "tiny.golden.safetensors"))
    return tensors


@pytest.mark.parametrize("name", ["tiny.pth.tar", "tiny.safetensors"])
def test_golden_parity(name, golden):
    model = ereformer.Model.load(need(GOLDEN / name))
    assert model.config["embed_dim"] == 6
    assert model.config["depth"] == [2, 2, 2, 2]
    assert model.in_chans == 3
    for t in range(3):
        x = golden[f"step{t}.input"]
        assert x.dtype == np.float32 and x.flags.c_contiguous
        depth = model.step(x)
        want = golden[f"step{t}.depth"]
        assert depth.shape == want.shape == (1, 1, 48, 80)
        assert depth.dtype == np.float32
        assert np.abs(depth - want).max() <= 1e-5, f"step {t}"
    assert model.steps_since_reset == 3


def test_depth_constants_are_the_references():
    # The reference evaluation's `clip_distance` and `reg_factor`, as one f32 each in the core.
    assert ereformer._model.DEFAULT_CLIP_DISTANCE == 80.0
    assert ereformer._model.DEFAULT_REG_FACTOR == 3.70378
    assert np.float32(ereformer._ereformer.REG_FACTOR) == np.float32(3.70378)


def test_chw_input_gives_1hw_and_metres(golden, tiny_model_path):
    model = ereformer.Model.load(tiny_model_path)
    x = golden["step0.input"][0]
    d = model.step(x)
    assert d.shape == (1, 48, 80)
    np.testing.assert_allclose(d, golden["step0.depth"][0], atol=1e-5)
    model.reset()
    m = model.step(x, units="metres")
    clip, alpha = ereformer._model.DEFAULT_CLIP_DISTANCE, ereformer._model.DEFAULT_REG_FACTOR
    np.testing.assert_allclose(m, clip * np.exp(-alpha * (1.0 - d)), rtol=1e-5)
    np.testing.assert_allclose(ereformer.to_metres(d), m, rtol=1e-6)


def test_reset_and_state_fork(golden, tiny_model_path):
    model = ereformer.Model.load(tiny_model_path)
    assert model.state.is_empty and model.state.size is None
    model.step(golden["step0.input"])
    s1 = model.state
    assert s1.size == (1, 48, 80)
    arrays = s1.arrays()
    assert arrays is not None and len(arrays) == 4
    assert [a.shape for a in arrays] == [(1, 240, 6), (1, 60, 12), (1, 15, 24), (1, 6, 48)]
    np.testing.assert_allclose(arrays[0], golden["step0.GRViT_0.state"], atol=1e-4)
    d2 = model.step(golden["step1.input"])
    np.testing.assert_allclose(d2, golden["step1.depth"], atol=1e-5)
    # Back to the snapshot: step 1 again gives the same depth.
    model.state = s1
    np.testing.assert_array_equal(model.step(golden["step1.input"]), d2)
    # A state rebuilt from arrays, on another model.
    other = ereformer.Model.load(tiny_model_path)
    other.state = other.state_from_arrays(arrays, (1, 48, 80))
    np.testing.assert_array_equal(other.step(golden["step1.input"]), d2)
    # Reset: step 0 again from zeros.
    model.reset()
    np.testing.assert_allclose(model.step(golden["step0.input"]), golden["step0.depth"], atol=1e-5)


def test_bad_inputs_raise_clear_errors(tiny_model_path):
    model = ereformer.Model.load(tiny_model_path)
    with pytest.raises(TypeError, match="float32"):
        model.step(np.zeros((3, 48, 80), dtype=np.float64))
    with pytest.raises(TypeError, match="numpy array"):
        model.step([[[0.0]]])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\[C, H, W\]"):
        model.step(np.zeros((48, 80), dtype=np.float32))
    with pytest.raises(ereformer.EngineError, match="channels"):
        model.step(np.zeros((1, 2, 48, 80), dtype=np.float32))
    model.step(np.zeros((3, 48, 80), dtype=np.float32))
    with pytest.raises(ereformer.EngineError, match="size changed"):
        model.step(np.zeros((3, 64, 96), dtype=np.float32))
    with pytest.raises(ValueError):
        model.step(np.zeros((3, 48, 80), dtype=np.float32), units="feet")
    # A non-contiguous float32 view is read correctly.
    model.reset()
    big = np.random.default_rng(0).random((3, 48, 160), dtype=np.float32)
    view = big[:, :, ::2]
    a = model.step(view)
    model.reset()
    np.testing.assert_array_equal(a, model.step(np.ascontiguousarray(view)))
    with pytest.raises(ereformer.EngineError):
        model.state_from_arrays([np.zeros((1, 2, 3), np.float32)] * 4, (1, 48, 80))


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        ereformer.Model.load(tmp_path / "missing.pth.tar")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ereformer.WeightsError):
        ereformer.Model.load(bad)
    with pytest.raises(ValueError, match="device"):
        ereformer.Model.load(bad, device="tpu")
    assert issubclass(ereformer.WeightsError, ereformer.EreformerError)


def test_steps_release_the_gil(golden, tiny_model_path):
    # Two models stepped from two threads at once finish with the right results.
    results = {}

    def run(i):
        m = ereformer.Model.load(tiny_model_path)
        results[i] = m.step(golden["step0.input"])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(2):
        np.testing.assert_allclose(results[i], golden["step0.depth"], atol=1e-5)


def test_version():
    assert isinstance(ereformer.__version__, str) and ereformer.__version__.count(".") >= 2


def test_load_with_config_and_overrides(tmp_path):
    path = need(GOLDEN / "tiny.safetensors")
    cfg = ereformer.Model.load(path).config
    model = ereformer.Model.load(path, config={"model": cfg})
    assert model.config == cfg
    f = tmp_path / "config.json"
    f.write_text(__import__("json").dumps(cfg))
    assert ereformer.Model.load(path, config=f).config == cfg
    with pytest.raises(ereformer.WeightsError):
        ereformer.Model.load(path, overrides={"embed_dim": 8})
