"""Native half of :mod:`ereformer` (Rust, pyo3). Not a public API: use the ``ereformer``
package, which wraps these."""

from typing import List, Optional, Tuple, final

import numpy as np
import numpy.typing as npt

__all__ = [
    "__version__",
    "CLIP_DISTANCE_M",
    "REG_FACTOR",
    "NativeEngine",
    "NativeState",
    "NativeEventReader",
    "NativeStream",
    "file_info",
    "build_tensor",
    "evaluate",
    "to_metres",
    "infer",
]

__version__: str
CLIP_DISTANCE_M: float
REG_FACTOR: float

_F32 = npt.NDArray[np.float32]
_Events = Tuple[
    npt.NDArray[np.int64], npt.NDArray[np.uint16], npt.NDArray[np.uint16], npt.NDArray[np.uint8]
]
_Frame = Tuple[int, int, int, int, bool, int, _F32]

@final
class NativeState:
    @property
    def size(self) -> Optional[Tuple[int, int, int]]: ...
    def arrays(self) -> Optional[List[_F32]]: ...

@final
class NativeEngine:
    @staticmethod
    def load(
        path: str,
        device: str = "cpu",
        config_json: Optional[str] = None,
        overrides_json: Optional[str] = None,
    ) -> NativeEngine: ...
    def config_json(self) -> str: ...
    @property
    def in_chans(self) -> int: ...
    @property
    def steps_since_reset(self) -> int: ...
    def step(self, x: _F32) -> _F32: ...
    def reset(self) -> None: ...
    def get_state(self) -> NativeState: ...
    def set_state(self, state: NativeState) -> None: ...
    def state_from_arrays(self, arrays: List[_F32], size: Tuple[int, int, int]) -> NativeState: ...

@final
class NativeEventReader:
    def __new__(
        cls,
        path: object,
        topic: Optional[str] = None,
        chunk_events: int = 1000000,
        lenient: bool = False,
        sensor_size: Optional[Tuple[int, int]] = None,
    ) -> NativeEventReader: ...
    @property
    def topic(self) -> Optional[str]: ...
    @property
    def format(self) -> Optional[str]: ...
    def sensor_size(self) -> Optional[Tuple[int, int]]: ...
    def warnings(self) -> List[str]: ...
    def stats(self) -> Tuple[int, int]: ...
    def next_chunk(self) -> Optional[_Events]: ...
    def close(self) -> None: ...

@final
class NativeStream:
    def __new__(
        cls,
        engine: NativeEngine,
        sensor_size: Tuple[int, int],
        bin_us: int = 50000,
        bin_events: Optional[int] = None,
        stamps_us: Optional[List[int]] = None,
        representation: str = "frame",
        crop: Optional[Tuple[int, int, int, int]] = None,
        resize: Optional[Tuple[int, int]] = None,
        swap_colors: bool = False,
        normalize_voxel: bool = True,
        histogram_clip: Optional[int] = None,
        histogram_normalize: bool = False,
        tau_us: float = 50000.0,
        start_us: Optional[int] = None,
        end_us: Optional[int] = None,
        reset_gap_us: int = 1000000,
        backward_reset_us: int = 1000000,
    ) -> NativeStream: ...
    def input_shape(self) -> Tuple[int, int, int]: ...
    def push(
        self,
        t: npt.NDArray[np.int64],
        x: npt.NDArray[np.uint16],
        y: npt.NDArray[np.uint16],
        p: npt.NDArray[np.uint8],
    ) -> List[_Frame]: ...
    def flush(self) -> List[_Frame]: ...
    @property
    def finished(self) -> bool: ...

def file_info(
    path: object, topic: Optional[str] = None, lenient: bool = False
) -> Tuple[str, Optional[str]]: ...
def build_tensor(
    representation: str,
    t: npt.NDArray[np.int64],
    x: npt.NDArray[np.uint16],
    y: npt.NDArray[np.uint16],
    p: npt.NDArray[np.uint8],
    sensor_size: Tuple[int, int],
    t_ref_us: Optional[int] = None,
    crop: Optional[Tuple[int, int, int, int]] = None,
    resize: Optional[Tuple[int, int]] = None,
    swap_colors: bool = False,
    normalize_voxel: bool = True,
    histogram_clip: Optional[int] = None,
    histogram_normalize: bool = False,
    tau_us: float = 50000.0,
) -> _F32: ...
def evaluate(
    pred: _F32,
    target: _F32,
    clip_distance: float = ...,
    reg_factor: float = ...,
    units: str = "normalized",
    crop_ymax: Optional[int] = None,
    skip_empty: bool = False,
    constant_baseline: Optional[float] = None,
) -> str: ...
def to_metres(depth: _F32, clip_distance: float = ..., reg_factor: float = ...) -> _F32: ...
def infer(
    engine: NativeEngine,
    input: str,
    output: str,
    format: Optional[str] = None,
    units: Optional[str] = None,
    topic: Optional[str] = None,
    bin_us: int = 50000,
    bin_events: Optional[int] = None,
    representation: str = "frame",
    swap_colors: bool = False,
    crop: Optional[Tuple[int, int, int, int]] = None,
    resize: Optional[Tuple[int, int]] = None,
    clip_distance: float = ...,
    reg_factor: float = ...,
    start_us: Optional[int] = None,
    end_us: Optional[int] = None,
    reset_gap_us: int = 1000000,
    max_bins: Optional[int] = None,
    preview: bool = False,
    side_by_side: bool = False,
    lenient: bool = False,
    force: bool = False,
    progress: Optional[object] = None,
    sensor_size: Optional[Tuple[int, int]] = None,
) -> str: ...
