"""`stp3 import-checkpoint`: reading the official ST-P3's Lightning checkpoints without running pickled code,
translating its config, and the bad inputs (not a checkpoint, other architectures, missing tensors, malicious
pickles): one line, non-zero exit, nothing written.

The reference configs below are literal data written from OpenDriveLab/ST-P3's stp3/config.py defaults and its
stp3/configs/nuscenes/Planning.yml and carla/Planning.yml (and FIERY's fiery/config.py), i.e. independent of the
code under test.
"""

from __future__ import annotations

import copy
import io
import os
import sys
import types
from contextlib import contextmanager

import pytest
import torch

from stp3.compat.official import (
    OfficialCheckpointError,
    read_reference_checkpoint,
    translate_config,
    write_reference_checkpoint,
)
from stp3cli.main import main


def run_cli(*args):
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


@contextmanager
def fake_class(qualified: str, base=dict, attrs=None):
    """A class importable as ``qualified`` while the block runs, so that pickle names it like the real one."""
    module, _, name = qualified.rpartition(".")
    cls = type(name, (base,), {"__module__": module, **(attrs or {})})
    parts, added = module.split("."), []
    for i in range(1, len(parts) + 1):
        m = ".".join(parts[:i])
        if m not in sys.modules:
            sys.modules[m] = types.ModuleType(m)
            added.append(m)
    setattr(sys.modules[module], name, cls)
    try:
        yield cls
    finally:
        for m in added:
            del sys.modules[m]


def _cfgnode_init(self, d=None):
    dict.__init__(self, d or {})
    self.__dict__["__immutable__"] = (
        False  # yacs keeps such flags in the instance dict: pickled as BUILD state
    )


# The reference's full config for nuscenes/Planning.yml (config.py defaults merged with the file), with the instance
# heads on (our network has them whatever the preset).
REFERENCE_PLANNING = {
    "LOG_DIR": "tensorboard_logs",
    "TAG": "Planning",
    "GPUS": [0, 1, 2, 3],
    "PRECISION": 16,
    "BATCHSIZE": 2,
    "EPOCHS": 20,
    "N_WORKERS": 8,
    "VIS_INTERVAL": 5000,
    "LOGGING_INTERVAL": 500,
    "PRETRAINED": {"LOAD_WEIGHTS": True, "PATH": ""},
    "DATASET": {
        "DATAROOT": "/data/Nuscenes",
        "VERSION": "trainval",
        "NAME": "nuscenes",
        "MAP_FOLDER": "/data/Nuscenes",
        "IGNORE_INDEX": 255,
        "FILTER_INVISIBLE_VEHICLES": True,
        "SAVE_DIR": "datas",
    },
    "TIME_RECEPTIVE_FIELD": 3,
    "N_FUTURE_FRAMES": 6,
    "IMAGE": {
        "FINAL_DIM": (224, 480),
        "RESIZE_SCALE": 0.3,
        "TOP_CROP": 46,
        "ORIGINAL_HEIGHT": 900,
        "ORIGINAL_WIDTH": 1600,
        "NAMES": [
            "CAM_FRONT_LEFT",
            "CAM_FRONT",
            "CAM_FRONT_RIGHT",
            "CAM_BACK_LEFT",
            "CAM_BACK",
            "CAM_BACK_RIGHT",
        ],
    },
    "LIFT": {
        "X_BOUND": [-50.0, 50.0, 0.5],
        "Y_BOUND": [-50.0, 50.0, 0.5],
        "Z_BOUND": [-10.0, 10.0, 20.0],
        "D_BOUND": [2.0, 50.0, 1.0],
        "GT_DEPTH": False,
        "DISCOUNT": 0.5,
    },
    "EGO": {"WIDTH": 1.85, "HEIGHT": 4.084},
    "MODEL": {
        "ENCODER": {
            "DOWNSAMPLE": 8,
            "NAME": "efficientnet-b4",
            "OUT_CHANNELS": 64,
            "USE_DEPTH_DISTRIBUTION": True,
        },
        "TEMPORAL_MODEL": {
            "NAME": "temporal_block",
            "START_OUT_CHANNELS": 64,
            "EXTRA_IN_CHANNELS": 0,
            "INBETWEEN_LAYERS": 0,
            "PYRAMID_POOLING": True,
            "INPUT_EGOPOSE": True,
        },
        "DISTRIBUTION": {"LATENT_DIM": 32, "MIN_LOG_SIGMA": -5.0, "MAX_LOG_SIGMA": 5.0},
        "FUTURE_PRED": {"N_GRU_BLOCKS": 2, "N_RES_LAYERS": 1, "MIXTURE": True},
        "DECODER": {},
        "BN_MOMENTUM": 0.05,
    },
    "SEMANTIC_SEG": {
        "VEHICLE": {"WEIGHTS": [1.0, 2.0], "USE_TOP_K": True, "TOP_K_RATIO": 0.25},
        "PEDESTRIAN": {"ENABLED": True, "WEIGHTS": [1.0, 10.0], "USE_TOP_K": True, "TOP_K_RATIO": 0.25},
        "HDMAP": {
            "ENABLED": True,
            "ELEMENTS": ["lane_divider", "drivable_area"],
            "WEIGHTS": [[1.0, 5.0], [1.0, 1.0]],
            "TRAIN_WEIGHT": [1, 1],
            "USE_TOP_K": [True, False],
            "TOP_K_RATIO": [0.25, 0.25],
        },
    },
    "INSTANCE_SEG": {"ENABLED": True},
    "INSTANCE_FLOW": {"ENABLED": True},
    "PROBABILISTIC": {"ENABLED": True, "METHOD": "GAUSSIAN"},
    "PLANNING": {
        "ENABLED": True,
        "GRU_STATE_SIZE": 256,
        "SAMPLE_NUM": 1800,
        "COMMAND": ["LEFT", "FORWARD", "RIGHT"],
    },
    "FUTURE_DISCOUNT": 0.95,
    "OPTIMIZER": {"LR": 2e-4, "WEIGHT_DECAY": 1e-7},
    "GRAD_NORM_CLIP": 5,
    "COST_FUNCTION": {
        "SAFETY": 1.0,
        "LAMBDA": 1.0,
        "HEADWAY": 1.0,
        "LRDIVIDER": 10.0,
        "COMFORT": 0.1,
        "PROGRESS": 0.5,
        "VOLUME": 100.0,
    },
}


