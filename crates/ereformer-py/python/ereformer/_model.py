"""The network: :class:`Model` (load, step, reset, state) and :class:`State`."""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

from . import _ereformer

__all__ = ["Model", "State", "to_metres", "DEFAULT_CLIP_DISTANCE", "DEFAULT_REG_FACTOR"]

#: ``D_max`` of the reference's depth normalisation (metres; the core's ``CLIP_DISTANCE_M``).
DEFAULT_CLIP_DISTANCE: float = _ereformer.CLIP_DISTANCE_M
#: ``α`` of the reference's depth normalisation (its ``reg_factor``; the core's ``REG_FACTOR``).
DEFAULT_REG_FACTOR: float = _ereformer.REG_FACTOR

PathLike = Union[str, "os.PathLike[str]"]


def _check_units(units: str) -> str:
    if units in ("normalized", "normalised"):
        return "normalized"
    if units in ("metres", "meters"):
        return "metres"
    raise ValueError(f'units must be "normalized" or "metres", got {units!r}')


def to_metres(
    depth: npt.ArrayLike,
    clip_distance: float = DEFAULT_CLIP_DISTANCE,
    reg_factor: float = DEFAULT_REG_FACTOR,
) -> npt.NDArray[np.float32]:
    """Normalised log depth → metres: ``D_max · exp(−α (1 − y))`` (float32, same shape)."""
    a = np.asarray(depth, dtype=np.float32)
    shape = a.shape
    a4 = a.reshape((1, 1, 1, -1)) if a.ndim != 4 else a
    out = _ereformer.to_metres(
        np.ascontiguousarray(a4), clip_distance=clip_distance, reg_factor=reg_factor
    )
    return out.reshape(shape)


class State:
    """A snapshot of a model's recurrent state, to fork or checkpoint a stream.

    Take one with ``s = model.state`` and put it back with ``model.state = s`` (on the same model
    or another one with the same network). ``size`` is ``(batch, height, width)`` of the steps it
    came from, or ``None`` for a fresh state; :meth:`arrays` gives the four tensors.
    """

    __slots__ = ("_native",)

    def __init__(self, native: _ereformer.NativeState) -> None:
        self._native = native

    @property
    def size(self) -> Optional[Tuple[int, int, int]]:
        """``(batch, height, width)``, or ``None`` when the state is empty."""
        return self._native.size

    @property
    def is_empty(self) -> bool:
        """True for the state of a model that was reset (the next step starts from zeros)."""
        return self._native.size is None

    def arrays(self) -> Optional[List[npt.NDArray[np.float32]]]:
        """The four states ``[B, N_i, C_i]`` as float32 arrays (copies), or ``None``."""
        return self._native.arrays()

    def __repr__(self) -> str:
        return f"State(size={self.size})"


class Model:
    """An EReFormer network with its recurrent state.

    Load one with :meth:`Model.load`, then call :meth:`step` once per time bin: the state is
    carried from step to step until :meth:`reset`.
    """

    __slots__ = ("_native", "path", "device")

    def __init__(self, native: _ereformer.NativeEngine, path: str, device: str) -> None:
        self._native = native
        self.path = path
        self.device = device

    @classmethod
    def load(
        cls,
        path: PathLike,
        device: str = "cpu",
        config: Union[None, Dict[str, Any], PathLike] = None,
        overrides: Optional[Dict[str, Any]] = None,
    ) -> "Model":
        """Loads a checkpoint: the reference trainer's ``.pth.tar``, or safetensors.

        ``config`` (a dict, or the path of a JSON file: the whole trainer config or its
        ``model`` section) is used when the checkpoint carries none; ``overrides`` replaces keys
        of the configuration found. ``device`` is ``"cpu"``, or ``"wgpu"`` in a wheel built with
        the ``wgpu`` feature.
        """
        config_json: Optional[str] = None
        if isinstance(config, dict):
            config_json = json.dumps(config)
        elif config is not None:
            with open(config, encoding="utf-8") as f:
                config_json = f.read()
        overrides_json = json.dumps(overrides) if overrides is not None else None
        native = _ereformer.NativeEngine.load(
            os.fspath(path), device=device, config_json=config_json, overrides_json=overrides_json
        )
        return cls(native, os.fspath(path), device)

    @property
    def config(self) -> Dict[str, Any]:
        """The network's hyper-parameters, in the reference's layout (``embed_dim``, ``depth``,
        ``num_heads``, ``window_size``, ``in_chans``, ...)."""
        result: Dict[str, Any] = json.loads(self._native.config_json())
        return result

    @property
    def in_chans(self) -> int:
        """Input channels the network takes (3 for the reference's ``frame`` input)."""
        return self._native.in_chans

    @property
    def steps_since_reset(self) -> int:
        """Steps run since the last reset."""
        return self._native.steps_since_reset

    def step(
        self,
        x: npt.NDArray[np.float32],
        units: str = "normalized",
        clip_distance: float = DEFAULT_CLIP_DISTANCE,
        reg_factor: float = DEFAULT_REG_FACTOR,
    ) -> npt.NDArray[np.float32]:
        """One time bin: ``x`` float32 ``[C, H, W]`` or ``[B, C, H, W]`` → depth ``[1, H, W]`` or
        ``[B, 1, H, W]``.

        The result is the network's normalised log depth, or metres with ``units="metres"``
        (``clip_distance`` and ``reg_factor`` are the normalisation's ``D_max`` and ``α``). A
        C-contiguous float32 input is read in place; the GIL is released while the network runs.
        """
        units = _check_units(units)
        if not isinstance(x, np.ndarray):
            raise TypeError(f"x must be a numpy array, got {type(x).__name__}")
        if x.dtype != np.float32:
            raise TypeError(f"x must be float32, got dtype {x.dtype} (use x.astype(np.float32))")
        out: npt.NDArray[np.float32]
        if x.ndim == 3:
            out = self._native.step(x[np.newaxis])[0]
        elif x.ndim == 4:
            out = self._native.step(x)
        else:
            raise ValueError(f"x must be [C, H, W] or [B, C, H, W], got shape {x.shape}")
        if units == "metres":
            out = to_metres(out, clip_distance, reg_factor)
        return out

    def reset(self) -> None:
        """Forgets the recurrent state: the next step starts from zeros."""
        self._native.reset()

    @property
    def state(self) -> State:
        """The carried recurrent state (a snapshot); assign a :class:`State` to restore one."""
        return State(self._native.get_state())

    @state.setter
    def state(self, value: State) -> None:
        if not isinstance(value, State):
            raise TypeError(f"state must be an ereformer.State, got {type(value).__name__}")
        self._native.set_state(value._native)

    def state_from_arrays(
        self, arrays: List[npt.NDArray[np.float32]], size: Tuple[int, int, int]
    ) -> State:
        """A :class:`State` from four float32 arrays ``[B, N_i, C_i]`` (e.g. saved with
        :meth:`State.arrays`) for steps of ``size = (batch, height, width)``."""
        if len(arrays) != 4:
            raise ValueError(f"a state has 4 arrays, got {len(arrays)}")
        arrs = [np.ascontiguousarray(a, dtype=np.float32) for a in arrays]
        for i, a in enumerate(arrs):
            if a.ndim != 3:
                raise ValueError(f"state array {i} must be [B, N, C], got shape {a.shape}")
        b, h, w = size
        return State(self._native.state_from_arrays(arrs, (int(b), int(h), int(w))))

    def __repr__(self) -> str:
        return f"Model({self.path!r}, device={self.device!r}, config={self.config})"
