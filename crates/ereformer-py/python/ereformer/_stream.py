"""Live streaming: events in, depth frames out, on the core's binner, tensors and engine."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

from . import _ereformer
from ._events import EventsLike, as_event_arrays
from ._model import DEFAULT_CLIP_DISTANCE, DEFAULT_REG_FACTOR, Model, _check_units, to_metres

__all__ = ["Stream", "DepthFrame", "Crop"]

#: A crop: ``"mvsec"`` (rows 33..257, columns 121..345) or ``(row0, row1, col0, col1)``
#: (half-open), as the CLI's ``--crop``.
Crop = Union[str, Tuple[int, int, int, int]]


def _crop(crop: Optional[Crop]) -> Optional[Tuple[int, int, int, int]]:
    """To the native ``(row0, col0, height, width)``."""
    if crop is None:
        return None
    if isinstance(crop, str):
        if crop.lower() == "mvsec":
            return (33, 121, 224, 224)
        raise ValueError(f'crop must be "mvsec" or (row0, row1, col0, col1), got {crop!r}')
    r0, r1, c0, c1 = (int(v) for v in crop)
    if r1 <= r0 or c1 <= c0 or r0 < 0 or c0 < 0:
        raise ValueError(f"crop {crop!r} is empty or negative")
    return (r0, c0, r1 - r0, c1 - c0)


def _size(size: Optional[Tuple[int, int]]) -> Optional[Tuple[int, int]]:
    """``(height, width)`` as ints, or ``None``."""
    if size is None:
        return None
    h, w = size
    return (int(h), int(w))


@dataclass(frozen=True)
class DepthFrame:
    """One time bin's depth. Unpacks as ``(end_us, depth)``:
    ``for t, depth in stream.push(events): ...``."""

    #: 0-based index of the bin in the stream.
    index: int
    #: The bin ``[start_us, end_us)`` (µs, event time).
    start_us: int
    end_us: int
    #: Reference time of the time surface (``end_us``, or the last event's time by count).
    t_ref_us: int
    #: The recurrent state was reset before this bin (start, long gap or clock restart).
    reset: bool
    #: Events in the bin.
    num_events: int
    #: ``[1, H, W]`` float32: normalised log depth, or metres for a stream with
    #: ``units="metres"``.
    depth: npt.NDArray[np.float32]

    def __iter__(self) -> Iterator[Any]:
        return iter((self.end_us, self.depth))


class Stream:
    """Feeds a live event stream through a :class:`Model`, one depth map per time bin.

    ``push(events)`` returns the frames the events complete; :meth:`flush` ends the stream and
    returns the last ones. The result equals the offline job's on the same events: bins are cut
    by the core's binner (duration ``bin_us``, or ``bin_events`` per bin, or given end
    ``stamps_us``), built into ``representation`` tensors and stepped with the state carried
    (reset at the start, after a gap longer than ``reset_gap_us`` and on a clock restart).

    ``sensor_size`` is ``(width, height)``: events outside are dropped. The model's state is
    the stream's; don't step the model elsewhere while streaming.
    """

    def __init__(
        self,
        model: Model,
        sensor_size: Tuple[int, int],
        bin_us: int = 50_000,
        representation: str = "frame",
        *,
        bin_events: Optional[int] = None,
        stamps_us: Optional[Sequence[int]] = None,
        units: str = "normalized",
        clip_distance: float = DEFAULT_CLIP_DISTANCE,
        reg_factor: float = DEFAULT_REG_FACTOR,
        crop: Optional[Crop] = None,
        resize: Optional[Tuple[int, int]] = None,
        swap_colors: bool = False,
        normalize_voxel: bool = True,
        histogram_clip: Optional[int] = None,
        histogram_normalize: bool = False,
        tau_us: float = 50_000.0,
        start_us: Optional[int] = None,
        end_us: Optional[int] = None,
        reset_gap_us: int = 1_000_000,
        backward_reset_us: int = 1_000_000,
    ) -> None:
        if not isinstance(model, Model):
            raise TypeError(f"model must be an ereformer.Model, got {type(model).__name__}")
        width, height = (int(v) for v in sensor_size)
        if width <= 0 or height <= 0:
            raise ValueError(f"sensor_size must be (width, height) > 0, got {sensor_size!r}")
        self.model = model
        self.sensor_size = (width, height)
        self.units = _check_units(units)
        self.clip_distance = clip_distance
        self.reg_factor = reg_factor
        self._native = _ereformer.NativeStream(
            model._native,
            (width, height),
            bin_us=int(bin_us),
            bin_events=bin_events,
            stamps_us=[int(s) for s in stamps_us] if stamps_us is not None else None,
            representation=representation,
            crop=_crop(crop),
            resize=_size(resize),
            swap_colors=swap_colors,
            normalize_voxel=normalize_voxel,
            histogram_clip=histogram_clip,
            histogram_normalize=histogram_normalize,
            tau_us=tau_us,
            start_us=start_us,
            end_us=end_us,
            reset_gap_us=reset_gap_us,
            backward_reset_us=backward_reset_us,
        )

    @property
    def input_shape(self) -> Tuple[int, int, int]:
        """``(C, H, W)`` of the network input (and ``H, W`` of the depth)."""
        return self._native.input_shape()

    @property
    def finished(self) -> bool:
        """True after :meth:`flush`."""
        return self._native.finished

    def _frames(self, raw: List[Any]) -> List[DepthFrame]:
        out = []
        for index, start, end, t_ref, reset, n, depth in raw:
            d = depth[0]
            if self.units == "metres":
                d = to_metres(d, self.clip_distance, self.reg_factor)
            out.append(DepthFrame(index, start, end, t_ref, reset, n, d))
        return out

    def push(
        self,
        events: Optional[EventsLike] = None,
        *,
        t: Any = None,
        x: Any = None,
        y: Any = None,
        p: Any = None,
        time_unit: str = "us",
    ) -> List[DepthFrame]:
        """Adds events (in time order) and returns the depth frames they complete.

        ``events`` is a structured array (fields ``t, x, y`` and ``p``/``on``/``polarity``), a
        mapping, a ``(t, x, y, p)`` tuple or an ``N x 4`` array of ``x, y, t, p`` rows (MVSEC);
        or pass ``t=, x=, y=, p=``. Times are integer µs, or numbers in ``time_unit``
        (``"s"`` for MVSEC's float seconds, ``"ms"``, ``"ns"``), rounded to the nearest µs.
        """
        arrays = as_event_arrays(events, t=t, x=x, y=y, p=p, time_unit=time_unit)
        return self._frames(self._native.push(*arrays))

    def flush(self) -> List[DepthFrame]:
        """Ends the stream: returns the frames of the bins still open. Pushing afterwards
        raises :class:`BinningError`."""
        return self._frames(self._native.flush())
