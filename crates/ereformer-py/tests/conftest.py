"""Shared test data: `<repo root>/../shared` (or $EREFORMER_SHARED); tests that need it skip
when it is absent (users installing the wheel don't have it)."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import Any, Dict, Tuple

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[3]
SHARED = Path(os.environ.get("EREFORMER_SHARED", REPO_ROOT.parent / "shared"))
GOLDEN = SHARED / "golden"
FIXTURES = SHARED / "fixtures"

_DTYPES = {"F32": "<f4", "F64": "<f8", "I64": "<i8", "U16": "<u2", "U8": "u1", "I32": "<i4", "BOOL": "?"}


def read_safetensors(path: Path) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    """A minimal safetensors reader (numpy only): tensors and the metadata strings."""
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", {}) or {}
    base = 8 + n
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        arr = np.frombuffer(data[base + start : base + end], dtype=_DTYPES[info["dtype"]])
        tensors[name] = arr.reshape(info["shape"]).copy()
    return tensors, meta


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not available (shared test data)")
    return path


@pytest.fixture(scope="session")
def tiny_events() -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    tensors, meta = read_safetensors(need(GOLDEN / "tiny_events.safetensors"))
    return tensors, {k: (json.loads(v) if k in ("metrics", "binning", "depth") else v) for k, v in meta.items()}


@pytest.fixture(scope="session")
def tiny_model_path() -> Path:
    return need(GOLDEN / "tiny.safetensors")


@pytest.fixture(scope="session")
def expected() -> Dict[str, Any]:
    result: Dict[str, Any] = json.loads(need(FIXTURES / "EXPECTED.json").read_text())
    return result
