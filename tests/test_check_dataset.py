"""`stp3 check-dataset` and `stp3 synth` on the command line: reports, bad arguments, broken datasets."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from data_tools.check import check_dataset
from stp3.errors import UserError


def _stp3(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "stp3cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def _one_error_line(proc):
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, proc.stderr
    return errors[0]


def test_report_on_complete_world(synth_world):
    rep = check_dataset(synth_world.dataroot, synth_world.version)
    assert rep.ok, rep.problems
    assert rep.tables["scene"] == 4 and rep.tables["sample"] == 64
    assert rep.images == {"present": 64 * 6, "missing": 0, "broken": 0}
    assert rep.lidar["keyframes"] == 64 and rep.lidar["missing"] == 0
    assert set(rep.maps.values()) == {"ok"} and rep.can_bus["complete"] == 4


def test_missing_files_are_counted(synth_world, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(synth_world.dataroot, root)
    jpgs = sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))
    for p in jpgs[:3]:
        p.unlink()
    (sorted((root / "samples" / "LIDAR_TOP").glob("*.bin"))[0]).write_bytes(b"\0" * 7)  # truncated
    name = json.loads((root / "v1.0-mini" / "scene.json").read_text())[0]["name"]
    (root / "can_bus" / f"{name}_pose.json").unlink()
    (root / "maps" / "expansion" / "boston-seaport.json").unlink()
    rep = check_dataset(root, "v1.0-mini")
    assert rep.images["missing"] == 3 and rep.lidar["broken"] == 1
    assert rep.can_bus["incomplete"] == 1 and rep.maps["boston-seaport"] == "missing"
    assert len(rep.problems) == 4
    proc = _stp3("check-dataset", "--dataroot", str(root), "--version", "v1.0-mini")
    line = _one_error_line(proc)
    assert "incomplete" in line and "3 camera images missing" in line
    assert "images     381 present, 3 missing" in proc.stdout


def test_absent_or_wrong_version(synth_world, tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        check_dataset(tmp_path / "nothing", "v1.0-mini")
    with pytest.raises(UserError, match="v1.0-trainval not found.*v1.0-mini"):
        check_dataset(synth_world.dataroot, "v1.0-trainval")
    root = tmp_path / "notable"
    shutil.copytree(synth_world.dataroot / "v1.0-mini", root / "v1.0-mini")
    (root / "v1.0-mini" / "sample.json").unlink()
    with pytest.raises(UserError, match="lacks table.*sample"):
        check_dataset(root, "v1.0-mini")
    assert "does not exist" in _one_error_line(
        _stp3("check-dataset", "--dataroot", str(tmp_path / "x"), "--version", "v1.0-mini")
    )


def test_check_dataset_cli_ok(synth_world):
    proc = _stp3("check-dataset", "--dataroot", str(synth_world.dataroot), "--version", "v1.0-mini")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().endswith("OK") and "384 present, 0 missing" in proc.stdout


def test_subcommand_help():
    for cmd in ("synth", "check-dataset"):
        proc = _stp3(cmd, "--help")
        assert proc.returncode == 0 and "--version" in proc.stdout


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--scenes", "-1"], "at least 1"),
        (["--version", "v9.9"], "unknown version"),
        (["--scenes", "11"], "at most 10 scenes"),
        (["--image-size", "big"], "WIDTHxHEIGHT"),
        (["--lidar-sweeps", "-2"], "lidar sweeps"),
        (["--scenario", "loop"], "unknown scenario"),
    ],
)
def test_synth_bad_arguments(tmp_path, args, needle):
    line = _one_error_line(
        _stp3("synth", "--out", str(tmp_path / "w"), "--image-size", "160x90", *args)
        if "--image-size" not in args
        else _stp3("synth", "--out", str(tmp_path / "w"), *args)
    )
    assert needle in line
    assert not (tmp_path / "w").exists()


def test_synth_unwritable_output(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    line = _one_error_line(_stp3("synth", "--out", str(blocker / "world"), "--scenes", "1"))
    assert "output folder" in line
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    assert "not empty" in _one_error_line(_stp3("synth", "--out", str(tmp_path / "full")))


def test_synth_cli_writes_a_checkable_world(tmp_path):
    out = tmp_path / "tv"
    proc = _stp3(
        "synth",
        "--out",
        str(out),
        "--version",
        "v1.0-trainval",
        "--scenes",
        "2",
        "--samples-per-scene",
        "2",
        "--image-size",
        "160x90",
        "--lidar-sweeps",
        "1",
        "--seed",
        "5",
    )
    assert proc.returncode == 0, proc.stderr
    assert "wrote 2 scenes (1 val), 4 samples" in proc.stdout
    rep = check_dataset(out, "v1.0-trainval")
    assert rep.ok and rep.lidar["sweeps"] == 4
