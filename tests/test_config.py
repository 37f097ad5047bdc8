"""Config: presets, overrides, errors naming the key, YAML round trip."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stp3.config import (
    Config,
    ConfigError,
    config_from_dict,
    config_hash,
    config_to_dict,
    load_config,
    preset_names,
    save_config,
)


def test_presets_shipped():
    assert {"paper", "tiny"} <= set(preset_names())


def test_paper_preset_is_the_papers_appendix():
    cfg = load_config("paper")
    assert len(cfg.image.cameras) == 6
    assert cfg.image.final_dim == [224, 480]
    assert cfg.image.resize_scale == 0.3 and cfg.image.top_crop == 46
    assert cfg.model.encoder.name == "efficientnet_b4"
    assert cfg.model.encoder.out_channels == 64
    assert cfg.depth_bins == 48  # 2..50 m step 1
    assert cfg.feature_size == (28, 60)
    assert cfg.bev_size == (200, 200)
    assert cfg.time.receptive_field == 3 and cfg.time.n_future == 4
    assert cfg.future_frames(planning=True) == 6
    assert cfg.model.distribution.latent_dim == 32
    assert cfg.planning.n_samples == 1800 and cfg.planning.gru_hidden == 256
    assert cfg.optim.lr == pytest.approx(2e-4)
    assert cfg.model.temporal.accumulation_alpha == 0.5
    # the reference's recipe (configs/nuscenes/*.yml): ImageNet start, perception LR 1e-3, BN momentum 0.05
    assert cfg.model.encoder.pretrained is True
    assert cfg.optim.lr * cfg.optim.lr_factor["perception"] == pytest.approx(1e-3)
    assert cfg.optim.lr * cfg.optim.lr_factor["prediction"] == pytest.approx(2e-4)
    assert cfg.model.bn_momentum == 0.05 and cfg.optim.batch_size == 2 and cfg.optim.precision == "16"


def test_tiny_is_small():
    cfg = load_config("tiny")
    assert cfg.bev_size[0] * cfg.bev_size[1] < 200 * 200 / 4
    assert cfg.model.encoder.name == "mobilenet_v3_small"


def test_overrides_apply_with_types():
    cfg = load_config(
        "tiny", ["optim.lr=0.01", "lift.d_bound=[2,50,1]", "model.encoder.name=efficientnet_b1"]
    )
    assert cfg.optim.lr == 0.01
    assert cfg.lift.d_bound == [2.0, 50.0, 1.0]
    assert cfg.depth_bins == 48
    assert cfg.model.encoder.name == "efficientnet_b1"


@pytest.mark.parametrize(
    "override,key",
    [
        ("model.encoder.nmae=efficientnet_b0", "model.encoder.nmae"),
        ("nosuchsection.x=1", "nosuchsection.x"),
        ("optim.lr=fast", "optim.lr"),
        ("time.receptive_field=2.5", "time.receptive_field"),
        ("bev.x_bound=[0,10,3]", "bev.x_bound"),
        ("model.distribution.kind=laplace", "model.distribution.kind"),
        ("optim.schedule=linear", "optim.schedule"),
        ("optim.lr_floor=1.5", "optim.lr_floor"),
        ("optim.warmup_steps=-1", "optim.warmup_steps"),
    ],
)
def test_bad_keys_and_types_name_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("tiny", [override])


def test_unknown_preset_and_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown config preset 'huge'"):
        load_config("huge")
    with pytest.raises(ConfigError, match="not found"):
        load_config(str(tmp_path / "nope.yaml"))


def test_unknown_key_in_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("optim:\n  lr: 0.1\n  momentum: 0.9\n")
    with pytest.raises(ConfigError, match="optim.momentum"):
        load_config(str(f))


def test_file_overrides_schema_defaults(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("optim:\n  lr: 0.125\n")
    cfg = load_config(str(f))
    assert cfg.optim.lr == 0.125
    assert cfg.bev_size == (200, 200)  # untouched sections keep the paper defaults


@settings(max_examples=25, deadline=None)
@given(
    lr=st.floats(1e-6, 1.0),
    rf=st.integers(1, 5),
    nf=st.integers(0, 8),
    preset=st.sampled_from(["tiny", "paper"]),
)
def test_yaml_and_dict_round_trip(tmp_path_factory, lr, rf, nf, preset):
    cfg = load_config(preset, [f"optim.lr={lr!r}", f"time.receptive_field={rf}", f"time.n_future={nf}"])
    path = tmp_path_factory.mktemp("cfg") / "config.yaml"
    save_config(cfg, path)
    assert load_config(str(path)) == cfg
    data = config_to_dict(cfg)
    assert config_from_dict(data) == cfg
    assert config_hash(cfg) == config_hash(config_from_dict(data))


def test_dict_is_plain_data():
    data = config_to_dict(load_config("tiny"))

    def walk(x):
        if isinstance(x, dict):
            assert all(isinstance(k, str) for k in x)
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
        else:
            assert isinstance(x, (int, float, str, bool, type(None)))

    walk(data)
    assert isinstance(config_from_dict(data), Config)
