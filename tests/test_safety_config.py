"""Config safety: ranges named by key, no environment interpolation, presets
not shadowed by files in the working directory, non-mapping config files refused with the file name."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from stp3.config import ConfigError, config_from_dict, config_to_dict, load_config, save_config

REPO = Path(__file__).resolve().parents[1]


def _key_re(key: str) -> str:
    return r"config key '" + key.replace(".", r"\.") + r"'"


# (override, the key the error must name). The reported cases first, then the ones that were silently accepted.
BAD = [
    ("model.encoder.downsample=0", "model.encoder.downsample"),  # was ZeroDivisionError inside validate
    ("model.encoder.downsample=-8", "model.encoder.downsample"),
    ("image.final_dim=[0,0]", "image.final_dim"),
    ("image.final_dim=[-64,128]", "image.final_dim"),
    ("image.final_dim=[64]", "image.final_dim"),  # was ValueError: not enough values to unpack
    ("image.final_dim=[64,128,3]", "image.final_dim"),
    ("optim.batch_size=0", "optim.batch_size"),
    ("logging.log_every=0", "logging.log_every"),  # crashed after step 1 (modulo by zero)
    ("optim.lr=-1", "optim.lr"),
    ("optim.lr=0", "optim.lr"),
    ("optim.lr=nan", "optim.lr"),
    ("data.num_workers=-1", "data.num_workers"),
    ("planning.horizon=0", "planning.horizon"),
    ("planning.horizon=-3", "planning.horizon"),
    ("time.dt=0", "time.dt"),
    ("time.dt=-0.5", "time.dt"),
    ("ego.length=-4", "ego.length"),
    ("ego.width=0", "ego.width"),
    ("optim.max_steps=-5", "optim.max_steps"),
    ("bev.x_bound=[-50.0,50.0,0.0005]", "bev.x_bound"),  # 200,000 cells: 2.8 GB of labels per sample
    ("bev.y_bound=[-1024.0,1024.0,0.5]", "bev.y_bound"),  # 4096 cells
    ("bev.x_bound=[-50.0,50.0]", "bev.x_bound"),
    ("lift.d_bound=[2.0,50.0]", "lift.d_bound"),
    ("time.receptive_field=0", "time.receptive_field"),
    ("time.n_future=-1", "time.n_future"),
    ("model.encoder.out_channels=0", "model.encoder.out_channels"),
    ("model.bev_channels=-16", "model.bev_channels"),
    ("model.temporal.start_out_channels=0", "model.temporal.start_out_channels"),
    ("model.temporal.extra_in_channels=-1", "model.temporal.extra_in_channels"),
    ("model.temporal.accumulation_alpha=1.5", "model.temporal.accumulation_alpha"),
    ("model.distribution.latent_dim=0", "model.distribution.latent_dim"),
    ("model.distribution.min_log_sigma=6.0", "model.distribution.min_log_sigma"),
    ("model.decoder.trunk_channels=0", "model.decoder.trunk_channels"),
    ("planning.n_samples=2", "planning.n_samples"),
    ("planning.gru_hidden=0", "planning.gru_hidden"),
    ("planning.max_acceleration=0", "planning.max_acceleration"),
    ("planning.max_curvature=-0.1", "planning.max_curvature"),
    ("planning.max_lateral_acceleration=0", "planning.max_lateral_acceleration"),
    ("planning.command_threshold=-1", "planning.command_threshold"),
    ("planning.cost.lane_sigma=0", "planning.cost.lane_sigma"),
    ("planning.cost.safety=-1", "planning.cost.safety"),
    ("planning.cost.learned_clip=0", "planning.cost.learned_clip"),
    ("semantic.top_k_ratio=0", "semantic.top_k_ratio"),
    ("semantic.top_k_ratio=1.5", "semantic.top_k_ratio"),
    ("semantic.future_discount=0", "semantic.future_discount"),
    ("semantic.vehicle_weights=[1.0]", "semantic.vehicle_weights"),
    ("semantic.pedestrian_weights=[1.0,-2.0]", "semantic.pedestrian_weights"),
    ("instance.center_sigma=0", "instance.center_sigma"),
    ("instance.ignore_index=-1", "instance.ignore_index"),
    ("image.resize_scale=-0.3", "image.resize_scale"),
    ("image.top_crop=-2", "image.top_crop"),
    ("image.jpeg_quality=0", "image.jpeg_quality"),
    ("image.jpeg_quality=101", "image.jpeg_quality"),
    ("image.mean=[0.5]", "image.mean"),
    ("image.std=[0.0,0.2,0.2]", "image.std"),
    ("depth.sweeps=0", "depth.sweeps"),
    ("depth.loss_weight=-1", "depth.loss_weight"),
    ("data.min_visibility=0", "data.min_visibility"),
    ("data.min_visibility=5", "data.min_visibility"),
    ("optim.weight_decay=-1e-7", "optim.weight_decay"),
    ("optim.grad_clip=0", "optim.grad_clip"),
    ("optim.epochs=-1", "optim.epochs"),
    ("logging.val_every=-1", "logging.val_every"),
    ("logging.ckpt_every=-1", "logging.ckpt_every"),
    ("logging.nan_patience=0", "logging.nan_patience"),
]


@pytest.mark.parametrize("override,key", BAD, ids=[b[0] for b in BAD])
def test_out_of_range_values_name_the_key(override, key):
    with pytest.raises(ConfigError, match=_key_re(key)):
        load_config("tiny", [override])


@pytest.mark.parametrize(
    "override",
    [
        "logging.ckpt_every=0",  # never checkpoint on a step count
        "logging.val_every=0",  # once per epoch
        "optim.max_steps=0",  # run `epochs`
        "image.top_crop=-1",  # whatever remains
        "image.resize_scale=0",  # fit the width
        "data.num_workers=0",
        "time.n_future=0",
        "optim.grad_clip=inf",  # no clipping
        "bev.x_bound=[-512.0,512.0,0.5]",  # exactly 2048 cells: the largest axis allowed
    ],
)
def test_edge_values_that_mean_something_are_accepted(override):
    load_config("tiny", [override])


def test_ranges_also_checked_for_dicts_from_checkpoints():
    data = config_to_dict(load_config("tiny"))
    data["optim"]["batch_size"] = 0
    with pytest.raises(ConfigError, match=_key_re("optim.batch_size")):
        config_from_dict(data)


# ------------------------------------------------------------------------------------------ env interpolation

SECRET = "s3cr3t-value-4711"


@pytest.fixture
def secret_env(monkeypatch):
    monkeypatch.setenv("STP3_TEST_SECRET", SECRET)


@pytest.mark.parametrize(
    "text,key",
    [
        ("preset: ${oc.env:STP3_TEST_SECRET}\n", "preset"),
        ("model:\n  encoder:\n    name: efficientnet_b0${oc.env:STP3_TEST_SECRET,}\n", "model.encoder.name"),
        (
            "data:\n  hdmap_layers: [lane_divider, '${oc.decode:${oc.env:STP3_TEST_SECRET}}']\n",
            "data.hdmap_layers",
        ),
    ],
)
def test_env_interpolation_in_a_file_is_refused(tmp_path, secret_env, text, key):
    f = tmp_path / "shared.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=_key_re(key) + r".*interpolation") as e:
        load_config(str(f))
    assert SECRET not in str(e.value)


def test_env_interpolation_in_set_is_refused(secret_env):
    with pytest.raises(ConfigError, match=_key_re("preset") + r".*interpolation") as e:
        load_config("tiny", ["preset=${oc.env:STP3_TEST_SECRET}"])
    assert SECRET not in str(e.value)


def test_env_interpolation_in_a_checkpoint_dict_is_refused(secret_env):
    data = config_to_dict(load_config("tiny"))
    data["preset"] = "${oc.env:STP3_TEST_SECRET}"
    with pytest.raises(ConfigError, match=_key_re("preset")):
        config_from_dict(data)


def test_plain_references_still_work(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("bev:\n  x_bound: [-16.0, 16.0, 1.0]\n  y_bound: ${bev.x_bound}\n")
    assert load_config(str(f)).bev.y_bound == [-16.0, 16.0, 1.0]


def test_secret_never_reaches_a_saved_config(tmp_path, secret_env):
    """The CLI path: a shared YAML with an env interpolation makes `stp3 train` refuse before it writes
    anything, and a config saved from what is accepted never holds the secret."""
    f = tmp_path / "shared.yaml"
    f.write_text("preset: ${oc.env:STP3_TEST_SECRET}\n")
    out = tmp_path / "run"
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
            str(tmp_path / "nocache"),
            "--config",
            str(f),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "interpolation" in proc.stderr and SECRET not in proc.stderr + proc.stdout
    written = [p for p in tmp_path.rglob("*") if p.is_file() and p != f]
    assert all(SECRET not in p.read_text(errors="replace") for p in written), written
    saved = tmp_path / "config.yaml"
    save_config(load_config("tiny", ["preset=tiny"]), saved)
    assert SECRET not in saved.read_text() and "${" not in saved.read_text()


# ------------------------------------------------------------------------------------------ presets vs cwd


def test_presets_win_over_files_named_like_them(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("tiny").write_text("optim:\n  lr: 0.5\n")  # a file named like the preset
    Path("paper").mkdir()  # a run folder named like the preset
    (Path("paper") / "config.yaml").write_text("optim:\n  lr: 0.25\n")
    tiny = load_config("tiny")
    assert tiny.optim.lr == pytest.approx(1e-3) and tiny.model.encoder.name == "mobilenet_v3_small"
    paper = load_config("paper")
    assert paper.bev_size == (200, 200) and paper.optim.lr == pytest.approx(2e-4)
    # an argument that looks like a path is a path
    assert load_config("./tiny").optim.lr == 0.5
    assert load_config("paper/config.yaml").optim.lr == 0.25
    with pytest.raises(ConfigError, match="folder"):
        load_config("./paper")


# ------------------------------------------------------------------------------------------ non-mapping files


@pytest.mark.parametrize(
    "content,needle",
    [
        ("- optim\n- lr\n", "a list"),
        ("just some notes, not a config\n", "text"),
        ("42\n", "a number"),
    ],
)
def test_a_file_that_is_not_a_mapping_is_named(tmp_path, content, needle):
    f = tmp_path / "notes.yaml"
    f.write_text(content)
    with pytest.raises(ConfigError) as e:
        load_config(str(f))
    msg = str(e.value)
    assert str(f) in msg and needle in msg and "\n" not in msg


def test_a_binary_file_is_named(tmp_path):
    f = tmp_path / "last.pt"
    f.write_bytes(b"PK\x03\x04" + bytes(range(256)))
    with pytest.raises(ConfigError, match=r"last\.pt") as e:
        load_config(str(f))
    assert "\n" not in str(e.value)