def _with(hp: dict, **changes) -> dict:
    """A deep copy of ``hp`` with dotted keys (``A__B`` for A.B) replaced; value None deletes the key."""
    out = copy.deepcopy(hp)
    for key, value in changes.items():
        node, parts = out, key.split("__")
        for p in parts[:-1]:
            node = node[p]
        if value is None:
            del node[parts[-1]]
        else:
            node[parts[-1]] = value
    return out


def _preset():
    """The preset the importer translates onto in these tests: paper-reference once it exists, else paper."""
    from stp3.config import preset_names

    return "paper-reference" if "paper-reference" in preset_names() else "paper"


# ---------------------------------------------------------------------------------------------- reading


def test_lightning_file_with_attributedict_and_callback_class_keys(tmp_path):
    state = {"encoder.w": torch.randn(3, 2), "decoder.b": torch.arange(4)}
    hp = {"LIFT": {"X_BOUND": [-50.0, 50.0, 0.5]}, "IMAGE": {"FINAL_DIM": (224, 480)}}
    with (
        fake_class("pytorch_lightning.utilities.parsing.AttributeDict") as attr_dict,
        fake_class("pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint", object) as mc,
    ):
        write_reference_checkpoint(tmp_path / "a.ckpt", state, hp, attr_dict, mc)
    # torch's own weights-only loader refuses it (the class key), which is why the importer has its own unpickler
    with pytest.raises(Exception, match="ModelCheckpoint|AttributeDict"):
        torch.load(tmp_path / "a.ckpt", weights_only=True)
    ck = read_reference_checkpoint(tmp_path / "a.ckpt")
    assert type(ck["hyper_parameters"]) is dict and ck["hyper_parameters"] == hp
    assert list(ck["callbacks"]) == ["pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint"]
    assert set(ck["state_dict"]) == {"model.encoder.w", "model.decoder.b"}
    assert torch.equal(ck["state_dict"]["model.encoder.w"], state["encoder.w"])


@pytest.mark.parametrize("qualified", ["yacs.config.CfgNode", "fvcore.common.config.CfgNode"])
def test_cfgnode_hyper_parameters_are_read_as_dicts(tmp_path, qualified):
    with fake_class(qualified, attrs={"__init__": _cfgnode_init}) as node:
        hp = node({"LIFT": node({"D_BOUND": [2.0, 50.0, 1.0]}), "TAG": "x"})
        write_reference_checkpoint(tmp_path / "c.ckpt", {"w": torch.ones(2)}, hp)
    ck = read_reference_checkpoint(tmp_path / "c.ckpt")
    assert ck["hyper_parameters"] == {"LIFT": {"D_BOUND": [2.0, 50.0, 1.0]}, "TAG": "x"}
    assert type(ck["hyper_parameters"]["LIFT"]) is dict


