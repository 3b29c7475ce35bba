"""Exception classes of :mod:`ereformer`.

Every error of the core library has its own class under :class:`EreformerError`; errors about
bad arguments also derive from :class:`ValueError`. Missing or unreadable files raise the
builtin :class:`FileNotFoundError`, :class:`PermissionError` (or another :class:`OSError`).
"""

from __future__ import annotations

import json
from typing import Any, Dict, Optional

__all__ = [
    "EreformerError",
    "WeightsError",
    "EventsError",
    "DecodingError",
    "BinningError",
    "TensorsError",
    "EngineError",
    "OutputError",
    "FormatError",
    "EvalError",
    "IncompleteError",
    "InternalError",
]


class EreformerError(Exception):
    """Base class of every error raised by ereformer."""


class WeightsError(EreformerError):
    """A checkpoint cannot be read or does not fit the network (missing keys, shapes, config)."""


class EventsError(EreformerError):
    """A recording cannot be read or decoded (damaged MCAP, unknown schema or encoding, topic).

    ``kind`` is the core's short name of the failure (e.g. ``"chunk_crc_mismatch"``) and
    ``offset`` the file offset it was found at, when known.
    """

    kind: Optional[str] = None
    offset: Optional[int] = None


DecodingError = EventsError
"""Alias of :class:`EventsError`."""


class BinningError(EreformerError, ValueError):
    """Invalid binning settings (non-positive duration, non-increasing stamps, ...)."""


class TensorsError(EreformerError, ValueError):
    """Invalid representation or tensor option (unknown name, crop outside the sensor, ...)."""


class EngineError(EreformerError, ValueError):
    """An input or state that does not fit the network (channels, size change, state shapes)."""


class OutputError(EreformerError):
    """A depth output cannot be written (exists, units the format cannot store, ...)."""


FormatError = OutputError
"""Alias of :class:`OutputError`."""


class EvalError(EreformerError):
    """Predictions and targets that cannot be evaluated together."""


class IncompleteError(EreformerError):
    """A job that failed midway (a damaged chunk, a corrupt message, a failed write).

    Nothing it finished is lost: the output was committed with every bin done before the error
    and says it is incomplete (``complete`` = ``false`` and ``error`` in the MCAP file's
    ``ereformer_depth`` metadata; an ``INCOMPLETE`` file holding the error in a folder).
    ``summary`` is the job's summary, as :func:`ereformer.infer` returns it, with ``complete``
    false and ``error`` set. The Model that ran the job is left reset, ready for the next one.
    """

    summary_json: Optional[str] = None

    @property
    def summary(self) -> Optional[Dict[str, Any]]:
        """The job's summary (``bins``, ``output``, ``error``, ...)."""
        if self.summary_json is None:
            return None
        summary: Dict[str, Any] = json.loads(self.summary_json)
        return summary


class InternalError(EreformerError):
    """A bug in ereformer (a Rust panic, caught before it reached Python).

    The object whose call failed (a Model, a Stream, an event reader) takes no more calls
    afterwards, each raising this error again: its state is unknown. Make a new one.
    """
