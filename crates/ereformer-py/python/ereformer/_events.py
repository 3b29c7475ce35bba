"""Event arrays: the package's dtype, conversion of foreign dtypes, and the MCAP reader."""

from __future__ import annotations

import json
import os
from types import TracebackType
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Type, Union

import numpy as np
import numpy.typing as npt

from . import _ereformer
from ._errors import EventsError

__all__ = ["EVENT_DTYPE", "EventReader", "read_events", "info", "as_event_arrays", "EventsLike"]

#: The dtype of the arrays :func:`read_events` yields: ``t`` (µs), ``x`` (column), ``y`` (row)
#: and ``p`` (1 = ON, 0 = OFF), aligned (16 bytes per event).
EVENT_DTYPE: np.dtype[Any] = np.dtype(
    [("t", "<i8"), ("x", "<u2"), ("y", "<u2"), ("p", "u1")], align=True
)

#: Events: a structured array with fields ``t, x, y`` and ``p`` (or ``on`` / ``polarity``),
#: a mapping with those keys, or a sequence ``(t, x, y, p)`` of 1-D arrays.
EventsLike = Union[np.ndarray, Mapping[str, Any], Sequence[Any]]

_POLARITY_NAMES = ("p", "on", "polarity", "pol")
_TIME_NAMES = ("t", "ts", "timestamp")

EventArrays = Tuple[
    npt.NDArray[np.int64], npt.NDArray[np.uint16], npt.NDArray[np.uint16], npt.NDArray[np.uint8]
]


def _field(events: Any, names: Sequence[str], what: str) -> Any:
    available = (
        list(events.dtype.names or ()) if isinstance(events, np.ndarray) else list(events.keys())
    )
    for n in names:
        if n in available:
            return events[n]
    raise ValueError(
        f"events have no {what} field (looked for {', '.join(names)}; found {', '.join(available)})"
    )


def _coordinate(a: Any, name: str) -> npt.NDArray[np.uint16]:
    arr = np.asarray(a)
    if arr.dtype == np.uint16:
        return np.ascontiguousarray(arr)
    if arr.dtype.kind == "f":
        # Whole numbers stored as floats (MVSEC's float64 rows) are coordinates too; anything
        # else is a unit or column mistake.
        if not np.all(np.isfinite(arr) & (arr == np.floor(arr))):
            raise TypeError(f"event {name} must be whole numbers, got non-integral {arr.dtype}")
    elif arr.dtype.kind not in "iu":
        raise TypeError(f"event {name} must be integers, got dtype {arr.dtype}")
    # Out-of-range coordinates become 65535, outside any sensor: the binner drops and counts them.
    bad = (arr < 0) | (arr > 65535)
    out = arr.astype(np.uint16)
    if bad.any():
        out[bad] = 65535
    return out


#: Units of event times that :func:`as_event_arrays` converts from, per microsecond.
TIME_UNITS: Dict[str, float] = {"us": 1.0, "ms": 1e3, "s": 1e6, "ns": 1e-3}


