"""Run folders and caches against careless use: one `stp3 train` writer per run folder, `--resume` that names a
changed config instead of dropping it, outputs never inside an input, scene files of another schema refused where
they are read, and damaged cached JPEGs found by `stp3 preprocess --check` (naming scene and sample), redone by a
rerun and named by training. Every damaged file is made here."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import h5py
import pytest
import torch
from test_dataset import make_scene

from stp3.checkpoint import save_checkpoint
from stp3.config import config_to_dict, load_config, save_config
from stp3.data import cache
from stp3.data.dataset import SequenceDataset
from stp3.errors import CacheError, UserError
from stp3.files import LockHeld, hold_lock
from stp3.training import TRAIN_LOCK, resume_changes
from stp3cli.main import main


def run_cli(capsys, *args):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return e.value.code, out.out, [ln for ln in out.err.strip().splitlines() if ln.strip()]


def one_error(code, err, *needles):
    assert code == 2, (code, err)
    assert len(err) == 1 and err[0].startswith("error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def tiny():
    return load_config("tiny")


@pytest.fixture
def scene_cache(tmp_path, tiny):
    """A cache of one synthetic scene file (images cached) and its manifest."""
    d = tmp_path / "cache"
    d.mkdir()
    make_scene(tiny, d)
    cache.write_manifest(d)
    return d


# ---------------------------------------------------------------------------------------------- one writer


def test_second_train_into_a_held_run_folder_is_refused_before_writing(tmp_path, capsys, scene_cache):
    run = tmp_path / "run"
    run.mkdir()
    holder = hold_lock(run / TRAIN_LOCK)  # a live `stp3 train` (this process) writing the folder
    try:
        before = _tree(run)
        code, _, err = run_cli(
            capsys, "train", "--cache", scene_cache, "--config", "tiny", "--stage", "perception", "--out", run
        )
        one_error(code, err, "another stp3 train", f"pid {os.getpid()}", str(run))
        assert _tree(run) == before  # no config.yaml, no metrics.jsonl, no checkpoint
    finally:
        holder.close()


def test_the_run_lock_ends_with_the_run(tmp_path, capsys):
    """A run that stops (here: on a missing cache) leaves the folder free for the next one."""
    run = tmp_path / "run"
    code, _, err = run_cli(
        capsys,
        "train",
        "--cache",
        tmp_path / "no-cache",
        "--config",
        "tiny",
        "--stage",
        "perception",
        "--out",
        run,
    )
    assert code == 2 and "another stp3 train" not in err[0]
    hold_lock(run / TRAIN_LOCK).close()


def test_hold_lock_names_the_holder(tmp_path):
    fh = hold_lock(tmp_path / "x.lock")
    try:
        with pytest.raises(LockHeld) as e:
            hold_lock(tmp_path / "x.lock")
        assert e.value.owner == str(os.getpid())
        with pytest.raises(LockHeld):
            hold_lock(tmp_path / "x.lock", exclusive=False)
    finally:
        fh.close()
    hold_lock(tmp_path / "x.lock", exclusive=False).close()


# ---------------------------------------------------------------------------------------------- resume


def _run_folder(tmp_path: Path, cfg) -> tuple[Path, Path]:
    """A run folder as `stp3 train` leaves it (config.yaml, a checkpoint with that config, a log line)."""
    run = tmp_path / "run"
    ckpt = run / "checkpoints" / "last.pt"
    save_checkpoint(
        ckpt, {"model": {"w": torch.ones(1)}, "config": config_to_dict(cfg), "stage": "perception"}
    )
    save_config(cfg, run / "config.yaml")
    (run / "metrics.jsonl").write_text('{"split": "train", "step": 1, "loss": 1.0}\n')
    return run, ckpt


def test_resume_refuses_a_changed_learning_rate(tmp_path, tiny):
    run, ckpt = _run_folder(tmp_path, tiny)
    with pytest.raises(UserError) as e:
        resume_changes(load_config("tiny", ["optim.lr=0.5"]), torch.load(ckpt), ckpt, run)
    msg = str(e.value)
    assert "'optim.lr'" in msg and "0.5 requested" in msg and str(ckpt) in msg and "\n" not in msg


def test_resume_applies_and_returns_the_changes_it_may_make(tmp_path, tiny):
    run, ckpt = _run_folder(tmp_path, tiny)
    wanted = load_config("tiny", ["optim.max_steps=99", "logging.log_every=3", "data.num_workers=3"])
    got = resume_changes(wanted, torch.load(ckpt), ckpt, run)
    assert {c["key"]: (c["was"], c["now"]) for c in got} == {
        "optim.max_steps": (tiny.optim.max_steps, 99),
        "logging.log_every": (tiny.logging.log_every, 3),
        "data.num_workers": (tiny.data.num_workers, 3),
    }
    assert resume_changes(tiny, torch.load(ckpt), ckpt, run) == []


def test_resume_names_an_edited_config_yaml(tmp_path, tiny):
    run, ckpt = _run_folder(tmp_path, tiny)
    save_config(load_config("tiny", ["optim.lr=0.5"]), run / "config.yaml")  # edited by hand
    with pytest.raises(UserError) as e:
        resume_changes(tiny, torch.load(ckpt), ckpt, run)
    msg = str(e.value)
    assert (
        str(run / "config.yaml") in msg
        and "was changed after the run wrote it" in msg
        and "'optim.lr'" in msg
    )
    # a config.yaml that a resume with an allowed change wrote (the checkpoint not yet saved again) is no edit
    longer = load_config("tiny", ["optim.max_steps=99"])
    save_config(longer, run / "config.yaml")
    assert [c["key"] for c in resume_changes(longer, torch.load(ckpt), ckpt, run)] == ["optim.max_steps"]


def test_train_resume_with_a_changed_key_exits_with_one_line_and_writes_nothing(
    tmp_path, capsys, tiny, scene_cache
):
    run, ckpt = _run_folder(tmp_path, tiny)
    before = _tree(run)
    args = ["train", "--cache", scene_cache, "--config", "tiny", "--stage", "perception", "--out", run]
    code, _, err = run_cli(capsys, *args, "--resume", "--set", "optim.lr=0.5")
    one_error(code, err, "--resume", "'optim.lr'", "0.5 requested")
    after = _tree(run)
    after.pop(TRAIN_LOCK)  # the lock file the refused run held while it checked (it names its pid)
    assert after == before


@pytest.mark.slow  # trains 2 + 1 steps of the tiny network on the synthetic cache
def test_an_allowed_resume_change_is_applied_and_recorded(synth_cache, tmp_path):
    from stp3.checkpoint import load_checkpoint
    from stp3.training import train

    cfg = load_config("tiny", ["optim.max_steps=2", "data.num_workers=0"])
    run = tmp_path / "run"
    train(synth_cache.cache_dir, cfg, "ego-mlp", run, progress=False, device="cpu")
    longer = load_config("tiny", ["optim.max_steps=3", "data.num_workers=0"])
    result = train(synth_cache.cache_dir, longer, "ego-mlp", run, resume=True, progress=False, device="cpu")
    assert result.step == 3
    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    assert ck["resume_changes"] == [{"key": "optim.max_steps", "was": 2, "now": 3, "step": 2}]
    assert load_config(str(run / "config.yaml")).optim.max_steps == 3


# ---------------------------------------------------------------------------------------------- outputs


@pytest.mark.parametrize("where", ["equal", "inside"])
@pytest.mark.parametrize("command", ["train", "eval", "predict"])
def test_out_in_the_cache_is_refused(tmp_path, capsys, scene_cache, where, command):
    out = scene_cache if where == "equal" else scene_cache / "sub"
    before = _tree(scene_cache)
    ck = tmp_path / "none.pt"
    args = {
        "train": ["train", "--cache", scene_cache, "--config", "tiny", "--stage", "perception"],
        "eval": ["eval", "--checkpoint", ck, "--cache", scene_cache],
        "predict": ["predict", "--checkpoint", ck, "--cache", scene_cache, "--scene", "scene-0001"],
    }[command]
    code, _, err = run_cli(capsys, *args, "--out", out)
    one_error(code, err, f"--out {out}", "cache", "only reads")
    assert _tree(scene_cache) == before and not (scene_cache / "sub").exists()


@pytest.mark.parametrize("command", ["train", "eval", "predict"])
def test_out_in_the_dataroot_is_refused(tmp_path, capsys, scene_cache, command):
    dataroot = tmp_path / "nuscenes"
    dataroot.mkdir()
    out = dataroot / "results"
    ck = tmp_path / "none.pt"
    args = {
        "train": ["train", "--cache", scene_cache, "--config", "tiny", "--stage", "perception"],
        "eval": ["eval", "--checkpoint", ck, "--cache", scene_cache],
        "predict": ["predict", "--checkpoint", ck, "--cache", scene_cache, "--scene", "scene-0001"],
    }[command]
    code, _, err = run_cli(capsys, *args, "--dataroot", dataroot, "--out", out)
    one_error(code, err, f"--out {out}", "dataroot", "only reads")
    assert not out.exists()


def test_train_out_in_the_dataroot_the_cache_names_is_refused(tmp_path, capsys, tiny):
    dataroot = tmp_path / "nuscenes"
    dataroot.mkdir()
    d = tmp_path / "cache"
    d.mkdir()
    make_scene(tiny, d)
    cache.write_manifest(d, extra={"dataroot": str(dataroot)})
    out = dataroot / "run"
    code, _, err = run_cli(
        capsys, "train", "--cache", d, "--config", "tiny", "--stage", "perception", "--out", out
    )
    one_error(code, err, f"--out {out}", "dataroot of the cache")
    assert not out.exists()


def test_preprocess_out_in_the_dataroot_is_refused(tmp_path, capsys):
    dataroot = tmp_path / "nuscenes"
    dataroot.mkdir()
    code, _, err = run_cli(
        capsys, "preprocess", "--dataroot", dataroot, "--version", "v1.0-mini", "--out", dataroot / "cache"
    )
    one_error(code, err, f"--out {dataroot / 'cache'}", "dataroot", "only reads")
    assert list(dataroot.iterdir()) == []


def test_drive_out_in_the_world_dataroot_is_refused(tmp_path, capsys):
    world = tmp_path / "world"
    world.mkdir()
    code, _, err = run_cli(capsys, "drive", "--world", world, "--agent", "expert", "--out", world / "drive")
    one_error(code, err, "world dataroot", "only reads")
    assert not (world / "drive").exists()


# ---------------------------------------------------------------------------------------------- schema version


@pytest.mark.parametrize("version", [1, 99])
def test_a_scene_file_of_another_schema_is_refused_where_it_is_read(scene_cache, tiny, version):
    f = cache.scene_file(scene_cache, "scene-0001")
    with h5py.File(f, "r+") as h:
        h.attrs["schema_version"] = version
    for call in (lambda: SequenceDataset(scene_cache, tiny, "train"), lambda: cache.SceneReader(f)):
        with pytest.raises(CacheError) as e:
            call()
        msg = str(e.value)
        assert str(f) in msg and f"schema_version {version}" in msg and "stp3 preprocess" in msg


# ---------------------------------------------------------------------------------------------- cached JPEGs


def _zero_jpeg(f: Path, sample: int, camera: int, at: int = 0, n: int = 64) -> None:
    """Overwrite n bytes of one cached JPEG with zeros, from byte ``at`` of it."""
    with h5py.File(f, "r+") as h:
        start, count = (int(x) for x in h["camera/jpeg_index"][sample, camera])
        data = h["camera/jpeg_data"]
        data[start + at : start + at + n] = 0


def test_check_names_scene_and_sample_of_a_zeroed_jpeg(scene_cache, tiny, capsys):
    f = cache.scene_file(scene_cache, "scene-0001")
    assert cache.check_scene(f).ok
    _zero_jpeg(f, 2, 1)
    res = cache.check_scene(f)
    cam = tiny.image.cameras[1]
    assert not res.ok and res.problems == [f"sample 2 (token tok2) {cam}: cached JPEG no JPEG start marker"]
    assert not cache.is_complete(f, verify=True) and cache.is_complete(f)
    code, out, err = run_cli(capsys, "preprocess", "--check", scene_cache)
    line = next(ln for ln in out.splitlines() if ln.startswith("FAIL"))
    assert code == 2 and f.name in line and "sample 2 (token tok2)" in line and cam in line


def test_check_finds_zeroed_bytes_that_still_decode(scene_cache, tiny):
    """Zeros inside the compressed data: OpenCV still decodes a picture of the right size; the CRC-32 stored when
    the file was written does not match."""
    import cv2

    f = cache.scene_file(scene_cache, "scene-0001")
    with h5py.File(f, "r") as h:
        start, count = (int(x) for x in h["camera/jpeg_index"][3, 0])
    _zero_jpeg(f, 3, 0, at=count // 2, n=16)
    buf = cache.SceneReader(f).jpeg(3)[0]
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == tuple(tiny.image.final_dim)  # the damage decodes
    res = cache.check_scene(f)
    assert res.problems == [
        f"sample 3 (token tok3) {tiny.image.cameras[0]}: cached JPEG bytes differ from those "
        "written (CRC-32 mismatch)"
    ]


def test_training_names_the_file_of_an_undecodable_jpeg(scene_cache, tiny):
    f = cache.scene_file(scene_cache, "scene-0001")
    with h5py.File(f, "r") as h:
        n, cams = h["camera/jpeg_index"].shape[:2]
    for sample in range(n):
        for camera in range(cams):
            _zero_jpeg(f, sample, camera)
    ds = SequenceDataset(scene_cache, tiny, "train")
    with pytest.raises(CacheError) as e:
        ds[0]
    msg = str(e.value)
    assert str(f) in msg and "sample " in msg and "(token tok" in msg and "cannot be decoded" in msg


@pytest.mark.slow  # preprocesses one scene of the synthetic world again
def test_preprocess_rerun_redoes_a_file_the_check_condemns(synth_cache, tmp_path):
    from data_tools.preprocess import PreprocessOptions, run_preprocess

    d = tmp_path / "cache"
    shutil.copytree(synth_cache.cache_dir, d)
    f = sorted(d.glob("*.h5"))[0]
    good = cache.hash_scene(f)
    _zero_jpeg(f, 0, 0, at=0, n=200)
    assert not cache.check_scene(f).ok
    summary = run_preprocess(
        synth_cache.cfg,
        PreprocessOptions(
            dataroot=str(synth_cache.synth.dataroot),
            version=synth_cache.synth.version,
            out=str(d),
            splits=("train", "val"),
            cache_images=True,
            progress=False,
        ),
    )
    assert summary.scenes_done == 1 and summary.scenes_skipped_complete == summary.scenes_total - 1
    assert cache.check_scene(f).ok and cache.hash_scene(f) == good
