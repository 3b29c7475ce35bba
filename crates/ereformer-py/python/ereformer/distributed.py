"""Many recordings at once on a Ray cluster: :func:`infer_many`.

Ray is an optional dependency (``pip install "ereformer[ray]"``); it is imported when
:func:`infer_many` runs, not when this module is.
"""

from __future__ import annotations

import importlib
import inspect
import json
import os
import shutil
import struct
import sys
import time
from pathlib import Path
from typing import IO, Any, Dict, List, Optional, Sequence, Tuple, Union

from ._infer import infer
from ._model import Model

__all__ = ["infer_many", "output_state", "split_windows"]

PathLike = Union[str, "os.PathLike[str]"]

#: Options of :func:`ereformer.infer` that make no sense for a job spread over processes:
#: the per-bin callback cannot cross to the driver, and ``force`` is :func:`infer_many`'s own.
_NOT_PASSED = {"input", "output", "weights", "progress", "force"}
_INFER_OPTIONS = set(inspect.signature(infer).parameters) - _NOT_PASSED

#: One model per checkpoint and settings in each worker process, kept between its tasks.
_MODELS: Dict[Tuple[str, int, int, str, str], Model] = {}


def infer_many(
    recordings: Sequence[PathLike],
    output_dir: PathLike,
    *,
    weights: PathLike,
    address: Optional[str] = None,
    windows: int = 1,
    num_cpus: float = 1,
    max_retries: int = 3,
    force: bool = False,
    progress: Optional[bool] = None,
    ray_options: Optional[Dict[str, Any]] = None,
    **infer_options: Any,
) -> List[Dict[str, Any]]:
    """Runs :func:`ereformer.infer` on every recording, each as a Ray task.

    Writes what ``ereformer infer REC1 REC2 ... -o OUTPUT_DIR`` writes: ``<stem>.mcap`` per
    recording for the MCAP format, else a ``<stem>/`` folder, with ``_w000``, ``_w001``, ...
    after the stem when ``windows`` > 1. ``windows=N`` cuts each recording (or its
    ``start_us``..``end_us`` part) into ``N`` equal windows, as ``--batch N`` does, each its
    own task. ``infer_options`` are :func:`ereformer.infer`'s keyword arguments (``format``,
    ``units``, ``crop``, ``resize``, ``bin_us``, ``representation``, ``topic``,
    ``max_bins``, ...); ``format`` defaults to ``"mcap"`` (one self-describing file per
    output).

    ``address`` is given to ``ray.init`` (``None`` starts or joins a local cluster, as
    ``ray.init()`` does); if Ray is already initialised in this process, that cluster is used
    and left connected, else the driver disconnects at the end (a local cluster it started
    stops). ``weights``, the recordings and ``output_dir`` must be paths that every node sees
    (made absolute here).

    Each task gets ``num_cpus`` CPUs from Ray and sizes the native thread pool to them
    (``EREFORMER_THREADS``). A task whose worker dies is run again up to ``max_retries``
    times; a task that raises is not. An output that is already complete (its MCAP
    ``ereformer_depth`` metadata says ``complete`` = ``true``; a folder with
    ``timestamps.txt`` and no ``INCOMPLETE`` file) is skipped unless ``force``; an incomplete
    one is replaced. ``progress`` shows a bar over the outputs on stderr (default: when stderr
    is a terminal). ``ray_options`` go to every task's ``.options()`` (``resources``,
    ``memory``, ``scheduling_strategy``, ...).

    Returns one dict per output, recordings in the order given and their windows in order:
    ``recording``, ``output``, ``status`` (``"done"``, ``"skipped"`` or ``"failed"``),
    ``error`` (the message of a failure, else ``None``), ``bins``, ``events``, ``seconds``
    (the task's wall time), ``window`` (its index, ``None`` without windows), ``start_us``
    and ``end_us`` (offsets from the first event, ``None`` when not set). A recording that
    cannot be read fails alone; with windows, one that cannot be split gives one failed dict
    with ``output`` and ``window`` ``None``. A skipped output's ``bins`` are read from it and
    its ``events`` are ``None``.
    """
    unknown = sorted(set(infer_options) - _INFER_OPTIONS)
    if unknown:
        raise TypeError(f"infer_many() got unexpected keyword arguments {unknown}")
    if isinstance(weights, Model):
        raise TypeError("weights must be a checkpoint path that every node can read, not a Model")
    if windows < 1:
        raise ValueError("windows must be at least 1")
    if num_cpus <= 0:
        raise ValueError("num_cpus must be positive")
    if max_retries < 0:
        raise ValueError("max_retries must be non-negative")
    options = dict(infer_options)
    if options.get("format") is None:
        options["format"] = "mcap"
    if not isinstance(options["format"], str):
        raise TypeError(f"format must be a string, got {options['format']!r}")
    options["format"] = options["format"].lower()
    if isinstance(options.get("config"), (str, os.PathLike)):
        options["config"] = os.path.abspath(options["config"])
    if options.get("sensor_size") is not None:
        options["sensor_size"] = tuple(int(v) for v in options["sensor_size"])
    out_dir = os.path.abspath(output_dir)
    inputs = [os.path.abspath(r) for r in recordings]
    stems = [_stem(r, i) for i, r in enumerate(recordings)]
    seen: Dict[str, str] = {}
    for stem, path in zip(stems, inputs):
        if stem in seen:
            raise ValueError(f"{seen[stem]} and {path} would both write {stem!r} in {out_dir}")
        seen[stem] = path

    try:
        ray: Any = importlib.import_module("ray")
    except ImportError as e:
        raise ImportError(
            'ereformer.distributed.infer_many needs Ray: pip install "ereformer[ray]"'
        ) from e
    os.makedirs(out_dir, exist_ok=True)
    started = not ray.is_initialized()
    if started:
        ray.init(address=address)
    try:
        # Every task of the call runs in workers with the same environment, so they share
        # their processes (and so their loaded model).
        task_options: Dict[str, Any] = {
            "num_cpus": num_cpus,
            "max_retries": max_retries,
            "retry_exceptions": False,
            **(ray_options or {}),
        }
        # The thread pool's size is read once per process: give the workers of this call the
        # variable (merged into a runtime_env the caller gave).
        runtime_env = dict(task_options.get("runtime_env") or {})
        runtime_env["env_vars"] = {
            **(runtime_env.get("env_vars") or {}),
            "EREFORMER_THREADS": str(max(1, int(num_cpus))),
        }
        task_options["runtime_env"] = runtime_env
        run = ray.remote(_run_task).options(**task_options)
        plan = ray.remote(_plan_task).options(**task_options)
        weights_path = os.path.abspath(weights)
        results: List[List[Dict[str, Any]]] = [[] for _ in inputs]
        pending: Dict[Any, Tuple[str, int, int, Dict[str, Any]]] = {}

        def submit(i: int, window: Optional[int], start: Optional[int], end: Optional[int]) -> None:
            name = stems[i] + ("" if window is None else f"_w{window:03}")
            if options["format"] == "mcap":
                name += ".mcap"
            job = {
                "recording": inputs[i],
                "output": os.path.join(out_dir, name),
                "window": window,
                "start_us": start,
                "end_us": end,
                "weights": weights_path,
                "force": force,
                "options": options,
            }
            results[i].append({})
            pending[run.remote(job)] = ("run", i, len(results[i]) - 1, job)

        for i, path in enumerate(inputs):
            if windows == 1:
                submit(i, None, options.get("start_us"), options.get("end_us"))
            else:
                pending[plan.remote(path, windows, options)] = ("plan", i, 0, {})
        unit = "recordings" if windows == 1 else "windows"
        bar = _Bar(sys.stderr, len(inputs) * windows, unit) if _show(progress) else None
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    kind, i, k, job = pending.pop(ref)
                    try:
                        value = ray.get(ref)
                    except Exception as e:  # a worker lost more often than max_retries
                        value = _message(e) if kind == "plan" else _result(job, error=_message(e))
                    if kind == "plan":
                        if isinstance(value, str):
                            results[i].append(_failed_plan(inputs[i], value))
                            if bar is not None:
                                bar.add("failed", windows)
                        else:
                            if bar is not None:
                                bar.total -= windows - len(value)
                            for w, (w_start, w_end) in enumerate(value):
                                submit(i, w, w_start, w_end)
                    else:
                        results[i][k] = value
                        if bar is not None:
                            bar.add(value["status"], 1)
        except BaseException:
            # Ctrl-C or a lost driver connection: stop what is still queued or running.
            for ref in pending:
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # already finished, or the cluster is gone
                    pass
            raise
        finally:
            if bar is not None:
                bar.close()
        return [r for per_recording in results for r in per_recording]
    finally:
        if started:
            ray.shutdown()


