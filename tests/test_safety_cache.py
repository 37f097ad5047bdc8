"""Cache safety: a truncated scene file gives one message naming it and the hint
wherever it is opened; a scene file replaced while a run reads it (DataLoader workers reopening it) is still read
as the version whose index the run loaded, or refused with one line."""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from test_dataset import make_scene

from stp3.config import load_config
from stp3.data import cache
from stp3.data.dataset import SequenceDataset, make_dataloader
from stp3.errors import CacheError, UserError

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def tiny():
    return load_config("tiny", ["data.num_workers=2", "data.persistent_workers=false", "optim.batch_size=1"])


def _truncate(path: Path, keep: float = 1 / 3) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


# ------------------------------------------------------------------------------------------ 7: truncated .h5


def test_truncated_scene_file_is_named_everywhere(tmp_path, tiny):
    make_scene(tiny, tmp_path)
    cache.write_manifest(tmp_path)
    f = cache.scene_file(tmp_path, "scene-0001")
    _truncate(f)
    hint = "stp3 preprocess --check"
    for call in (
        lambda: SequenceDataset(tmp_path, tiny, "train"),
        lambda: cache.SceneReader(f),
        lambda: cache.read_attrs(f),
        lambda: cache.hash_scene(f),
    ):
        with pytest.raises(CacheError) as e:
            call()
        msg = str(e.value)
        assert str(f) in msg and hint in msg and "\n" not in msg, msg
        assert isinstance(e.value, UserError)
    assert not cache.is_complete(f)
    res = cache.check_scene(f)
    assert not res.ok and "truncated" in res.problems[0]


def test_truncated_scene_file_on_the_command_line(tmp_path, tiny):
    """`stp3 train` on a cache whose only scene file was cut: one error line naming the file and the hint."""
    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()
    make_scene(tiny, cache_dir)
    cache.write_manifest(cache_dir)
    f = cache.scene_file(cache_dir, "scene-0001")
    _truncate(f)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "stp3cli",
            "train",
            "--stage",
            "perception",
            "--cache",
            str(cache_dir),
            "--config",
            "tiny",
            "--out",
            str(tmp_path / "run"),
            "--max-steps",
            "1",
            "--device",
            "cpu",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    assert str(f) in errors[0] and "stp3 preprocess --check" in errors[0], errors[0]