def test_legacy_torch_format_is_read(tmp_path):
    torch.save(
        {"state_dict": {"model.w": torch.ones(2)}, "hyper_parameters": {"A": 1}},
        tmp_path / "l.ckpt",
        _use_new_zipfile_serialization=False,
    )
    assert read_reference_checkpoint(tmp_path / "l.ckpt")["hyper_parameters"] == {"A": 1}


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvalEvil:
    def __reduce__(self):
        return (eval, ("__import__('os').getpid()",))


@pytest.mark.parametrize("zipped", [True, False])
@pytest.mark.parametrize("where", ["state_dict", "hyper_parameters", "callbacks"])
def test_malicious_pickle_is_refused_and_never_runs(tmp_path, zipped, where):
    marker = tmp_path / "MARKER"
    payload = {"state_dict": {"model.w": torch.ones(2)}, "hyper_parameters": {"A": 1}, "callbacks": {}}
    payload[where] = {"x": _Evil(marker)}
    src, out = tmp_path / "evil.ckpt", tmp_path / "out" / "imported.pt"
    torch.save(payload, src, _use_new_zipfile_serialization=zipped)
    assert run_cli("import-checkpoint", "--official", src, "--out", out) == 2
    assert not marker.exists()
    assert not out.exists() and not out.with_name(out.name + ".tmp").exists()


def test_refusal_names_the_global(tmp_path, capsys):
    torch.save({"state_dict": {"x": _EvalEvil()}, "hyper_parameters": {}}, tmp_path / "e.ckpt")
    with pytest.raises(OfficialCheckpointError, match=r"refused.*'builtins\.eval'"):
        read_reference_checkpoint(tmp_path / "e.ckpt")
    assert run_cli("import-checkpoint", "--official", tmp_path / "e.ckpt", "--out", tmp_path / "o.pt") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "builtins.eval" in err[0] and "Traceback" not in err[0]


def test_a_callback_stand_in_cannot_be_instantiated(tmp_path):
    """Lightning's callback classes are allowed as names (dict keys) only: building one is refused."""
    with fake_class("pytorch_lightning.callbacks.early_stopping.EarlyStopping", object) as es:
        es.__reduce__ = lambda self: (type(self), ())
        torch.save({"state_dict": {}, "hyper_parameters": {}, "cb": es()}, tmp_path / "cb.ckpt")
    with pytest.raises(OfficialCheckpointError, match="EarlyStopping"):
        read_reference_checkpoint(tmp_path / "cb.ckpt")