def output_state(path: PathLike, format: str = "mcap") -> str:
    """Whether ``path`` holds a finished output of ``format``: ``"complete"``,
    ``"incomplete"`` (marked incomplete, or not a whole output: a truncated MCAP file, a folder
    without ``timestamps.txt``), ``"missing"`` or ``"foreign"`` (a folder where an MCAP file
    belongs, or a file where a folder does)."""
    p = Path(path)
    if not os.path.lexists(p):
        return "missing"
    if format.lower() == "mcap":
        if not p.is_file():
            return "foreign"
        meta = _mcap_metadata(p, "ereformer_depth")
        return "complete" if meta is not None and meta.get("complete") == "true" else "incomplete"
    if not p.is_dir():
        return "foreign"
    if (p / "timestamps.txt").is_file() and not os.path.lexists(p / "INCOMPLETE"):
        return "complete"
    return "incomplete"


def _stem(recording: PathLike, i: int) -> str:
    """The output name's stem, as the CLI takes it (Rust's ``Path::file_stem``)."""
    name = Path(recording).name
    if name in ("", ".", ".."):
        return f"input{i}"
    return Path(name).stem or name


def _show(progress: Optional[bool]) -> bool:
    if progress is None:
        return sys.stderr.isatty()
    return progress


class _Bar:
    """A one-line bar over the outputs: ``[#####-----] 5/10 recordings (4 done, 1 skipped)``."""

    def __init__(self, stream: IO[str], total: int, unit: str) -> None:
        self.stream = stream
        self.total = total
        self.unit = unit
        self.counts = {"done": 0, "skipped": 0, "failed": 0}
        self.t0 = time.monotonic()
        self._draw()

    def add(self, status: str, n: int) -> None:
        self.counts[status] = self.counts.get(status, 0) + n
        self._draw()

    def close(self) -> None:
        self._draw()
        self.stream.write("\n")
        self.stream.flush()

    def _draw(self) -> None:
        n = sum(self.counts.values())
        total = max(self.total, n, 1)
        width = 30
        filled = width * n // total
        detail = ", ".join(f"{v} {k}" for k, v in self.counts.items() if v)
        self.stream.write(
            f"\r[{'#' * filled}{'-' * (width - filled)}] {n}/{total} {self.unit}"
            f"{f' ({detail})' if detail else ''} {time.monotonic() - self.t0:.0f} s"
        )
        self.stream.flush()