def test_unreadable_chunk_is_named(tmp_path, tiny):
    """A file that opens but whose data is cut (the index survives): the read names the file, not h5py."""
    make_scene(tiny, tmp_path)
    f = cache.scene_file(tmp_path, "scene-0001")
    r = cache.SceneReader(f)
    r.close()
    with open(f, "r+b") as fh:  # zero the last half: chunk data of the big rasters, not the superblock
        size = fh.seek(0, 2)
        fh.seek(size // 2)
        fh.write(b"\0" * (size - size // 2))
    try:
        r = cache.SceneReader(f)
    except CacheError as e:  # the small arrays may already sit in the zeroed part
        assert str(f) in str(e)
        return
    with pytest.raises(CacheError, match=str(f).replace(".", r"\.")):
        for i in range(r.n):
            r.hdmap(i)
            r.raster("instance", i)
            r.depth_bins(i, i + 1)
            r.jpeg(i)


# ------------------------------------------------------------------------------------------ 3: replaced file


def _replace_with_other_version(cfg, cache_dir: Path) -> None:
    """Write a different version of scene-0001 (no cached JPEGs, other map) and rename it over the old one, as a
    concurrent `stp3 preprocess` does."""
    other = cache_dir / "other"
    other.mkdir()
    make_scene(cfg, other, jpeg=False, extra_box=False)
    os.replace(cache.scene_file(other, "scene-0001"), cache.scene_file(cache_dir, "scene-0001"))
    shutil.rmtree(other)


def _items(loader):
    return [{k: v for k, v in b.items() if isinstance(v, torch.Tensor)} for b in loader]


def test_workers_read_the_version_they_indexed(tmp_path, tiny):
    """The scene file is replaced between two epochs; the workers of the second epoch (new processes, forked
    after the replacement) must still read the version whose index the dataset holds: identical batches."""
    make_scene(tiny, tmp_path)
    cache.write_manifest(tmp_path)
    ds = SequenceDataset(tmp_path, tiny, "train", images="cache")
    loader = make_dataloader(ds, tiny, shuffle=False)
    assert loader.num_workers == 2
    first = _items(loader)
    assert len(first) == len(ds) == 4
    _replace_with_other_version(tiny, tmp_path)
    second = _items(loader)  # used to fail in a worker: the old jpeg index against a file without JPEGs
    assert len(second) == len(first)
    for a, b in zip(first, second):
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), k
    # and a dataset made now sees the new version (no cached images any more)
    with pytest.raises(UserError, match="no images"):
        SequenceDataset(tmp_path, tiny, "train", images="cache")


def test_positional_reader_ignores_the_shared_offset(tmp_path, tiny):
    """The reader of an inherited descriptor reads the file by position: another process moving the shared
    offset between its reads (what a sibling worker does) changes nothing."""
    make_scene(tiny, tmp_path)
    f = cache.scene_file(tmp_path, "scene-0001")
    want = cache.SceneReader(f).hdmap(1)
    fd = os.open(f, os.O_RDONLY)
    try:
        h = h5py.File(cache._PositionalReader(os.dup(fd), os.fstat(fd).st_size), "r")
        ds = h["hdmap"]
        for i in range(3):
            os.lseek(fd, 7 + 1000 * i, os.SEEK_SET)  # a sibling's seek on the shared description
            np.testing.assert_array_equal(ds[1], want)
        h.close()
        os.lseek(fd, 0, os.SEEK_SET)
        assert os.read(fd, 8) == b"\x89HDF\r\n\x1a\n"  # the descriptor itself still works
    finally:
        os.close(fd)


def test_reader_without_the_old_handle_refuses_a_replaced_file(tmp_path, tiny):
    """Where the old descriptor cannot be inherited (a spawned worker), a replaced file is refused with one line
    instead of being read against the old index."""
    make_scene(tiny, tmp_path)
    f = cache.scene_file(tmp_path, "scene-0001")
    r = cache.SceneReader(f)
    state = pickle.dumps(r)  # what a spawned worker receives
    r.close()  # the descriptor is gone, as in a process that did not inherit it
    _replace_with_other_version(tiny, tmp_path)
    w = pickle.loads(state)
    with pytest.raises(CacheError, match="changed while") as e:
        w.hdmap(0)
    assert str(f) in str(e.value) and "\n" not in str(e.value)
    # unchanged file: a fresh reader of a pickled state reads it normally
    r2 = cache.SceneReader(f)
    state = pickle.dumps(r2)
    r2.close()
    assert pickle.loads(state).hdmap(0).shape[0] == len(tiny.data.hdmap_layers)


def test_worker_errors_stay_one_line():
    """torch re-raises a worker's exception as exc_type(text with the worker traceback): a UserError keeps only
    its own message, so the CLI still prints one line."""
    from torch._utils import ExceptionWrapper

    try:
        raise CacheError("cache file /x/scene.h5 changed while reading; restart")
    except CacheError:
        wrapped = ExceptionWrapper(where="in DataLoader worker process 0")
    with pytest.raises(CacheError) as e:
        wrapped.reraise()
    assert str(e.value) == "cache file /x/scene.h5 changed while reading; restart"
    assert "Traceback" in e.value.worker_traceback


def test_small_arrays_and_attrs_come_from_one_open(tmp_path, tiny, monkeypatch):
    """The reader opens the file once for its index and attributes (no window for a replacement in between)."""
    make_scene(tiny, tmp_path)
    f = cache.scene_file(tmp_path, "scene-0001")
    calls = []
    real = cache.open_scene
    monkeypatch.setattr(cache, "open_scene", lambda p: calls.append(p) or real(p))
    r = cache.SceneReader(f)
    assert len(calls) == 1
    assert r.attrs["scene_name"] == "scene-0001" and np.asarray(r.hdmap(0)).ndim == 3