def _times_us(tt: Any, time_unit: str) -> npt.NDArray[np.int64]:
    """Event times as int64 microseconds. ``us`` takes integers only (a float would hide a unit
    mistake); the other units are scaled and rounded to the nearest µs, as MVSEC's float seconds
    (``round(t * 1e6)``) are read from its HDF5 files."""
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time_unit must be one of {sorted(TIME_UNITS)}, got {time_unit!r}")
    ta = np.asarray(tt)
    if time_unit == "us":
        if ta.dtype.kind not in "iu":
            raise TypeError(
                f"event times must be integer microseconds, got dtype {ta.dtype} "
                "(float seconds, as in MVSEC: pass time_unit='s')"
            )
        return np.ascontiguousarray(ta, dtype=np.int64)
    if ta.dtype.kind not in "iuf":
        raise TypeError(f"event times must be numbers, got dtype {ta.dtype}")
    scaled = ta.astype(np.float64) * TIME_UNITS[time_unit]
    if not np.all(np.isfinite(scaled)):
        bad = int(np.flatnonzero(~np.isfinite(scaled))[0])
        raise ValueError(f"event time {bad} is not a finite number ({ta.flat[bad]!r})")
    if scaled.size and np.abs(scaled).max() >= 2.0**62:
        raise ValueError(f"event times in {time_unit} overflow int64 microseconds")
    if time_unit == "ns" and ta.dtype.kind in "iu":
        # Integer nanoseconds: exact integer rounding, no float detour.
        return np.ascontiguousarray((ta.astype(np.int64) + 500) // 1000, dtype=np.int64)
    return np.ascontiguousarray(np.rint(scaled), dtype=np.int64)


def as_event_arrays(
    events: Optional[EventsLike] = None,
    *,
    t: Any = None,
    x: Any = None,
    y: Any = None,
    p: Any = None,
    time_unit: str = "us",
) -> EventArrays:
    """Converts events to four contiguous arrays ``(t int64 µs, x uint16, y uint16, p uint8)``.

    ``events`` may be a structured array (tonic ``t,x,y,p``, faery ``t,x,y,on``, Metavision
    ``x,y,p,t`` and this package's :data:`EVENT_DTYPE` all work), a mapping with those keys, a
    sequence ``(t, x, y, p)``, or an ``N x 4`` array of rows ``x, y, t, p`` (MVSEC's
    ``davis/left/events``); or pass ``t, x, y, p`` as keywords. Times are integer microseconds,
    or with ``time_unit="s"`` (``"ms"``, ``"ns"``) numbers in that unit, rounded to the nearest
    µs. A polarity is ON when it is true / positive (MVSEC's ±1 included).
    """
    if events is None:
        if t is None or x is None or y is None or p is None:
            raise TypeError("pass events, or all of t, x, y and p")
        tt, xx, yy, pp = t, x, y, p
    elif isinstance(events, np.ndarray) and events.dtype.names:
        tt = _field(events, _TIME_NAMES, "time")
        xx = _field(events, ("x",), "x")
        yy = _field(events, ("y",), "y")
        pp = _field(events, _POLARITY_NAMES, "polarity")
    elif isinstance(events, Mapping):
        tt = _field(events, _TIME_NAMES, "time")
        xx = _field(events, ("x",), "x")
        yy = _field(events, ("y",), "y")
        pp = _field(events, _POLARITY_NAMES, "polarity")
    elif isinstance(events, (tuple, list)) and len(events) == 4:
        tt, xx, yy, pp = events
    elif isinstance(events, np.ndarray) and events.ndim == 2 and events.shape[1] == 4:
        xx, yy, tt, pp = events[:, 0], events[:, 1], events[:, 2], events[:, 3]
    else:
        raise TypeError(
            "events must be a structured numpy array with fields t, x, y, p (or on/polarity), "
            "a mapping with those keys, a (t, x, y, p) tuple or an N x 4 array of x, y, t, p "
            f"rows; got {type(events).__name__}"
        )
    ta = _times_us(tt, time_unit)
    pa = np.asarray(pp)
    if pa.dtype == np.uint8 and (pa.size == 0 or pa.max() <= 1):
        pa = np.ascontiguousarray(pa)
    elif pa.dtype == np.bool_ or pa.dtype.kind in "iuf":
        pa = np.ascontiguousarray(pa > 0, dtype=np.uint8)
    else:
        raise TypeError(f"event polarities must be bool or numbers, got dtype {pa.dtype}")
    xa = _coordinate(xx, "x")
    ya = _coordinate(yy, "y")
    for name, a in (("t", ta), ("x", xa), ("y", ya), ("p", pa)):
        if a.ndim != 1:
            raise ValueError(f"event {name} must be 1-D, got shape {a.shape}")
    n = len(ta)
    if not (len(xa) == len(ya) == len(pa) == n):
        raise ValueError(
            f"event arrays differ in length: t {n}, x {len(xa)}, y {len(ya)}, p {len(pa)}"
        )
    return ta, xa, ya, pa


def _structured(
    t: npt.NDArray[np.int64],
    x: npt.NDArray[np.uint16],
    y: npt.NDArray[np.uint16],
    p: npt.NDArray[np.uint8],
) -> np.ndarray:
    out = np.empty(len(t), dtype=EVENT_DTYPE)
    out["t"] = t
    out["x"] = x
    out["y"] = y
    out["p"] = p
    return out


class EventReader:
    """Iterator over the events of a recording, in chunks: one topic of an MCAP, ROS 1 bag or
    rosbag2 recording, or the stream of a Prophesee RAW/DAT, AEDAT4 or HDF5 (DSEC, MVSEC)
    file. The format is told from the file's content.

    Each item is a structured array of :data:`EVENT_DTYPE` with about ``chunk_events`` events
    (the last one may hold fewer). Use it as a context manager to close the file early::

        with ereformer.read_events("drive.mcap") as chunks:
            for ev in chunks:
                ...
    """

    def __init__(
        self,
        path: Union[str, "os.PathLike[str]"],
        topic: Optional[str] = None,
        chunk_events: int = 1_000_000,
        lenient: bool = False,
        sensor_size: Optional[Tuple[int, int]] = None,
    ) -> None:
        if chunk_events < 1:
            raise ValueError("chunk_events must be at least 1")
        size = None if sensor_size is None else (int(sensor_size[0]), int(sensor_size[1]))
        self._native: Optional[_ereformer.NativeEventReader] = _ereformer.NativeEventReader(
            path, topic=topic, chunk_events=chunk_events, lenient=lenient, sensor_size=size
        )
        self.path = path

    @property
    def topic(self) -> Optional[str]:
        """The event topic being read; ``None`` for single-stream files (RAW, DAT, AEDAT4,
        HDF5)."""
        return self._native.topic if self._native is not None else None

    @property
    def format(self) -> Optional[str]:
        """The detected format: ``mcap``, ``rosbag2``, ``ros1_bag``, ``prophesee_raw``,
        ``prophesee_dat``, ``aedat4`` or ``hdf5``."""
        return self._native.format if self._native is not None else None

    @property
    def sensor_size(self) -> Optional[Tuple[int, int]]:
        """``(width, height)`` as the messages or the file state it, else the ``sensor_size``
        given, else derived from the largest event coordinates."""
        return self._native.sensor_size() if self._native is not None else None

    @property
    def warnings(self) -> List[str]:
        """Problems skipped so far (e.g. damaged chunks with ``lenient=True``)."""
        return self._native.warnings() if self._native is not None else []

    def __iter__(self) -> "EventReader":
        return self

    def __next__(self) -> np.ndarray:
        if self._native is None:
            raise StopIteration
        chunk = self._native.next_chunk()
        if chunk is None:
            raise StopIteration
        return _structured(*chunk)

    def close(self) -> None:
        """Closes the file; iteration then stops."""
        if self._native is not None:
            self._native.close()
            self._native = None

    def __enter__(self) -> "EventReader":
        return self

    def __exit__(
        self,
        exc_type: Optional[Type[BaseException]],
        exc: Optional[BaseException],
        tb: Optional[TracebackType],
    ) -> None:
        self.close()


def read_events(
    path: Union[str, "os.PathLike[str]"],
    topic: Optional[str] = None,
    chunk_events: int = 1_000_000,
    lenient: bool = False,
    sensor_size: Optional[Tuple[int, int]] = None,
) -> EventReader:
    """Reads the events of a recording: MCAP (ROS 1 or ROS 2 event messages), a rosbag2 folder
    or ``.db3``, a ROS 1 ``.bag``, Prophesee ``.raw`` (EVT 2.0, 2.1, 3.0) or ``.dat``, AEDAT 4,
    or HDF5 in the DSEC or MVSEC layout.

    ``topic`` is needed when a file has several event topics (for AEDAT4: the stream; for
    MVSEC: ``"davis/right"``). ``lenient`` skips damaged chunks (listed in
    :attr:`EventReader.warnings`) instead of raising :class:`EventsError`. ``sensor_size``
    ``(width, height)`` serves files that do not state one (DSEC, MVSEC, old RAW headers).
    """
    return EventReader(
        path, topic=topic, chunk_events=chunk_events, lenient=lenient, sensor_size=sensor_size
    )


def info(
    path: Union[str, "os.PathLike[str]"],
    topic: Optional[str] = None,
    lenient: bool = False,
    strict: bool = False,
) -> Dict[str, Any]:
    """What a recording holds: the dictionary ``ereformer info --json`` prints.

    A damaged file gives what could be read, with the failure under ``"error"``; with
    ``strict=True`` it raises :class:`EventsError` instead.
    """
    text, error_kind = _ereformer.file_info(path, topic=topic, lenient=lenient)
    result: Dict[str, Any] = json.loads(text)
    if strict and error_kind is not None:
        err = EventsError(result["error"]["message"])
        err.kind = error_kind
        err.offset = result["error"].get("offset")
        raise err
    return result

