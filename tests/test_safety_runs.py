"""Run-folder safety (issue 13, phase 2): `stp3 demo` never deletes what it did not write (defect 1), a full disk
while saving a checkpoint names the disk and leaves last.pt intact (4), a torn last line of metrics.jsonl is
dropped with a warning (5), a training run stopped by a changed cache saves first (3), `predict` validates the
scene name before it creates anything (11), checkpoint refusals say what the file is and why (13)."""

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


def test_demo_in_an_empty_or_new_folder_proceeds(tmp_path, capsys, no_pipeline):
    for out in (tmp_path / "new", tmp_path / "empty"):
        if out.name == "empty":
            out.mkdir()
        assert proceeds(capsys, "demo", "--out", out)
        assert (out / ".stp3-demo.json").is_file()


def _own_folder(out, extra_runs=()):
    """A folder as an earlier demo run left it (the marker lists what it wrote)."""
    from stp3cli.demo import MARKER

    wrote = ["world", "cache", "runs", "eval", "predict"] + [f"runs/{s}" for s in
                                                             ("perception", "prediction", "planning", "ego-mlp")]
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
