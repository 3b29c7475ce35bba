"""ereformer: streaming depth estimation from event cameras with the EReFormer network.

A thin Python layer over the Rust engine ``ereformer-core``::

    import ereformer

    model = ereformer.Model.load("weights.pth.tar")
    stream = ereformer.Stream(model, sensor_size=(346, 260), bin_us=50_000)
    with ereformer.read_events("drive.mcap") as chunks:
        for events in chunks:
            for frame in stream.push(events):
                print(frame.end_us, frame.depth.shape)
    for frame in stream.flush():
        ...

See :class:`Model`, :class:`Stream`, :func:`read_events`, :func:`info`,
:mod:`ereformer.representations`, :func:`evaluate`, :func:`infer` and, on a Ray cluster,
:func:`ereformer.distributed.infer_many`.
"""

from __future__ import annotations

from . import distributed, representations
from ._ereformer import __version__
from ._errors import (
    BinningError,
    DecodingError,
    EngineError,
    EreformerError,
    EvalError,
    EventsError,
    FormatError,
    IncompleteError,
    InternalError,
    OutputError,
    TensorsError,
    WeightsError,
)
from ._eval import evaluate
from ._events import EVENT_DTYPE, EventReader, as_event_arrays, info, read_events
from ._infer import infer
from ._model import Model, State, to_metres
from ._stream import DepthFrame, Stream

__all__ = [
    "__version__",
    "Model",
    "State",
    "Stream",
    "DepthFrame",
    "EVENT_DTYPE",
    "EventReader",
    "read_events",
    "info",
    "as_event_arrays",
    "representations",
    "distributed",
    "evaluate",
    "infer",
    "to_metres",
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