@pytest.mark.parametrize("kind", ["text", "truncated", "tensor", "no_state_dict", "missing"])
def test_not_a_checkpoint(tmp_path, capsys, kind):
    src = tmp_path / "bad.ckpt"
    if kind == "text":
        src.write_text("hello, this is not a checkpoint\n")
    elif kind == "truncated":
        buf = io.BytesIO()
        torch.save({"state_dict": {"model.w": torch.randn(1000)}, "hyper_parameters": {}}, buf)
        src.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    elif kind == "tensor":
        torch.save(torch.ones(3), src)
    elif kind == "no_state_dict":
        torch.save({"model": {"w": torch.ones(2)}, "config": {}}, src)  # e.g. one of our own checkpoints
    out = tmp_path / "o.pt"
    assert run_cli("import-checkpoint", "--official", src, "--out", out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(src) in err[0]
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- config


def test_planning_config_translates_to_ours():
    cfg, stage, ignored = translate_config(REFERENCE_PLANNING, _preset())
    assert stage == "planning"
    assert cfg.bev.x_bound == [-50.0, 50.0, 0.5] and cfg.bev.y_bound == [-50.0, 50.0, 0.5]
    assert cfg.bev.z_bound == [-10.0, 10.0, 20.0] and cfg.lift.d_bound == [2.0, 50.0, 1.0]
    assert cfg.time.receptive_field == 3 and cfg.time.n_future == 6 and cfg.planning.horizon == 6
    assert cfg.image.final_dim == [224, 480] and cfg.image.resize_scale == 0.3 and cfg.image.top_crop == 46
    assert cfg.image.cameras == REFERENCE_PLANNING["IMAGE"]["NAMES"]
    assert cfg.model.encoder.name == "efficientnet_b4" and cfg.model.encoder.out_channels == 64
    assert cfg.model.encoder.downsample == 8 and cfg.model.temporal.accumulation_alpha == 0.5
    assert cfg.model.distribution.kind == "gaussian" and cfg.model.distribution.latent_dim == 32
    assert cfg.planning.n_samples == 1800 and cfg.planning.gru_hidden == 256
    assert cfg.ego.length == 4.084 and cfg.ego.width == 1.85
    c = cfg.planning.cell_cost
    assert (c.safety, c.safety_lambda, c.headway, c.lane, c.comfort, c.progress, c.learned) == (
        1.0,
        1.0,
        1.0,
        10.0,
        0.1,
        0.5,
        100.0,
    )
    assert cfg.model.bn_momentum == 0.05
    assert cfg.model.prediction.spatial_gru_blocks == 2 and cfg.model.prediction.res_layers == 1
    assert cfg.model.decoder.heads == [
        "segmentation",
        "pedestrian",
        "hdmap",
        "instance_center",
        "instance_offset",
        "instance_flow",
        "costvolume",
    ]
    assert cfg.data.hdmap_layers == ["lane_divider", "drivable_area"] and cfg.optim.precision == "16"
    assert cfg.depth.enabled is False  # LIFT.GT_DEPTH false: no depth supervision
    assert cfg.model.encoder.pretrained is False  # the checkpoint brings the weights: no ImageNet download
    assert "DATASET.DATAROOT" in ignored and "GPUS" in ignored and "SEMANTIC_SEG.HDMAP.WEIGHTS" in ignored


def test_released_planning_config_builds_no_instance_heads():
    """Planning.yml switches INSTANCE_SEG / INSTANCE_FLOW off: the reference's decoder then has no such heads."""
    hp = _with(REFERENCE_PLANNING, INSTANCE_SEG__ENABLED=False, INSTANCE_FLOW__ENABLED=False)
    cfg, _, _ = translate_config(hp, _preset())
    assert cfg.model.decoder.heads == ["segmentation", "pedestrian", "hdmap", "costvolume"]
    hp = _with(
        REFERENCE_PLANNING,
        PLANNING__ENABLED=False,
        SEMANTIC_SEG__PEDESTRIAN__ENABLED=False,
        SEMANTIC_SEG__HDMAP__ENABLED=False,
    )
    cfg, _, _ = translate_config(hp, _preset())
    assert cfg.model.decoder.heads == ["segmentation", "instance_center", "instance_offset", "instance_flow"]
    assert cfg.semantic.use_pedestrian is False


def test_stages_from_the_reference_switches():
    perception = _with(REFERENCE_PLANNING, PLANNING__ENABLED=False, N_FUTURE_FRAMES=0)
    prediction = _with(REFERENCE_PLANNING, PLANNING__ENABLED=False, N_FUTURE_FRAMES=4)
    assert translate_config(perception, _preset())[1] == "perception"
    cfg, stage, _ = translate_config(prediction, _preset())
    assert stage == "prediction" and cfg.time.n_future == 4


CARLA = _with(
    REFERENCE_PLANNING,
    DATASET__NAME="carla",
    IMAGE__FINAL_DIM="(256, 256)",
    IMAGE__ORIGINAL_HEIGHT=300,
    IMAGE__ORIGINAL_WIDTH=400,
    LIFT__X_BOUND=[-20.0, 20.0, 0.2],
    LIFT__Y_BOUND=[-20.0, 20.0, 0.2],
)
# FIERY's config: what it shares with ST-P3 and none of ST-P3's own sections
FIERY = {k: copy.deepcopy(v) for k, v in REFERENCE_PLANNING.items() if k not in ("PLANNING", "COST_FUNCTION")}
FIERY["LIFT"].pop("DISCOUNT")
FIERY["SEMANTIC_SEG"] = {"WEIGHTS": [1.0, 2.0], "USE_TOP_K": True, "TOP_K_RATIO": 0.25}


@pytest.mark.parametrize(
    "hp, key",
    [
        (CARLA, "DATASET.NAME"),
        (_with(CARLA, DATASET__NAME="nuscenes"), "IMAGE.ORIGINAL_HEIGHT"),
        (FIERY, "PLANNING"),
        (_with(REFERENCE_PLANNING, IMAGE__NAMES=["CAM_FRONT", "CAM_FRONT_LEFT"]), "IMAGE.NAMES"),
        (_with(REFERENCE_PLANNING, IMAGE__NAMES=["CAM_LEFT", "CAM_FRONT"]), "IMAGE.NAMES"),
        (_with(REFERENCE_PLANNING, MODEL__ENCODER__NAME="efficientnet-b7"), "MODEL.ENCODER.NAME"),
        (_with(REFERENCE_PLANNING, PROBABILISTIC__METHOD="MIXGAUSSIAN"), "PROBABILISTIC.METHOD"),
        (_with(REFERENCE_PLANNING, MODEL__TEMPORAL_MODEL__NAME="identity"), "MODEL.TEMPORAL_MODEL.NAME"),
        (
            _with(REFERENCE_PLANNING, MODEL__TEMPORAL_MODEL__INBETWEEN_LAYERS=2),
            "MODEL.TEMPORAL_MODEL.INBETWEEN_LAYERS",
        ),
        (_with(REFERENCE_PLANNING, PROBABILISTIC__ENABLED=False), "PROBABILISTIC.ENABLED"),
        (_with(REFERENCE_PLANNING, PLANNING__COMMAND=["LEFT", "RIGHT"]), "PLANNING.COMMAND"),
        (_with(REFERENCE_PLANNING, LIFT__D_BOUND=None), "LIFT.D_BOUND"),
        (_with(REFERENCE_PLANNING, LIFT__X_BOUND=[-50.0, 50.0]), "LIFT.X_BOUND"),
        (_with(REFERENCE_PLANNING, MODEL__NEW_THING={"SIZE": 3}), "MODEL.NEW_THING.SIZE"),
    ],
)
def test_untranslatable_configs_name_the_key(hp, key):
    with pytest.raises(OfficialCheckpointError) as e:
        translate_config(hp, _preset())
    assert f"'{key}'" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("name, hp", [("fiery", FIERY), ("carla", CARLA)])
def test_other_architectures_exit_cleanly(tmp_path, capsys, name, hp):
    src, out = tmp_path / f"{name}.ckpt", tmp_path / "o.pt"
    with fake_class("pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint", object) as mc:
        # tensor names of FIERY's network (fiery/models/fiery.py: encoder, temporal_model, future_prediction...)
        write_reference_checkpoint(
            src,
            {
                "encoder.backbone._conv_stem.weight": torch.randn(8, 3, 3, 3),
                "temporal_model.model.0.conv.weight": torch.randn(4, 4, 1, 1, 1),
                "future_prediction.spatial_grus.0.conv_update.weight": torch.randn(2, 2),
            },
            hp,
            callback_class=mc,
        )
    assert run_cli("import-checkpoint", "--official", src, "--out", out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ("DATASET.NAME" in err[0] if name == "carla" else "not an ST-P3" in err[0])
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- end to end

# paper-reference at the synthetic cache's sizes (the tiny preset's grid, images and depth bins); only keys the
# reference config carries, so the import rebuilds this config from the reference file alone
SMALL = [
    "bev.x_bound=[-32.0,32.0,1.0]",
    "bev.y_bound=[-32.0,32.0,1.0]",
    "image.final_dim=[64,128]",
    "image.resize_scale=0.0",
    "image.top_crop=-1",
    "lift.d_bound=[2.0,34.0,2.0]",
    "model.encoder.name=efficientnet_b0",
    "model.encoder.pretrained=false",
    # the reference refiner's hidden state: 8 channels x (1 x 2) cells of the 8x16 front features
    "planning.gru_hidden=16",
    "planning.n_samples=60",
]


@pytest.fixture(scope="module")
def reference_file(tmp_path_factory):
    """A checkpoint laid out as the reference writes it, made from our own paper-reference network (random
    weights) through the tensor table: (path, our model, config)."""
    from stp3.builders import build_model
    from stp3.config import load_config, preset_names

    if "paper-reference" not in preset_names():
        pytest.skip("no paper-reference preset yet (the NET helper's network options)")
    mapping = pytest.importorskip(
        "stp3.compat.mapping", reason="stp3.compat.mapping (tensor table) not there yet"
    )
    from stp3.compat.official import config_to_reference

    cfg = load_config("paper-reference", SMALL)
    torch.manual_seed(0)
    model = build_model(cfg, "planning").eval()
    with torch.no_grad():  # no BatchNorm left at its identity init, or a swapped one would pass unnoticed
        for m in model.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                if m.affine:
                    m.weight.uniform_(0.5, 1.5)
                    m.bias.normal_(0, 0.1)
    ref_state = mapping.ours_to_reference(model.state_dict(), cfg, "planning")
    for name in ("segmentation_weight", "pedestrian_weight", "hdmap_weight", "planning_weight"):
        ref_state[name] = torch.tensor(0.25)  # the reference trainer's loss weights live in its network too
    path = tmp_path_factory.mktemp("reference") / "stp3_plan.ckpt"
    with (
        fake_class("pytorch_lightning.utilities.parsing.AttributeDict") as attr_dict,
        fake_class("pytorch_lightning.callbacks.model_checkpoint.ModelCheckpoint", object) as mc,
    ):
        write_reference_checkpoint(path, ref_state, config_to_reference(cfg, "planning"), attr_dict, mc)
    return path, model, cfg, ref_state


def _import(reference_file, tmp_path):
    """Import through the CLI onto a base config file (the --config FILE path) without loader workers: forked
    workers hang in cv2 once this process has used cv2's thread pool (the session's synthetic cache)."""
    from stp3.config import load_config, save_config

    src = reference_file[0]
    out = tmp_path / "imported.pt"
    base = tmp_path / "base.yaml"
    save_config(
        load_config(
            "paper-reference",
            ["data.num_workers=0", "data.persistent_workers=false", "data.pin_memory=false"],
        ),
        base,
    )
    assert run_cli("import-checkpoint", "--official", src, "--out", out, "--config", base) == 0
    return out


def test_import_restores_our_network_and_config(reference_file, tmp_path):
    from stp3.checkpoint import checkpoint_config, load_checkpoint, load_trained_model

    _, model, cfg, _ = reference_file
    out = _import(reference_file, tmp_path)
    ck = load_checkpoint(out)  # weights_only: our format
    assert ck["stage"] == "planning" and ck["imported_from"]["loss_weights"]["planning_weight"] == 0.25
    own = model.state_dict()
    assert set(ck["model"]) == set(own)
    assert all(torch.equal(ck["model"][k], own[k]) for k in own)
    got = checkpoint_config(ck, out)
    assert got.image.final_dim == cfg.image.final_dim and got.bev.x_bound == cfg.bev.x_bound
    assert got.model == cfg.model and got.planning.cell_cost == cfg.planning.cell_cost
    loaded, _, _ = load_trained_model(out)  # what stp3 eval / predict call
    assert all(torch.equal(v, own[k]) for k, v in loaded.state_dict().items())


@pytest.mark.slow  # ~3 min on 2 busy cores: eval over the val split and predict one scene
def test_imported_checkpoint_runs_eval_and_predict(reference_file, synth_cache, tmp_path):
    out = _import(reference_file, tmp_path)
    cache = synth_cache.cache_dir
    assert (
        run_cli(
            "eval",
            "--checkpoint",
            out,
            "--cache",
            cache,
            "--split",
            "val",
            "--out",
            tmp_path / "eval",
            "--no-progress",
            "--protocol",
            "all",
        )
        == 0
    )
    report = (tmp_path / "eval" / "metrics.json").read_text()
    assert '"stp3"' in report and '"uniad"' in report
    assert (
        run_cli(
            "predict",
            "--checkpoint",
            out,
            "--cache",
            cache,
            "--scene",
            "scene-0103",
            "--out",
            tmp_path / "pred",
            "--no-progress",
        )
        == 0
    )
    assert (tmp_path / "pred" / "predictions.json").is_file()


@pytest.mark.parametrize("damage", ["missing", "extra", "grid"])
def test_damaged_reference_files_exit_cleanly(reference_file, tmp_path, capsys, damage):
    from stp3.compat.official import config_to_reference

    _, _, cfg, ref_state = reference_file
    state = dict(ref_state)
    hp = config_to_reference(cfg, "planning")
    if damage == "missing":
        gone = sorted(k for k in state if k.startswith("decoder.segmentation_head."))[0]
        del state[gone]
    elif damage == "extra":
        state["decoder.unknown_head.weight"] = torch.ones(2)
    else:  # the config says another grid than the tensors were made for
        hp["LIFT"]["X_BOUND"] = [-16.0, 16.0, 0.5]
    src, out = tmp_path / "bad.ckpt", tmp_path / "out.pt"
    write_reference_checkpoint(src, state, hp)
    assert run_cli("import-checkpoint", "--official", src, "--out", out) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    if damage != "grid":
        assert (gone if damage == "missing" else "decoder.unknown_head.weight") in err[0]
    assert not out.exists()
