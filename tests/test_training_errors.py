"""Bad input to train / eval / predict: one clear `error:` line on stderr, no traceback, non-zero exit."""

import json
import shutil

import pytest
import torch

from stp3.checkpoint import save_checkpoint
from stp3.config import config_to_dict, load_config
from stp3cli.main import main


def run_cli(capsys, *args):
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    err = capsys.readouterr().err
    return e.value.code, err


def assert_one_error(code, err, *needles):
    assert code != 0
    assert "Traceback" not in err
    errors = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, err
    for n in needles:
        assert n in errors[0], errors[0]


def perception_checkpoint(path, overrides=(), config_overrides=None):
    """A checkpoint in the training format: the weights of a model built with ``overrides``, and the config
    ``config_overrides`` (default: the same) stored beside them."""
    from stp3.models.stp3 import STP3

    cfg = load_config("tiny", list(overrides))
    stored = load_config("tiny", list(config_overrides)) if config_overrides is not None else cfg
    torch.manual_seed(0)
    model = STP3(cfg, "perception")
    save_checkpoint(
        path,
        {"model": model.state_dict(), "config": config_to_dict(stored), "stage": "perception", "step": 1},
    )
    return path


@pytest.fixture(scope="module")
def mismatched(tmp_path_factory):
    """Weights of a model with 8 BEV channels, labelled with the tiny config (16)."""
    d = tmp_path_factory.mktemp("ck")
    return perception_checkpoint(d / "bev8.pt", ["model.bev_channels=8"], config_overrides=[])


def test_init_from_a_checkpoint_of_another_config(capsys, synth_cache, mismatched, tmp_path):
    code, err = run_cli(
        capsys,
        "train",
        "--cache",
        synth_cache.cache_dir,
        "--config",
        "tiny",
        "--stage",
        "prediction",
        "--out",
        tmp_path / "run",
        "--init",
        mismatched,
        "--max-steps",
        1,
    )
    assert_one_error(code, err, "does not fit the config", str(mismatched))


def test_eval_checkpoint_whose_weights_do_not_fit_its_config(capsys, synth_cache, mismatched, tmp_path):
    code, err = run_cli(
        capsys, "eval", "--checkpoint", mismatched, "--cache", synth_cache.cache_dir, "--out", tmp_path / "ev"
    )
    assert_one_error(code, err, "does not fit the config")


def test_unreadable_checkpoint(capsys, synth_cache, tmp_path):
    bad = tmp_path / "junk.pt"
    bad.write_bytes(b"not a checkpoint")
    code, err = run_cli(
        capsys, "eval", "--checkpoint", bad, "--cache", synth_cache.cache_dir, "--out", tmp_path
    )
    assert_one_error(code, err, "junk.pt")


def test_split_with_no_samples(capsys, synth_cache, tmp_path):
    # 16-sample scenes cannot hold a window of 20 past + 4 future frames
    code, err = run_cli(
        capsys,
        "train",
        "--cache",
        synth_cache.cache_dir,
        "--config",
        "tiny",
        "--stage",
        "perception",
        "--out",
        tmp_path / "run",
        "--set",
        "time.receptive_field=20",
    )
    assert_one_error(code, err, "no samples")


def test_empty_cache(capsys, tmp_path):
    (tmp_path / "empty").mkdir()
    code, err = run_cli(
        capsys,
        "train",
        "--cache",
        tmp_path / "empty",
        "--config",
        "tiny",
        "--stage",
        "perception",
        "--out",
        tmp_path / "run",
    )
    assert_one_error(code, err, "empty", "stp3 preprocess")


def test_stale_cache_schema_version(capsys, synth_cache, tmp_path):
    stale = tmp_path / "stale"
    shutil.copytree(synth_cache.cache_dir, stale)
    manifest = json.loads((stale / "manifest.json").read_text())
    manifest["schema_version"] = manifest["schema_version"] - 1
    (stale / "manifest.json").write_text(json.dumps(manifest))
    code, err = run_cli(
        capsys,
        "train",
        "--cache",
        stale,
        "--config",
        "tiny",
        "--stage",
        "perception",
        "--out",
        tmp_path / "run",
    )
    assert_one_error(code, err, "schema version", "stale")
    ck = perception_checkpoint(tmp_path / "ok.pt")
    code, err = run_cli(capsys, "eval", "--checkpoint", ck, "--cache", stale, "--out", tmp_path / "ev")
    assert_one_error(code, err, "schema version")


def test_unwritable_output_folder(capsys, synth_cache, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")  # a folder cannot be created under a file (holds even for root)
    code, err = run_cli(
        capsys,
        "train",
        "--cache",
        synth_cache.cache_dir,
        "--config",
        "tiny",
        "--stage",
        "ego-mlp",
        "--out",
        blocker / "run",
    )
    assert_one_error(code, err, "cannot write", "a_file")
    ck = perception_checkpoint(tmp_path / "ok.pt")
    code, err = run_cli(
        capsys,
        "predict",
        "--checkpoint",
        ck,
        "--cache",
        synth_cache.cache_dir,
        "--scene",
        "scene-0103",
        "--out",
        blocker / "pred",
    )
    assert_one_error(code, err, "cannot write")


def test_resume_without_a_run_and_rerun_without_resume(capsys, synth_cache, tmp_path):
    args = [
        "train",
        "--cache",
        synth_cache.cache_dir,
        "--config",
        "tiny",
        "--stage",
        "ego-mlp",
        "--out",
        tmp_path / "run",
        "--no-progress",
    ]
    code, err = run_cli(capsys, *args, "--resume")
    assert_one_error(code, err, "no checkpoint")
    code, _ = run_cli(capsys, *args, "--max-steps", 2)
    assert code == 0
    code, err = run_cli(capsys, *args, "--max-steps", 2)
    assert_one_error(code, err, "already holds a run", "--resume")
    # resuming under another config (here one whose model would not fit the checkpoint) is refused, naming the key
    code, err = run_cli(capsys, *args, "--resume", "--set", "planning.horizon=4", "--max-steps", 3)
    assert_one_error(code, err, "--resume", "'planning.horizon'")


def test_predict_unknown_scene(capsys, synth_cache, tmp_path):
    ck = perception_checkpoint(tmp_path / "ok.pt")
    code, err = run_cli(
        capsys,
        "predict",
        "--checkpoint",
        ck,
        "--cache",
        synth_cache.cache_dir,
        "--scene",
        "scene-9999",
        "--out",
        tmp_path / "p",
    )
    assert_one_error(code, err, "scene-9999")


def test_train_reads_uncached_images_from_the_manifest_dataroot(synth_cache, tmp_path, caplog):
    """The cache holds JPEGs at 64x128 only: at 56x128 the images must come from a dataroot, and with none given
    train takes the one the cache was made from (recorded in its manifest) and says so."""
    import logging

    from stp3.data import cache as cache_mod
    from stp3.training import train

    stored = cache_mod.read_manifest(synth_cache.cache_dir)["dataroot"]
    assert stored == str(synth_cache.synth.dataroot.resolve())
    cfg = load_config("tiny", ["image.final_dim=[56,128]"])
    with caplog.at_level(logging.INFO, logger="stp3.training"):
        res = train(
            synth_cache.cache_dir,
            cfg,
            "perception",
            tmp_path / "run",
            max_steps=1,
            progress=False,
            device="cpu",
        )
    assert res.step == 1
    assert any(
        "reading them from the dataroot it was made from" in r.getMessage() and stored in r.getMessage()
        for r in caplog.records
    )
