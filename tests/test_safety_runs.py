"""Run-folder safety: `stp3 demo` never deletes what it did not write, a full disk while saving a checkpoint names
the disk and leaves last.pt intact, a torn last line of metrics.jsonl is dropped with a warning, a training run
stopped by a changed cache saves first, `predict` validates the scene name before it creates anything, checkpoint
refusals say what the file is and why."""

from __future__ import annotations

import json

import pytest

from stp3cli.main import main


def run_cli(capsys, *args):
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code, capsys.readouterr().err


def one_error(code, err, *needles):
    assert code != 0, err
    assert "Traceback" not in err, err
    errors = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, err
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


# ------------------------------------------------------------------------------------------ 1: demo --out


class _Reached(Exception):
    """The demo got past its folder checks (the patched pipeline's first step)."""


@pytest.fixture
def no_pipeline(monkeypatch):
    """Stop `stp3 demo` at its first real step, so that only its folder checks run."""
    import data_tools.preprocess
    import data_tools.synthetic

    def reached(*a, **k):
        raise _Reached

    monkeypatch.setattr(data_tools.synthetic, "generate_world", reached)
    monkeypatch.setattr(data_tools.preprocess, "run_preprocess", reached)


def proceeds(capsys, *args) -> bool:
    """True when `stp3 <args>` got past the folder checks to the patched pipeline (the CLI turns the sentinel
    exception into an error line naming it)."""
    code, err = run_cli(capsys, *args)
    return code != 0 and "_Reached" in err


