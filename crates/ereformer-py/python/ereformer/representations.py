"""Network inputs from events, computed by the core library (the same tensors the engine and
the CLI use). Every function takes the events of one time bin and the sensor's
``(width, height)``, and returns float32 ``[C, H, W]``. Events outside the sensor are skipped.

``crop`` (``"mvsec"`` or ``(row0, row1, col0, col1)``) and ``resize`` (``(height, width)``,
nearest neighbour) are applied after building, as in the engine.
"""

from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np
import numpy.typing as npt

from . import _ereformer
from ._events import EventsLike, as_event_arrays
from ._stream import Crop, _crop, _size

__all__ = ["frame", "histogram", "voxel_grid", "time_surface", "build"]


def build(
    representation: str,
    events: EventsLike,
    sensor_size: Tuple[int, int],
    *,
    t_ref_us: Optional[int] = None,
    crop: Optional[Crop] = None,
    resize: Optional[Tuple[int, int]] = None,
    swap_colors: bool = False,
    normalize_voxel: bool = True,
    histogram_clip: Optional[int] = None,
    histogram_normalize: bool = False,
    tau_us: float = 50_000.0,
    time_unit: str = "us",
) -> npt.NDArray[np.float32]:
    """Any representation by name: ``frame``, ``histogram``, ``voxel`` / ``voxel:B`` or
    ``time_surface`` (the names of ``ereformer infer --representation``). Event times are
    integer µs, or numbers in ``time_unit`` (``"s"`` for MVSEC's float seconds)."""
    t, x, y, p = as_event_arrays(events, time_unit=time_unit)
    w, h = (int(v) for v in sensor_size)
    return _ereformer.build_tensor(
        representation,
        t,
        x,
        y,
        p,
        (w, h),
        t_ref_us=t_ref_us,
        crop=_crop(crop),
        resize=_size(resize),
        swap_colors=swap_colors,
        normalize_voxel=normalize_voxel,
        histogram_clip=histogram_clip,
        histogram_normalize=histogram_normalize,
        tau_us=tau_us,
    )


def frame(
    events: EventsLike,
    sensor_size: Tuple[int, int],
    swap_colors: bool = False,
    **options: Any,
) -> npt.NDArray[np.float32]:
    """The reference's ``frame`` input ``[3, H, W]``: white (1, 1, 1) where no event fell; the
    last event at a pixel sets it to (1, 0, 0) for ON and (0, 0, 1) for OFF (BGR order).
    ``swap_colors`` exchanges ON and OFF."""
    return build("frame", events, sensor_size, swap_colors=swap_colors, **options)


def histogram(
    events: EventsLike,
    sensor_size: Tuple[int, int],
    clip: Optional[int] = None,
    normalize: bool = False,
    **options: Any,
) -> npt.NDArray[np.float32]:
    """Event counts ``[2, H, W]``: channel 0 ON, channel 1 OFF; optionally clipped at ``clip``
    and normalised (by the clip if given, else by the maximum)."""
    return build(
        "histogram",
        events,
        sensor_size,
        histogram_clip=clip,
        histogram_normalize=normalize,
        **options,
    )


def voxel_grid(
    events: EventsLike,
    sensor_size: Tuple[int, int],
    bins: int = 5,
    normalize: bool = True,
    **options: Any,
) -> npt.NDArray[np.float32]:
    """The reference's voxel grid ``[bins, H, W]`` (bilinear in time, polarity ±1), normalised
    like the reference's ``normalize_voxelgrid`` unless ``normalize=False``."""
    if bins < 1:
        raise ValueError("bins must be at least 1")
    return build(f"voxel:{bins}", events, sensor_size, normalize_voxel=normalize, **options)


def time_surface(
    events: EventsLike,
    sensor_size: Tuple[int, int],
    t_ref_us: Optional[int] = None,
    tau_us: float = 50_000.0,
    **options: Any,
) -> npt.NDArray[np.float32]:
    """Global time surface ``[2, H, W]`` (channel 0 ON): ``exp(−(t_ref − t_last) / τ)`` per pixel
    and polarity, 0 where none fired. ``t_ref_us`` defaults to the last event's time. To carry
    the memory across bins, pass all events since the last reset."""
    return build("time_surface", events, sensor_size, t_ref_us=t_ref_us, tau_us=tau_us, **options)
