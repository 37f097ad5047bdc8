"""Dataset and preprocess safety: a truncated JPEG is found by check-dataset
--verify-images and skipped by preprocess; two preprocess runs on one folder do not destroy each other's work;
check-dataset names the right file per modality."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from data_tools import preprocess as pp
from data_tools.check import check_dataset
from stp3.config import load_config
from stp3.data import cache
from stp3.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "stp3cli", *args],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=timeout,
        cwd=ROOT,
    )


def error_line(proc) -> str:
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


@pytest.fixture
def world_copy(synth_world, tmp_path):
    dst = tmp_path / "world"
    shutil.copytree(synth_world.dataroot, dst)
    return dst


def _val_camera_file(synth_world, root: Path, k: int, cam: str = "CAM_FRONT") -> tuple[str, str]:
    sc = next(s for s in synth_world.summary.scenes if s.split == "val")
    st = sc.samples[k]
    sd = json.loads((root / synth_world.version / "sample_data.json").read_text())
    return next(d["filename"] for d in sd if d["token"] == st.camera_tokens[cam]), st.token


# ------------------------------------------------------------------------------------------ 2: truncated JPEG


def test_jpeg_problem_on_hand_made_bytes(tmp_path):
    import cv2
    import numpy as np

    from data_tools.check import jpeg_problem

    img = np.zeros((90, 160, 3), np.uint8)
    img[:, :, 1] = np.arange(160, dtype=np.uint8)[None]
    ok, buf = cv2.imencode(".jpg", img)
    data = buf.tobytes()
    full, cut, empty, png = (tmp_path / n for n in ("full.jpg", "cut.jpg", "empty.jpg", "x.jpg"))
    full.write_bytes(data)
    cut.write_bytes(data[: len(data) // 3])
    empty.write_bytes(b"")
    png.write_bytes(cv2.imencode(".png", img)[1].tobytes())  # not a JPEG by content: left to the decoder
    assert jpeg_problem(full) is None and jpeg_problem(png) is None
    assert "truncated" in jpeg_problem(cut) and "empty" in jpeg_problem(empty)
    # the reason for the check: OpenCV decodes the cut file without a word
    assert cv2.imdecode(np.frombuffer(cut.read_bytes(), np.uint8), cv2.IMREAD_COLOR) is not None


def test_truncated_jpeg_found_and_skipped(synth_world, world_copy, tmp_path):
    fname, token = _val_camera_file(synth_world, world_copy, 3)
    img = world_copy / fname
    data = img.read_bytes()
    img.write_bytes(data[: len(data) // 3])  # the first third: OpenCV decodes it with grey rows
    rep = check_dataset(world_copy, synth_world.version, verify_images=True)
    assert rep.images["broken"] == 1
    assert any(fname in p and "broken" in p for p in rep.problems), rep.problems
    line = error_line(
        cli(
            "check-dataset",
            "--dataroot",
            str(world_copy),
            "--version",
            synth_world.version,
            "--verify-images",
        )
    )
    assert "1 camera images broken" in line and fname in line
    out = tmp_path / "cache"
    s = pp.run_preprocess(
        load_config("tiny"),
        pp.PreprocessOptions(
            dataroot=str(world_copy),
            version=synth_world.version,
            out=str(out),
            splits=("val",),
            progress=False,
        ),
    )
    assert s.samples_skipped == 1
    skipped = cache.read_manifest(out)["skipped"]
    assert [x["sample_token"] for x in skipped] == [token]
    assert Path(fname).name in skipped[0]["reason"] and "truncated" in skipped[0]["reason"]


# ------------------------------------------------------------------------------------------ 12: which file


def test_missing_jpeg_and_lidar_each_named(synth_world, world_copy):
    fname, _ = _val_camera_file(synth_world, world_copy, 2, "CAM_BACK")
    (world_copy / fname).unlink()
    lidar = sorted((world_copy / "samples" / "LIDAR_TOP").glob("*.bin"))[5]
    lidar.unlink()
    rep = check_dataset(world_copy, synth_world.version)
    assert rep.images["missing"] == 1 and rep.lidar["missing"] == 1
    cam = [p for p in rep.problems if "camera images missing" in p]
    lid = [p for p in rep.problems if "LiDAR files missing" in p]
    assert cam == [f"1 camera images missing (first: {fname})"]
    assert lid == [f"1 LiDAR files missing (first: samples/LIDAR_TOP/{lidar.name})"]


# ------------------------------------------------------------------------------------------ 8: two runs


def _holder(out: Path, shard: str):
    """A second real process holding the preprocess lock of ``out`` until its stdin closes."""
    code = (
        "import sys; from pathlib import Path; from data_tools.preprocess import preprocess_lock, parse_shard\n"
        f"with preprocess_lock(Path({str(out)!r}), parse_shard({shard!r})):\n"
        "    print('locked', flush=True); sys.stdin.read()\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
        cwd=ROOT,
    )
    assert p.stdout.readline().strip() == "locked"
    return p


def test_second_run_on_a_folder_is_refused(synth_world, tmp_path):
    out = tmp_path / "cache"
    out.mkdir()
    holder = _holder(out, "0/1")
    try:
        args = [
            "preprocess",
            "--dataroot",
            str(synth_world.dataroot),
            "--version",
            synth_world.version,
            "--out",
            str(out),
            "--config",
            "tiny",
            "--splits",
            "val",
            "--no-progress",
        ]
        line = error_line(cli(*args))
        assert f"pid {holder.pid}" in line and str(out) in line
        assert not list(out.glob("*.h5*"))  # refused before writing anything
        # an unsharded run excludes shards too
        with pytest.raises(UserError, match=f"pid {holder.pid}"):
            with pp.preprocess_lock(out, (1, 2)):
                pass
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    # flock conflicts between two opens even in one process: shards of one folder run side by side; a shard
    # twice, or a whole run next to a shard, is refused
    with pp.preprocess_lock(out, (0, 2)):
        with pp.preprocess_lock(out, (1, 2)):
            pass
        for other in ((0, 1), (0, 2)):
            with pytest.raises(UserError, match=f"pid {os.getpid()}"):
                with pp.preprocess_lock(out, other):
                    pass
    with pp.preprocess_lock(out, (0, 1)):  # the locks went with their holders
        pass


def test_stale_temp_cleanup_spares_live_writers(tmp_path):
    """Only temp files whose writer (pid on this host) is dead are removed: the live temp of a concurrent run
    survives (it used to be deleted, and that run then died with FileNotFoundError)."""
    alive = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    try:
        final = tmp_path / "scene-0001.h5"
        live_tmp = cache.temp_path(final, alive.pid)
        dead_tmp = cache.temp_path(final, dead.pid)
        legacy_dead = tmp_path / f"scene-0001.h5.tmp-{dead.pid}"  # the name older versions wrote
        remote = tmp_path / f"scene-0001.h5.tmp-some.other.host-{dead.pid}"  # pid means nothing here
        other_scene = cache.temp_path(tmp_path / "scene-0002.h5", dead.pid)
        for p in (live_tmp, dead_tmp, legacy_dead, remote, other_scene):
            p.write_bytes(b"partial")
        removed = pp.remove_stale_temps(final)
        assert sorted(removed) == sorted([dead_tmp, legacy_dead])
        assert live_tmp.exists() and remote.exists() and other_scene.exists()
        assert not dead_tmp.exists() and not legacy_dead.exists()
    finally:
        alive.stdin.close()
        alive.wait(timeout=30)
    assert pp.remove_stale_temps(final) == [live_tmp]  # its writer is gone now
