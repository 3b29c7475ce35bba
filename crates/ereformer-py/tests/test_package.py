"""Package surface: error hierarchy, typing files, docstrings, and the stubs (stubtest)."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
from pathlib import Path

import pytest

import ereformer


def test_error_hierarchy():
    for name in ("WeightsError", "EventsError", "BinningError", "TensorsError", "EngineError",
                 "OutputError", "EvalError", "InternalError"):
        cls = getattr(ereformer, name)
        assert issubclass(cls, ereformer.EreformerError), name
        assert cls.__doc__, name
    assert ereformer.DecodingError is ereformer.EventsError
    assert ereformer.FormatError is ereformer.OutputError
    for name in ("BinningError", "TensorsError", "EngineError"):
        assert issubclass(getattr(ereformer, name), ValueError)


def test_typed_package_with_docstrings():
    pkg = Path(ereformer.__file__).parent
    assert (pkg / "py.typed").exists()
    assert (pkg / "_ereformer.pyi").exists()
    assert ereformer.__doc__
    for name in ereformer.__all__:
        obj = getattr(ereformer, name)
        if inspect.isclass(obj) or inspect.isfunction(obj) or inspect.ismodule(obj):
            assert obj.__doc__, name
    for cls in (ereformer.Model, ereformer.Stream, ereformer.EventReader, ereformer.State):
        for attr, member in vars(cls).items():
            if not attr.startswith("_") and (inspect.isfunction(member) or isinstance(member, property)):
                assert member.__doc__, f"{cls.__name__}.{attr}"


@pytest.mark.skipif(os.environ.get("EREFORMER_SKIP_STUBTEST") == "1", reason="asked")
def test_stubtest():
    pytest.importorskip("mypy")
    out = subprocess.run(
        [sys.executable, "-m", "mypy.stubtest", "ereformer", "--ignore-missing-stub"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout + out.stderr
