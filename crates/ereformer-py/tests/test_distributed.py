"""`ereformer.distributed.infer_many` on a local 2-CPU Ray cluster: outputs bit for bit equal to
lone `ereformer.infer` runs, windows as `--batch N` cuts them, a damaged recording failing alone,
reruns skipping what is complete and redoing what is not, and a worker killed mid-write."""

from __future__ import annotations

import importlib.util
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import ereformer
from ereformer.distributed import infer_many, output_state, split_windows
from conftest import FIXTURES, REPO_ROOT, need

DAVIS = REPO_ROOT / "examples" / "recordings" / "davis346_dvs_ros1.mcap"
RAW = REPO_ROOT / "examples" / "recordings" / "evt3_vga.raw"

if importlib.util.find_spec("ray") is None:
    if os.environ.get("EREFORMER_REQUIRE_RAY") == "1":
        raise RuntimeError('Ray is required here (EREFORMER_REQUIRE_RAY=1): pip install "ereformer[ray]"')
    pytest.skip('Ray is not installed (pip install "ereformer[ray]")', allow_module_level=True)


@pytest.fixture(scope="module")
def cluster():
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def read_mcap(path: Path):
    """The depth topic's messages: `(log_time, data)`, and the `ereformer_depth` metadata."""
    reader_mod = pytest.importorskip("mcap.reader")
    with open(path, "rb") as f:
        reader = reader_mod.make_reader(f)
        msgs = [(m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages() if ch.topic.endswith("depth")]
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return msgs, meta.get("ereformer_depth")


def assert_same_folder(got: Path, want: Path):
    names = sorted(p.name for p in want.iterdir())
    assert sorted(p.name for p in got.iterdir()) == names
    assert "timestamps.txt" in names
    for name in names:
        if name.endswith(".npy"):
            np.testing.assert_array_equal(np.load(got / name), np.load(want / name), err_msg=name)
        else:
            assert (got / name).read_bytes() == (want / name).read_bytes(), name


def test_outputs_equal_lone_infer_and_a_rerun_skips(cluster, tmp_path, tiny_model_path, capsys):
    unreadable = need(FIXTURES / "error_unknown_schema.mcap")
    options = dict(format="npy", units="normalized", resize=(48, 64), max_bins=4)
    out = tmp_path / "out"
    results = infer_many([DAVIS, unreadable, RAW], out, weights=tiny_model_path, **options)

    assert [r["recording"] for r in results] == [str(DAVIS), str(unreadable), str(RAW)]
    assert [r["status"] for r in results] == ["done", "failed", "done"]
    for r in results:
        assert set(r) == {"recording", "output", "status", "error", "bins", "events", "seconds",
                          "window", "start_us", "end_us"}
    bad = results[1]
    assert "EventsError" in bad["error"] and "sensor_msgs/msg/Image" in bad["error"], bad["error"]
    assert not (out / "error_unknown_schema").exists()
    model = ereformer.Model.load(tiny_model_path)
    (tmp_path / "lone").mkdir()
    for r, rec in ((results[0], DAVIS), (results[2], RAW)):
        assert r["output"] == str(out / rec.stem) and r["error"] is None
        lone = ereformer.infer(rec, tmp_path / "lone" / rec.stem, weights=model, **options)
        assert (r["bins"], r["events"]) == (lone["bins"], lone["events"]) == (4, r["events"])
        assert r["seconds"] > 0
        assert output_state(r["output"], "npy") == "complete"
        assert_same_folder(Path(r["output"]), tmp_path / "lone" / rec.stem)

    # A second call redoes nothing that is complete; the unreadable file fails again.
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    capsys.readouterr()
    again = infer_many([DAVIS, unreadable, RAW], out, weights=tiny_model_path, progress=True, **options)
    assert [r["status"] for r in again] == ["skipped", "failed", "skipped"]
    assert "] 3/3 recordings (2 skipped, 1 failed)" in capsys.readouterr().err
    assert again[0]["bins"] == again[2]["bins"] == 4
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before
    # force redoes them.
    forced = infer_many([DAVIS], out, weights=tiny_model_path, force=True, **options)
    assert forced[0]["status"] == "done"
    assert_same_folder(out / DAVIS.stem, tmp_path / "lone" / DAVIS.stem)


def test_windows_are_the_batch_split_and_equal_lone_windows(cluster, tmp_path, tiny_model_path):
    (facts,) = ereformer.info(DAVIS)["topics"]
    span = facts["last_t_us"] - facts["first_t_us"] + 1
    # `--batch 3` arithmetic: a third of the span, rounded up to whole 50 ms bins.
    third = (span + 2) // 3
    length = (third + 49_999) // 50_000 * 50_000
    want = [(k * length, min((k + 1) * length, span)) for k in range(3) if k * length < span]
    assert split_windows(DAVIS, 3) == want
    assert split_windows(DAVIS, 2, start_us=100_000, end_us=400_000, bin_events=1000) == [
        (100_000, 250_000), (250_000, 400_000)]

    options = dict(resize=(48, 64), max_bins=3)
    out = tmp_path / "out"
    results = infer_many([DAVIS], out, weights=tiny_model_path, windows=3, **options)
    assert [r["window"] for r in results] == list(range(len(want)))
    assert [(r["start_us"], r["end_us"]) for r in results] == want
    model = ereformer.Model.load(tiny_model_path)
    for r, (s, e) in zip(results, want):
        assert r["status"] == "done", r
        assert r["output"] == str(out / f"{DAVIS.stem}_w{r['window']:03}.mcap")
        lone = tmp_path / f"lone_{r['window']}.mcap"
        ereformer.infer(DAVIS, lone, weights=model, start_us=s, end_us=e, **options)
        got, meta = read_mcap(Path(r["output"]))
        expected, _ = read_mcap(lone)
        assert len(got) == 3 and got == expected
        assert meta is not None and meta["complete"] == "true"
        # The package's own metadata reader agrees with the mcap package's.
        assert ereformer.distributed._mcap_metadata(Path(r["output"]), "ereformer_depth") == meta
        assert output_state(r["output"]) == "complete"
    again = infer_many([DAVIS], out, weights=tiny_model_path, windows=3, **options)
    assert [r["status"] for r in again] == ["skipped"] * len(want)
    assert [r["bins"] for r in again] == [3] * len(want)


def test_incomplete_and_foreign_outputs(cluster, tmp_path, tiny_model_path):
    out = tmp_path / "out"
    out.mkdir()
    options = dict(resize=(48, 64), max_bins=2)
    # A cut-off MCAP file (no closing magic) and a folder without timestamps are not outputs
    # that are done: they are redone. A folder where an MCAP file belongs is left alone.
    (out / f"{DAVIS.stem}.mcap").write_bytes(DAVIS.read_bytes()[:5000])
    (out / "evt3_vga").mkdir()
    assert output_state(out / f"{DAVIS.stem}.mcap") == "incomplete"
    assert output_state(out / "evt3_vga", "npy") == "incomplete"
    assert output_state(out / "nothing.mcap") == "missing"
    assert output_state(out / "evt3_vga", "mcap") == "foreign"
    results = infer_many([DAVIS], out, weights=tiny_model_path, **options)
    assert results[0]["status"] == "done"
    assert output_state(results[0]["output"]) == "complete"
    folder = infer_many([RAW], out, weights=tiny_model_path, format="npy", **options)
    assert folder[0]["status"] == "done" and (out / "evt3_vga" / "timestamps.txt").is_file()
    (out / "evt3_vga.mcap").mkdir()
    foreign = infer_many([RAW], out, weights=tiny_model_path, **options)
    assert foreign[0]["status"] == "failed" and "is not a mcap output" in foreign[0]["error"]


def damaged_davis(folder: Path) -> Path:
    """The DAVIS346 demo with 64 bytes flipped inside a chunk two thirds in: readable up to
    there, then an error midway."""
    reader_mod = pytest.importorskip("mcap.reader")
    with open(DAVIS, "rb") as f:
        chunks = reader_mod.make_reader(f).get_summary().chunk_indexes
    data = bytearray(DAVIS.read_bytes())
    chunk = chunks[len(chunks) * 2 // 3]
    middle = chunk.chunk_start_offset + 9 + chunk.chunk_length // 2
    data[middle : middle + 64] = bytes(b ^ 0xA5 for b in data[middle : middle + 64])
    path = folder / "davis346_damaged.mcap"
    path.write_bytes(bytes(data))
    return path


def test_a_job_failing_midway_keeps_its_bins_marked_incomplete_and_is_redone(cluster, tmp_path, tiny_model_path):
    damaged = damaged_davis(tmp_path)
    out = tmp_path / "out"
    options = dict(resize=(48, 64))
    first = infer_many([damaged, DAVIS], out, weights=tiny_model_path, **options)
    assert [r["status"] for r in first] == ["failed", "done"]
    bad = first[0]
    assert bad["error"].startswith("IncompleteError") and bad["bins"] > 0, bad
    with pytest.raises(ereformer.IncompleteError) as lone:
        ereformer.infer(damaged, tmp_path / "lone.mcap", weights=tiny_model_path, **options)
    assert bad["bins"] == lone.value.summary["bins"]
    got, meta = read_mcap(Path(bad["output"]))
    assert got == read_mcap(tmp_path / "lone.mcap")[0] and len(got) == bad["bins"]
    assert meta["complete"] == "false" and meta["error"]
    assert output_state(bad["output"]) == "incomplete"
    # A rerun redoes the incomplete output (failing the same way) and skips the whole one.
    again = infer_many([damaged, DAVIS], out, weights=tiny_model_path, **options)
    assert [r["status"] for r in again] == ["failed", "skipped"]
    assert again[0]["bins"] == bad["bins"] and again[0]["error"] == bad["error"]


def test_argument_errors(tmp_path, tiny_model_path):
    with pytest.raises(TypeError, match="progres"):
        infer_many([DAVIS], tmp_path, weights=tiny_model_path, progres=True)
    with pytest.raises(TypeError, match="Model"):
        infer_many([DAVIS], tmp_path, weights=ereformer.Model.load(tiny_model_path))
    with pytest.raises(ValueError, match="both write"):
        infer_many([DAVIS, tmp_path / "x" / DAVIS.name], tmp_path, weights=tiny_model_path)
    with pytest.raises(ValueError, match="windows"):
        infer_many([DAVIS], tmp_path, weights=tiny_model_path, windows=0)


def _holders(path_prefix: str):
    """Processes holding a file whose path starts with `path_prefix` open (Linux /proc)."""
    pids = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                if os.readlink(f"/proc/{pid}/fd/{fd}").startswith(path_prefix):
                    pids.append(int(pid))
                    break
        except OSError:
            continue
    return pids


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="finds the writing worker through /proc")
def test_a_worker_killed_mid_write_is_retried_and_leaves_a_whole_output(cluster, tmp_path, tiny_model_path):
    out = tmp_path / "out"
    out.mkdir()
    target = out / f"{DAVIS.stem}.mcap"
    # What an earlier killed run left behind is neither an output nor kept.
    stale = out / f".{target.name}.partial-old123"
    stale.write_bytes(b"\x89MCAP0\r\n")
    killed = []
    stop = threading.Event()

    def kill_the_writer():
        while not stop.is_set() and not killed:
            for entry in os.scandir(out):
                if entry.name.startswith(f".{target.name}.partial-") and entry.path != str(stale):
                    for pid in _holders(entry.path):
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
            time.sleep(0.002)

    watcher = threading.Thread(target=kill_the_writer)
    watcher.start()
    try:
        # Full sensor size and every bin: long enough for the watcher to catch the write.
        results = infer_many([DAVIS], out, weights=tiny_model_path, max_retries=2)
    finally:
        stop.set()
        watcher.join()
    assert killed, "the watcher found no worker writing the output"
    assert results[0]["status"] == "done", results[0]
    assert sorted(p.name for p in out.iterdir()) == [target.name]
    lone = tmp_path / "lone.mcap"
    summary = ereformer.infer(DAVIS, lone, weights=tiny_model_path)
    got, meta = read_mcap(target)
    assert got == read_mcap(lone)[0] and len(got) == summary["bins"] == results[0]["bins"]
    assert meta is not None and meta["complete"] == "true"


def test_no_ray_message(monkeypatch, tmp_path, tiny_model_path):
    def no_ray(name, package=None):
        raise ImportError(f"No module named {name!r}")

    monkeypatch.setattr(ereformer.distributed.importlib, "import_module", no_ray)
    with pytest.raises(ImportError, match=r'pip install "ereformer\[ray\]"'):
        infer_many([DAVIS], tmp_path, weights=tiny_model_path)