def _tree(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_demo_refuses_a_non_empty_folder_it_did_not_make(tmp_path, capsys, no_pipeline):
    out = tmp_path / "mine"
    (out / "runs" / "my-run").mkdir(parents=True)
    (out / "runs" / "my-run" / "last.pt").write_bytes(b"precious")
    (out / "notes.txt").write_text("keep me")
    before = _tree(out)
    code, err = run_cli(capsys, "demo", "--out", out)
    one_error(code, err, str(out), "--overwrite")
    assert _tree(out) == before
    # --overwrite does not make the user's runs/ demo's own: refused, nothing touched
    code, err = run_cli(capsys, "demo", "--out", out, "--overwrite")
    one_error(code, err, str(out / "runs"), "not written by stp3 demo")
    assert _tree(out) == before and (out / "notes.txt").read_text() == "keep me"


def test_demo_overwrite_in_a_foreign_folder_keeps_user_files(tmp_path, capsys, no_pipeline):
    """--overwrite in a non-empty folder whose entries do not collide with demo's: it proceeds, touching nothing
    of the user's, and marks what it is about to write as its own."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert proceeds(capsys, "demo", "--out", out, "--overwrite")
    assert (out / "notes.txt").read_text() == "keep me"
    marker = json.loads((out / ".stp3-demo.json").read_text())
    assert "notes.txt" not in marker["wrote"] and "runs" in marker["wrote"]


def test_demo_without_a_val_scene_is_refused_before_writing(tmp_path, capsys, no_pipeline):
    """One scene has no val scene to evaluate and draw: one line, and --out is not created."""
    out = tmp_path / "new"
    code, err = run_cli(capsys, "demo", "--out", out, "--scenes", 1)
    one_error(code, err, "--scenes 1", "no val scene")
    assert not out.exists()
    from stp3cli.demo import demo_val_scene

    assert demo_val_scene(24) == "scene-0003"  # v1.0-trainval's first val name (the devkit's val list)


def test_demo_in_an_empty_or_new_folder_proceeds(tmp_path, capsys, no_pipeline):
    for out in (tmp_path / "new", tmp_path / "empty"):
        if out.name == "empty":
            out.mkdir()
        assert proceeds(capsys, "demo", "--out", out)
        assert (out / ".stp3-demo.json").is_file()


def _own_folder(out, extra_runs=()):
    """A folder as an earlier demo run left it (the marker lists what it wrote)."""
    from stp3cli.demo import MARKER

    wrote = ["world", "cache", "runs", "eval", "predict"] + [
        f"runs/{s}" for s in ("perception", "prediction", "planning", "ego-mlp")
    ]
    for rel in ("runs/perception/checkpoints", "runs/planning", "eval", "cache", "world/v1.0-mini"):
        (out / rel).mkdir(parents=True, exist_ok=True)
    (out / "runs/perception/checkpoints/last.pt").write_bytes(b"demo's")
    (out / "cache" / ".preprocess.lock").write_text("")
    for r in extra_runs:
        (out / "runs" / r).mkdir(parents=True)
        (out / "runs" / r / "last.pt").write_bytes(b"user's")
    (out / MARKER).write_text(json.dumps({"tool": "stp3 demo", "wrote": wrote}))


def test_demo_rerun_replaces_only_its_own_runs(tmp_path, capsys, no_pipeline):
    out = tmp_path / "d"
    _own_folder(out, extra_runs=["my-run"])
    # another run in runs/ that the demo did not write: refused without --overwrite
    code, err = run_cli(capsys, "demo", "--out", out)
    one_error(code, err, "my-run", "--overwrite")
    assert (out / "runs/perception/checkpoints/last.pt").is_file()
    # with --overwrite: the demo's own stage runs go, the user's run stays
    assert proceeds(capsys, "demo", "--out", out, "--overwrite")
    assert (out / "runs" / "my-run" / "last.pt").read_bytes() == b"user's"
    assert not (out / "runs" / "perception").exists() and not (out / "runs" / "planning").exists()


def test_demo_rerun_in_its_own_folder_needs_no_flag(tmp_path, capsys, no_pipeline):
    out = tmp_path / "d"
    _own_folder(out)
    assert proceeds(capsys, "demo", "--out", out)
    assert not (out / "runs" / "perception").exists()  # its own previous run, replaced


def test_demo_never_overwrites_a_cache_of_another_config(tmp_path, capsys, no_pipeline, tiny_scene_file):
    """DIR/cache holding scene files of another config hash: refused (naming the cache) without --overwrite,
    even in the demo's own folder."""
    import shutil

    out = tmp_path / "d"
    _own_folder(out)
    shutil.copy(tiny_scene_file, out / "cache" / tiny_scene_file.name)
    before = (out / "cache" / tiny_scene_file.name).read_bytes()
    code, err = run_cli(capsys, "demo", "--out", out)
    one_error(code, err, str(out / "cache"), "another config", "--overwrite")
    assert (out / "cache" / tiny_scene_file.name).read_bytes() == before
    assert (out / "runs/perception/checkpoints/last.pt").is_file()  # refused before anything was removed


@pytest.fixture
def tiny_scene_file(tmp_path_factory):
    """One scene file written with a config hash that is not the demo's."""
    from test_dataset import make_scene

    from stp3.config import load_config
    from stp3.data import cache

    d = tmp_path_factory.mktemp("scene")
    make_scene(load_config("tiny"), d)
    f = cache.scene_file(d, "scene-0001")
    assert cache.read_attrs(f)["config_hash"]
    return f


# ------------------------------------------------------------------------------------------ 4: full disk

_FULL_DISK = r"""
import resource, shutil, signal, sys
from collections import namedtuple
from pathlib import Path

import torch

from stp3 import checkpoint
from stp3.errors import UserError

path = Path(sys.argv[1])
checkpoint.save_checkpoint(path, {"model": {"w": torch.ones(10)}, "config": {}, "step": 1})
if sys.argv[2] == "full":  # the disk reports no free space: the limit below plays the full disk
    Usage = namedtuple("Usage", "total used free")
    checkpoint.shutil.disk_usage = lambda p: Usage(10**9, 10**9, 0)
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing the process
resource.setrlimit(resource.RLIMIT_FSIZE, (65536, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    checkpoint.save_checkpoint(path, {"model": {"w": torch.zeros(200_000)}, "config": {}, "step": 2})
except UserError as e:
    print("USERERROR", e)
"""


@pytest.mark.parametrize("disk", ["full", "limit"])
def test_checkpoint_write_failure_names_the_disk_and_keeps_last(tmp_path, disk):
    """torch.save failing mid-file (torch's "[enforce fail at inline_container.cc] unexpected pos"): one line
    naming the checkpoint, the temporary removed, the previous last.pt intact."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import torch

    path = tmp_path / "checkpoints" / "last.pt"
    env = os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    r = subprocess.run(
        [sys.executable, "-c", _FULL_DISK, str(path), disk],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("USERERROR")]
    assert len(lines) == 1, r.stdout + r.stderr
    msg = lines[0]
    assert str(path) in msg and "inline_container" not in msg, msg
    if disk == "full":
        assert "no space left on" in msg and "0.0 MB free" in msg, msg
    else:
        assert "write failed" in msg and "free" in msg, msg
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]  # no temporary left
    assert torch.load(path, weights_only=True)["step"] == 1


def test_checkpoint_enospc_is_one_line(tmp_path, monkeypatch):
    import errno

    import torch

    from stp3 import checkpoint
    from stp3.errors import UserError

    def full(obj, f):
        with open(f, "wb") as fh:
            fh.write(b"part")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.torch, "save", full)
    path = tmp_path / "last.pt"
    with pytest.raises(UserError) as e:
        checkpoint.save_checkpoint(path, {"model": {"w": torch.zeros(3)}, "config": {}})
    assert "no space left on" in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------ 5: torn metrics.jsonl


def test_torn_last_line_is_dropped_with_a_warning(tmp_path, caplog):
    from stp3.training import read_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text(
        '{"split": "train", "step": 1, "loss": 2.5}\n{"split": "train", "step": 2, "loss": 2.25}\n'
        '{"split": "train", "st'
    )  # a full disk cut the append mid-line
    with caplog.at_level("WARNING"):
        rows = read_metrics(path)
    assert [r["step"] for r in rows] == [1, 2] and rows[1]["loss"] == 2.25
    assert any(str(path) in r.getMessage() and "torn" in r.getMessage() for r in caplog.records), caplog.text


def test_torn_line_in_the_middle_is_an_error_naming_file_and_line(tmp_path):
    from stp3.errors import UserError
    from stp3.training import read_metrics

    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1}\n{"step": 2, "lo\n{"step": 3}\n')
    with pytest.raises(UserError) as e:
        read_metrics(path)
    msg = str(e.value)
    assert str(path) in msg and "line 2" in msg and "\n" not in msg, msg
    # a complete (newline-ended) last line that is not JSON is not a torn append either
    path.write_text('{"step": 1}\nnot json\n')
    with pytest.raises(UserError, match="line 2"):
        read_metrics(path)


OVR = ["optim.batch_size=1", "logging.log_every=1", "logging.ckpt_every=0", "logging.val_every=0"]


@pytest.mark.slow
def test_resume_after_a_torn_metrics_line(synth_cache, tmp_path, caplog):
    """train 2 steps, the last append torn, then --resume to 3: the run continues, the log is whole again."""
    from stp3.config import load_config
    from stp3.training import read_metrics, train

    cfg = load_config("tiny", OVR)
    out = tmp_path / "run"
    train(synth_cache.cache_dir, cfg, "perception", out, max_steps=2, progress=False)
    log = out / "metrics.jsonl"
    log.write_text(log.read_text() + '{"split": "train", "step": 3, "lo')
    with caplog.at_level("WARNING"):
        res = train(synth_cache.cache_dir, cfg, "perception", out, resume=True, max_steps=3, progress=False)
    assert res.step == 3
    assert any("torn" in r.getMessage() and str(log) in r.getMessage() for r in caplog.records)
    assert log.read_text().endswith("\n")
    assert [r["step"] for r in read_metrics(log) if r["split"] == "train"] == [1, 2, 3]


def test_resume_log_truncation_drops_a_torn_line(tmp_path, caplog):
    """What --resume does to the log (Trainer._truncate_log), without training: rows after the checkpoint's
    step and a torn last line go, the rest stays, the file ends with a newline."""
    from types import SimpleNamespace

    from stp3.distributed import DistInfo
    from stp3.training import Trainer, read_metrics

    log = tmp_path / "metrics.jsonl"
    log.write_text(
        '{"split": "train", "step": 1}\n{"split": "train", "step": 2}\n{"split": "train", "step": 3}\n'
        '{"split": "train", "step": 4, "lo'
    )
    with caplog.at_level("WARNING"):
        Trainer._truncate_log(SimpleNamespace(out_dir=tmp_path, info=DistInfo(), step=2))
    assert log.read_text() == '{"split": "train", "step": 1}\n{"split": "train", "step": 2}\n'
    assert any("torn" in r.getMessage() for r in caplog.records)
    assert [r["step"] for r in read_metrics(log)] == [1, 2]


# ------------------------------------------------------------------------------------------ 3: cache changed


def _toy_trainer(tmp_path, workers, fail_after):
    """A Trainer over a dataset whose reads fail with a CacheError after ``fail_after`` samples (the reader's
    "cache file ... changed while reading" error), with a one-parameter model."""
    import torch
    from torch.utils.data import default_collate

    from stp3.config import load_config
    from stp3.errors import CacheError
    from stp3.training import Trainer

    class Reads(torch.utils.data.Dataset):
        def __init__(self):
            self.n = 0

        def __len__(self):
            return 8

        def __getitem__(self, i):
            self.n += 1  # per process: a worker counts its own reads
            if self.n > fail_after:
                raise CacheError(
                    "cache file C/scene-0001.h5 changed while reading (replaced, e.g. by another stp3 "
                    "preprocess, after this run read its index); rerun once preprocessing has finished"
                )
            return {"x": torch.tensor([float(i), 1.0])}

    class Model(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(2, 1)

        def forward(self, batch):
            return {"y": self.lin(batch["x"])}

    class Loss(torch.nn.Module):
        def forward(self, out, batch):
            return {"total": (out["y"] ** 2).mean()}

    cfg = load_config(
        "tiny",
        [
            "optim.batch_size=1",
            "logging.log_every=1",
            "logging.ckpt_every=0",
            "logging.val_every=0",
            f"data.num_workers={workers}",
            "data.persistent_workers=false",
        ],
    )
    torch.manual_seed(0)
    return Trainer(
        cfg,
        "perception",
        tmp_path / "run",
        Model(),
        Loss(),
        Reads(),
        None,
        default_collate,
        max_steps=6,
        progress=False,
    )


@pytest.mark.parametrize("workers", [0, 1])
def test_training_stopped_by_a_changed_cache_saves_first(tmp_path, workers):
    import torch

    from stp3.checkpoint import load_checkpoint
    from stp3.errors import CacheError

    trainer = _toy_trainer(tmp_path, workers, fail_after=3)
    with pytest.raises(CacheError) as e:
        trainer.fit()
    msg = str(e.value)
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    assert "changed while reading" in msg and str(ckpt) in msg and "--resume" in msg and "\n" not in msg, msg
    saved = load_checkpoint(ckpt)
    assert saved["step"] == 3 and not saved["finished"]
    assert torch.equal(saved["model"]["lin.weight"], trainer.module.model.lin.weight.detach())


# ------------------------------------------------------------------------------------------ 11: predict --scene


@pytest.fixture
def one_scene_cache(tmp_path_factory):
    from test_dataset import make_scene

    from stp3.config import load_config
    from stp3.data import cache

    d = tmp_path_factory.mktemp("cache1")
    make_scene(load_config("tiny"), d)
    cache.write_manifest(d)
    return d


@pytest.mark.parametrize("scene", ["../../../escaped", "scene-9999", "/abs/x", "a/../../b"])
def test_predict_checks_the_scene_before_creating_anything(
    tmp_path, capsys, monkeypatch, one_scene_cache, scene
):
    cwd = tmp_path / "a" / "b" / "c"
    cwd.mkdir(parents=True)
    monkeypatch.chdir(cwd)
    ck = tmp_path / "missing.pt"  # never reached: the scene is checked first
    before = _tree(tmp_path)
    code, err = run_cli(capsys, "predict", "--checkpoint", ck, "--cache", one_scene_cache, "--scene", scene)
    one_error(code, err, scene)
    assert (
        _tree(tmp_path) == before
    )  # (the default --out predict_<scene> of "../../../escaped" lands in tmp_path)


# ------------------------------------------------------------------------------------------ 13: checkpoint refusals


class _RunsCode:
    """Unpickling this calls os.system: what a hostile checkpoint does."""

    def __reduce__(self):
        import os

        return (os.system, ("echo PWNED > /dev/null",))


def _refusal(path) -> str:
    from stp3.checkpoint import load_checkpoint
    from stp3.errors import UserError

    with pytest.raises(UserError) as e:
        load_checkpoint(path)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg, msg
    return msg


def test_code_executing_checkpoint_refusal_keeps_torchs_reason(tmp_path):
    import torch

    path = tmp_path / "evil.pt"
    torch.save({"model": {"w": torch.zeros(1)}, "config": {}, "x": _RunsCode()}, path)
    msg = _refusal(path)
    assert "could run code" in msg, msg
    # torch's reason, whole: the blocked global and its warning about weights_only=False
    assert "posix.system" in msg and "arbitrary code execution" in msg, msg


def test_text_file_as_checkpoint(tmp_path):
    path = tmp_path / "notes.pt"
    path.write_text("model: tiny\nsteps: 100\n")
    msg = _refusal(path)
    assert "text file" in msg and "not a PyTorch checkpoint" in msg and "(101)" not in msg, msg


@pytest.mark.parametrize(
    "content,what", [(b"", "empty"), (b"\x00\x01\x02garbage\xff\xfe" * 10, "not a PyTorch")]
)
def test_empty_or_binary_file_as_checkpoint(tmp_path, content, what):
    path = tmp_path / "x.pt"
    path.write_bytes(content)
    assert what in _refusal(path)


def test_truncated_checkpoint(tmp_path):
    import torch

    path = tmp_path / "cut.pt"
    torch.save({"model": {"w": torch.zeros(1000)}, "config": {}}, path)
    path.write_bytes(path.read_bytes()[:2000])
    assert "truncated or corrupt" in _refusal(path)


@pytest.mark.parametrize(
    "key,value,needle",
    [("time.dt", 0.0, "time.dt"), ("model.encoder.name", "${oc.env:HOME}", "model.encoder.name")],
)
def test_stored_config_out_of_range_names_checkpoint_and_key(tmp_path, key, value, needle):
    import torch

    from stp3.config import config_to_dict, load_config

    cfg = config_to_dict(load_config("tiny"))
    *parents, name = key.split(".")
    d = cfg
    for p in parents:
        d = d[p]
    d[name] = value
    path = tmp_path / "bad_config.pt"
    torch.save({"model": {"w": torch.zeros(1)}, "config": cfg, "stage": "perception", "step": 1}, path)
    msg = _refusal(path)
    assert needle in msg and "config" in msg, msg
