"""The offline job: a recording in, one depth map per time bin out (``ereformer infer``)."""

from __future__ import annotations

import json
import os
from typing import Any, Callable, Dict, Optional, Tuple, Union

from . import _ereformer
from ._model import DEFAULT_CLIP_DISTANCE, DEFAULT_REG_FACTOR, Model
from ._stream import Crop, _crop, _size

__all__ = ["infer"]

PathLike = Union[str, "os.PathLike[str]"]


def infer(
    input: PathLike,
    output: PathLike,
    weights: Union[PathLike, Model],
    *,
    device: str = "cpu",
    config: Union[None, Dict[str, Any], PathLike] = None,
    progress: Optional[Callable[[Dict[str, Any]], Any]] = None,
    format: Optional[str] = None,
    units: Optional[str] = None,
    topic: Optional[str] = None,
    bin_us: Optional[int] = None,
    bin_ms: Optional[float] = None,
    bin_events: Optional[int] = None,
    representation: str = "frame",
    swap_colors: bool = False,
    crop: Optional[Crop] = None,
    resize: Optional[Tuple[int, int]] = None,
    clip_distance: float = DEFAULT_CLIP_DISTANCE,
    reg_factor: float = DEFAULT_REG_FACTOR,
    start_us: Optional[int] = None,
    end_us: Optional[int] = None,
    reset_gap_us: int = 1_000_000,
    max_bins: Optional[int] = None,
    preview: bool = False,
    side_by_side: bool = False,
    lenient: bool = False,
    force: bool = False,
    sensor_size: Optional[Tuple[int, int]] = None,
) -> Dict[str, Any]:
    """Runs the same job as ``ereformer infer`` and returns its summary (``--json``).

    ``input`` is a recording in any format ``ereformer infer`` reads (MCAP, rosbag2 folder or
    ``.db3``, ROS 1 bag, Prophesee RAW/DAT, AEDAT4, DSEC/MVSEC HDF5); ``sensor_size``
    ``(width, height)`` serves files that state none.

    ``weights`` is a checkpoint path (loaded on ``device`` with ``config``) or a loaded
    :class:`Model`. ``format`` is ``mcap`` (default for a ``.mcap`` output), ``npy``, ``png16``
    or ``preview``; ``units`` ``metres``, ``mm`` or ``normalized``. Bins last ``bin_us``
    (or ``bin_ms``; default 50 ms) or hold ``bin_events`` events. ``start_us``/``end_us`` are
    offsets from the first event. ``progress`` is called after every bin with a dict (``bins``,
    ``events``, ``elapsed_us``, ``last_step_ms``, ``span_us``).

    Ctrl-C (:class:`KeyboardInterrupt`) or an exception raised by ``progress`` stops the job
    after the current bin; the output is finished with the bins done so far, then the exception
    propagates.
    """
    if bin_us is not None and bin_ms is not None:
        raise ValueError("give bin_us or bin_ms, not both")
    if bin_events is not None and (bin_us is not None or bin_ms is not None):
        raise ValueError("give bin_events or a bin duration, not both")
    duration = bin_us if bin_us is not None else round((bin_ms or 50.0) * 1000)
    if duration <= 0:
        raise ValueError("the bin duration must be positive")
    model = weights if isinstance(weights, Model) else Model.load(weights, device=device, config=config)
    text = _ereformer.infer(
        model._native,
        os.fspath(input),
        os.fspath(output),
        format=format,
        units=units,
        topic=topic,
        bin_us=int(duration),
        bin_events=bin_events,
        representation=representation,
        swap_colors=swap_colors,
        crop=_crop(crop),
        resize=_size(resize),
        clip_distance=clip_distance,
        reg_factor=reg_factor,
        start_us=start_us,
        end_us=end_us,
        reset_gap_us=reset_gap_us,
        max_bins=max_bins,
        preview=preview,
        side_by_side=side_by_side,
        lenient=lenient,
        force=force,
        progress=progress,
        sensor_size=None if sensor_size is None else (int(sensor_size[0]), int(sensor_size[1])),
    )
    summary: Dict[str, Any] = json.loads(text)
    return summary