def _result(job: Dict[str, Any], error: Optional[str] = None) -> Dict[str, Any]:
    """A failed result for ``job``, to be updated with what the task did."""
    return {
        "recording": job["recording"],
        "output": job["output"],
        "status": "failed",
        "error": error,
        "bins": None,
        "events": None,
        "seconds": None,
        "window": job["window"],
        "start_us": job["start_us"],
        "end_us": job["end_us"],
    }


def _failed_plan(recording: str, error: str) -> Dict[str, Any]:
    return _result(
        {"recording": recording, "output": None, "window": None, "start_us": None, "end_us": None},
        error,
    )


def _message(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def split_windows(
    recording: PathLike,
    n: int,
    *,
    topic: Optional[str] = None,
    lenient: bool = False,
    start_us: Optional[int] = None,
    end_us: Optional[int] = None,
    bin_us: Optional[int] = None,
    bin_ms: Optional[float] = None,
    bin_events: Optional[int] = None,
) -> List[Tuple[int, int]]:
    """The ``(start_us, end_us)`` windows ``ereformer infer --batch n`` cuts ``recording``
    into: ``start_us``..``end_us`` (default the whole recording, offsets from the first
    event) in ``n`` equal parts, rounded up to whole bins with duration bins, so the last
    window may be shorter and fewer than ``n`` windows may be needed. Without ``end_us`` the
    recording is read once (:func:`ereformer.info`)."""
    from ._events import info

    if n < 1:
        raise ValueError("n must be at least 1")
    start = 0 if start_us is None else int(start_us)
    if end_us is not None:
        end = int(end_us)
    else:
        # The topic infer would read: the one asked for, else the file's only event topic.
        topics = info(recording, topic=topic, lenient=lenient, strict=True)["topics"]
        facts = [t for t in topics if t.get("first_t_us") is not None]
        if not facts:
            raise ValueError(f"{os.fspath(recording)}: no events to split into windows")
        if len(facts) > 1:
            raise ValueError(f"{os.fspath(recording)} has {len(facts)} event topics: give topic")
        end = facts[0]["last_t_us"] - facts[0]["first_t_us"] + 1
    if end <= start:
        raise ValueError(f"{os.fspath(recording)}: the window {start}..{end} µs is empty")
    total = end - start
    length = (total + n - 1) // n
    if bin_events is None:
        us = bin_us if bin_us is not None else round((bin_ms or 50.0) * 1000)
        if us > 0:
            length = (length + us - 1) // us * us
    length = max(length, 1)
    out = []
    for k in range(n):
        s = start + k * length
        if s >= end:
            break
        out.append((s, min(s + length, end)))
    return out


def _plan_task(recording: str, n: int, options: Dict[str, Any]) -> Union[str, List[Tuple[int, int]]]:
    """A Ray task: the recording's windows, or the error message if it cannot be split."""
    try:
        return split_windows(
            recording,
            n,
            **{k: options.get(k) for k in ("topic", "start_us", "end_us", "bin_us", "bin_ms", "bin_events")},
            lenient=bool(options.get("lenient", False)),
        )
    except Exception as e:  # any failure is this recording's alone
        return _message(e)


def _model(weights: str, device: str, config: Any) -> Model:
    """The worker's model for these settings, loaded once (a changed file loads again)."""
    st = os.stat(weights)
    key = (weights, st.st_mtime_ns, st.st_size, device, json.dumps(config, sort_keys=True, default=str))
    model = _MODELS.get(key)
    if model is None:
        model = Model.load(weights, device=device, config=config)
        _MODELS.clear()
        _MODELS[key] = model
    return model


def _remove_partials(output: str) -> None:
    """Removes what a killed earlier attempt left: the hidden ``.NAME.partial-*`` temporaries."""
    parent, name = os.path.split(output)
    prefix = f".{name}.partial-"
    for entry in os.scandir(parent):
        if entry.name.startswith(prefix):
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                try:
                    os.unlink(entry.path)
                except FileNotFoundError:
                    pass


def _output_counts(output: str, fmt: str) -> Optional[int]:
    """The frames a complete output holds."""
    try:
        if fmt == "mcap":
            meta = _mcap_metadata(Path(output), "ereformer_depth")
            return None if meta is None or "frames" not in meta else int(meta["frames"])
        with open(os.path.join(output, "timestamps.txt")) as f:
            return sum(1 for line in f if line.strip())
    except (OSError, ValueError):
        return None


def _run_task(job: Dict[str, Any]) -> Dict[str, Any]:
    """A Ray task: one output (a recording, or a window of one)."""
    t0 = time.perf_counter()
    output: str = job["output"]
    options: Dict[str, Any] = dict(job["options"])
    fmt: str = options["format"]
    result = _result(job)
    try:
        state = output_state(output, fmt)
        if state == "complete" and not job["force"]:
            result.update(status="skipped", bins=_output_counts(output, fmt))
            return result
        if state == "foreign":
            raise FileExistsError(
                f"{output} exists and is not a {fmt} output; remove it or choose another folder"
            )
        _remove_partials(output)
        options["start_us"], options["end_us"] = job["start_us"], job["end_us"]
        device = options.pop("device", "cpu")
        config = options.pop("config", None)
        model = _model(job["weights"], device, config)
        summary = infer(job["recording"], output, model, force=state != "missing", **options)
        result.update(status="done", bins=summary.get("bins"), events=summary.get("events"))
    except Exception as e:  # a failure is this output's alone
        result["error"] = _message(e)
        # An IncompleteError's output holds the bins done before the error.
        partial = getattr(e, "summary", None)
        if isinstance(partial, dict):
            result.update(bins=partial.get("bins"), events=partial.get("events"))
    finally:
        result["seconds"] = time.perf_counter() - t0
    return result


# --- MCAP metadata, read without the `mcap` package ------------------------------------------

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET = 0x02, 0x0C, 0x0D, 0x0E


def _string(data: bytes, pos: int) -> Tuple[str, int]:
    (n,) = struct.unpack_from("<I", data, pos)
    pos += 4
    if pos + n > len(data):
        raise ValueError("string runs past its record")
    return data[pos : pos + n].decode("utf-8"), pos + n


def _read_record(f: IO[bytes], offset: int, size: int) -> Tuple[int, bytes]:
    f.seek(offset)
    head = f.read(9)
    if len(head) < 9:
        raise ValueError(f"record at {offset} is cut off")
    op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
    if offset + 9 + length > size:
        raise ValueError(f"record at {offset} runs past the end of the file")
    body = f.read(length)
    return op, body


def _metadata_record(body: bytes) -> Tuple[str, Dict[str, str]]:
    name, pos = _string(body, 0)
    (n,) = struct.unpack_from("<I", body, pos)
    pos += 4
    end = pos + n
    if end > len(body):
        raise ValueError("metadata map runs past its record")
    values: Dict[str, str] = {}
    while pos < end:
        key, pos = _string(body, pos)
        values[key], pos = _string(body, pos)
    return name, values


def _mcap_metadata(path: Path, name: str) -> Optional[Dict[str, str]]:
    """The metadata record ``name`` of an MCAP file, or ``None`` if it has none or the file is
    not a whole MCAP file (no closing magic: cut off while being written elsewhere).

    Reads the summary's metadata index (a few small reads); a file without one is walked
    record by record, which skips over chunks without reading them.
    """
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            if size < 2 * len(_MAGIC) + 29:
                return None
            f.seek(0)
            if f.read(len(_MAGIC)) != _MAGIC:
                return None
            f.seek(size - len(_MAGIC) - 29)
            tail = f.read(29 + len(_MAGIC))
            if tail[29:] != _MAGIC or tail[0] != _OP_FOOTER:
                return None
            summary_start, offsets_start = struct.unpack_from("<QQ", tail, 9)
            footer = size - len(_MAGIC) - 29
            index_offsets: List[int] = []
            if summary_start:
                # The metadata index records: from the summary offsets if present, else by
                # walking the summary section.
                groups: List[Tuple[int, int]] = []
                if offsets_start:
                    pos = offsets_start
                    while pos < footer:
                        op, body = _read_record(f, pos, size)
                        if op == _OP_SUMMARY_OFFSET and body[0] == _OP_METADATA_INDEX:
                            groups.append(struct.unpack_from("<QQ", body, 1))
                        pos += 9 + len(body)
                else:
                    groups.append((summary_start, footer - summary_start))
                for start, length in groups:
                    pos = start
                    while pos < start + length:
                        op, body = _read_record(f, pos, size)
                        if op == _OP_METADATA_INDEX and _string(body, 16)[0] == name:
                            index_offsets.append(struct.unpack_from("<Q", body, 0)[0])
                        pos += 9 + len(body)
                if not index_offsets and offsets_start:
                    return None
            if index_offsets:
                op, body = _read_record(f, index_offsets[-1], size)
                if op != _OP_METADATA:
                    return None
                return _metadata_record(body)[1]
            # No summary index: walk the data section's records.
            found: Optional[Dict[str, str]] = None
            pos = len(_MAGIC)
            end = summary_start or footer
            while pos < end:
                f.seek(pos)
                head = f.read(9)
                if len(head) < 9:
                    return None
                op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
                if op == _OP_METADATA:
                    record_name, values = _metadata_record(f.read(length))
                    if record_name == name:
                        found = values
                pos += 9 + length
            return found
    except (OSError, ValueError, struct.error, UnicodeDecodeError, IndexError):
        return None
