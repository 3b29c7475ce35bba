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
    if arr.dtype.kind not in "iu":
        raise TypeError(f"event {name} must be integers, got dtype {arr.dtype}")
    # Out-of-range coordinates become 65535, outside any sensor: the binner drops and counts them.
    bad = (arr < 0) | (arr > 65535)
    out = arr.astype(np.uint16)
    if bad.any():
        out[bad] = 65535
    return out


def as_event_arrays(
    events: Optional[EventsLike] = None,
    *,
    t: Any = None,
    x: Any = None,
    y: Any = None,
    p: Any = None,
) -> EventArrays:
    """Converts events to four contiguous arrays ``(t int64 µs, x uint16, y uint16, p uint8)``.

    ``events`` may be a structured array (tonic ``t,x,y,p``, faery ``t,x,y,on``, Metavision
    ``x,y,p,t`` and this package's :data:`EVENT_DTYPE` all work), a mapping with those keys, or a
    sequence ``(t, x, y, p)``; or pass ``t, x, y, p`` as keywords. Times must be integer
    microseconds; a polarity is ON when it is true / positive.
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
    else:
        raise TypeError(
            "events must be a structured numpy array with fields t, x, y, p (or on/polarity), "
            f"a mapping with those keys, or a (t, x, y, p) tuple; got {type(events).__name__}"
        )
    ta = np.asarray(tt)
    if ta.dtype.kind not in "iu":
        raise TypeError(f"event times must be integer microseconds, got dtype {ta.dtype}")
    ta = np.ascontiguousarray(ta, dtype=np.int64)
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
    """Iterator over the events of one topic of an MCAP recording, in chunks.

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
    ) -> None:
        if chunk_events < 1:
            raise ValueError("chunk_events must be at least 1")
        self._native: Optional[_ereformer.NativeEventReader] = _ereformer.NativeEventReader(
            path, topic=topic, chunk_events=chunk_events, lenient=lenient
        )
        self.path = path

    @property
    def topic(self) -> Optional[str]:
        """The event topic being read."""
        return self._native.topic if self._native is not None else None

    @property
    def sensor_size(self) -> Optional[Tuple[int, int]]:
        """``(width, height)`` declared by the messages, or ``None``."""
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
) -> EventReader:
    """Reads the events of an MCAP recording (ROS 1 or ROS 2 event messages).

    ``topic`` is needed when the file has several event topics. ``lenient`` skips damaged chunks
    (listed in :attr:`EventReader.warnings`) instead of raising :class:`EventsError`.
    """
    return EventReader(path, topic=topic, chunk_events=chunk_events, lenient=lenient)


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

