"""The reference's depth metrics."""

from __future__ import annotations

import json
import math
from typing import Any, Dict, Optional

import numpy as np
import numpy.typing as npt

from . import _ereformer
from ._model import DEFAULT_CLIP_DISTANCE, DEFAULT_REG_FACTOR

__all__ = ["evaluate"]


def _maps(a: npt.ArrayLike, name: str) -> npt.NDArray[np.float32]:
    arr = np.asarray(a)
    if arr.dtype.kind != "f":
        raise TypeError(f"{name} must be floating point, got dtype {arr.dtype}")
    if arr.ndim == 2:
        arr = arr[np.newaxis]
    elif arr.ndim == 4 and arr.shape[1] == 1:
        arr = arr[:, 0]
    elif arr.ndim != 3:
        raise ValueError(f"{name} must be [H, W], [N, H, W] or [N, 1, H, W], got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def evaluate(
    pred: npt.ArrayLike,
    target: npt.ArrayLike,
    clip_distance: float = DEFAULT_CLIP_DISTANCE,
    reg_factor: float = DEFAULT_REG_FACTOR,
    units: str = "normalized",
    crop_ymax: Optional[int] = None,
    skip_empty: bool = False,
    constant_baseline: Optional[float] = None,
) -> Dict[str, Any]:
    """Scores predictions against targets with the reference's ``evaluation.py`` metrics.

    ``pred`` and ``target`` are ``[H, W]``, ``[N, H, W]`` or ``[N, 1, H, W]``: normalised log
    depth (NaN = no ground truth), or metres with ``units="metres"``. Returns the dictionary
    ``ereformer eval --json`` prints: ``frames`` and the 56 metric names without the reference's
    leading underscore (``abs_rel_diff``, ..., ``30_threshold_delta_1.25^3``), each the mean over
    frames. A group with no valid pixel in a frame is NaN (the reference), unless
    ``skip_empty=True`` leaves such frames out of that group.

    ``constant_baseline`` (normalised log depth, e.g. a training set's mean) also scores that
    constant at every pixel on the same frames: the result then has a ``baseline`` entry with
    ``constant_normalized``, ``constant_m`` and its own ``metrics`` dictionary.
    """
    p = _maps(pred, "pred")
    t = _maps(target, "target")
    text = _ereformer.evaluate(
        p,
        t,
        clip_distance=clip_distance,
        reg_factor=reg_factor,
        units=units,
        crop_ymax=crop_ymax,
        skip_empty=skip_empty,
        constant_baseline=constant_baseline,
    )
    raw = json.loads(text)
    out: Dict[str, Any] = {k: (math.nan if v is None else v) for k, v in raw.items() if k != "baseline"}
    if "baseline" in raw:
        baseline = raw["baseline"]
        baseline["metrics"] = {k: (math.nan if v is None else v) for k, v in baseline["metrics"].items()}
        out["baseline"] = baseline
    return out
