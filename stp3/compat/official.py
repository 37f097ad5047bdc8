"""Import a checkpoint of the official ST-P3 (OpenDriveLab/ST-P3, PyTorch Lightning 1.x) without running its code.

The reference saves ``TrainingModule`` checkpoints with Lightning (1.2.5 in its environment.yml): a pickled dict with
``state_dict`` (the network under ``model.``), ``hyper_parameters`` (its yacs config as a dict, or Lightning's
``AttributeDict``, or a ``CfgNode``), ``callbacks`` (keyed by callback *classes* in Lightning 1.x),
``optimizer_states``, ``epoch``, ``global_step``... ``torch.load(weights_only=True)`` refuses such a file (the
callback class keys and the config classes are globals it does not know), so the file is read with a restricted
unpickler instead (:func:`read_reference_checkpoint`): every global the pickle names goes through one allow-list
(tensor rebuild functions, storages, plain containers, numpy scalars/arrays); the known config classes are read as
plain dicts through a stand-in class, Lightning's callback classes are read as inert names (usable as dict keys,
never instantiated); anything else stops the load with one line naming the global. Nothing from the file is ever
called except the allow-listed functions.

Then :func:`translate_config` turns the reference config into ours (grid, frames, cameras, image sizes, depth
bins, channels, distribution, planner; the table is :data:`_TRANSLATED`), the tensors are renamed with
:func:`stp3.compat.mapping.reference_to_ours`, the result is loaded strictly into our network (no tensor left
over, no parameter left unset, shapes checked) and written in this toolkit's checkpoint format, which
``stp3 eval`` / ``stp3 predict`` read unchanged. Keys of the reference config that only steer its training run
(paths, GPUs, logging, some loss details) are listed in the checkpoint under ``imported_from.ignored_keys``.
"""

from __future__ import annotations

import _compat_pickle
import collections
import io
import pickle
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch

from stp3.config import CAMERAS, Config, ConfigError, config_from_dict, config_to_dict, load_config
from stp3.errors import UserError, check_writable
from stp3.files import file_sha256

DEFAULT_CONFIG = "paper-reference"


class OfficialCheckpointError(UserError):
    """The file is not an importable ST-P3 checkpoint; the message names the reason."""


class RefusedGlobal(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list."""

    def __init__(self, module: str, name: str):
        super().__init__(f"{module}.{name}")
        self.global_name = f"{module}.{name}"


# ---------------------------------------------------------------------------------------------- stand-ins


class ConfigDict(dict):
    """Stand-in for the reference's config classes (Lightning's AttributeDict, yacs / fvcore CfgNode): a plain
    dict; the instance attributes a pickle restores (yacs' ``__immutable__`` flags...) are kept aside, unused."""

    def __setstate__(self, state):
        self._pickled_state = state

    def __reduce__(self):  # pickles as a plain dict, never as this class
        return (dict, (dict(self),))


class _ClassName:
    """Stand-in for a class the pickle only *names* (Lightning 1.x keys ``callbacks`` by callback class)."""

    qualified_name = ""

    def __new__(cls, *args, **kwargs):  # a pickle that tries to build one is refused like any other global
        module, _, name = cls.qualified_name.rpartition(".")
        raise RefusedGlobal(module, name)


_CONFIG_CLASSES = {
    "pytorch_lightning.utilities.parsing.AttributeDict",
    "lightning_fabric.utilities.data.AttributeDict",
    "lightning.fabric.utilities.data.AttributeDict",
    "yacs.config.CfgNode",
    "fvcore.common.config.CfgNode",
    "stp3.config.CfgNode",  # the reference's own subclass
}
_NAME_ONLY_PREFIXES = ("pytorch_lightning.callbacks.",)
_name_only_cache: dict[str, type] = {}


def _name_only(qualified: str) -> type:
    if qualified not in _name_only_cache:
        _name_only_cache[qualified] = type(
            qualified.rpartition(".")[2], (_ClassName,), {"qualified_name": qualified}
        )
    return _name_only_cache[qualified]


# ---------------------------------------------------------------------------------------------- allow-list


def _reconstructor(cls, base, state):
    """copyreg._reconstructor for protocol 0/1 pickles of the config stand-in only."""
    if cls is not ConfigDict or base not in (dict, object):
        raise RefusedGlobal("copyreg", f"_reconstructor({getattr(cls, '__name__', cls)})")
    obj = ConfigDict()
    if state:
        obj.update(state)
    return obj


def _np_reconstruct(subtype, shape, dtype):
    """numpy's array unpickling entry point, for plain ndarrays only."""
    if subtype is not np.ndarray:
        raise RefusedGlobal("numpy.core.multiarray", f"_reconstruct({getattr(subtype, '__name__', subtype)})")
    return np.ndarray.__new__(np.ndarray, shape, dtype)


def _np_scalar(dtype, data=None):
    """numpy scalar from (dtype, bytes); object dtypes would unpickle nested objects: refused."""
    if not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise RefusedGlobal("numpy.core.multiarray", "scalar(object dtype)")
    return np.frombuffer(data, dtype=dtype, count=1)[0] if data is not None else dtype.type()


def _codecs_encode(text, encoding="utf-8", errors="strict"):
    """Protocol-2 pickles store bytes as _codecs.encode(str, 'latin1'); strings in, bytes out, nothing else."""
    if not isinstance(text, str) or not isinstance(encoding, str):
        raise RefusedGlobal("_codecs", "encode(non-string)")
    return text.encode(encoding, errors)


def _allowed_globals() -> dict[str, Any]:
    u = torch._utils
    allowed: dict[str, Any] = {
        "_codecs.encode": _codecs_encode,
        "collections.OrderedDict": collections.OrderedDict,
        "builtins.set": set,
        "builtins.frozenset": frozenset,
        "builtins.complex": complex,
        "builtins.slice": slice,
        "builtins.range": range,
        "copyreg._reconstructor": _reconstructor,
        "torch.Size": torch.Size,
        "torch.device": torch.device,
        "numpy.dtype": np.dtype,
        "numpy.ndarray": np.ndarray,
    }
    for name in ("_rebuild_tensor", "_rebuild_tensor_v2", "_rebuild_tensor_v3", "_rebuild_parameter"):
        if hasattr(u, name):
            allowed[f"torch._utils.{name}"] = getattr(u, name)
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[f"{mod}._reconstruct"] = _np_reconstruct
        allowed[f"{mod}.scalar"] = _np_scalar
    for name in dir(torch):  # dtypes are pickled as globals (torch.float32)
        if isinstance(getattr(torch, name, None), torch.dtype):
            allowed[f"torch.{name}"] = getattr(torch, name)
    for name in dir(
        np
    ):  # numpy dtype classes (numpy.dtypes.Float32DType...) behind np.dtype(...) in new pickles
        obj = getattr(np, name, None)
        if isinstance(obj, type) and issubclass(obj, np.generic):
            allowed[f"numpy.{name}"] = obj
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        for name in dir(dtypes):
            obj = getattr(dtypes, name)
            if isinstance(obj, type) and issubclass(obj, np.dtype):
                allowed[f"numpy.dtypes.{name}"] = obj
    return allowed


_ALLOWED: Optional[dict[str, Any]] = None


class RestrictedUnpickler(pickle.Unpickler):
    """pickle.Unpickler whose ``find_class`` (the only way a pickle reaches code) serves the allow-list only.

    Storage classes never reach it: torch.load's wrapper answers names containing 'Storage' itself (a dtype tag).
    """

    def find_class(self, module: str, name: str):
        global _ALLOWED
        if _ALLOWED is None:
            _ALLOWED = _allowed_globals()
        # protocol-2 pickles spell Python 2 names (__builtin__.set): translate them as pickle's fix_imports does
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        qualified = f"{module}.{name}"
        if qualified in _ALLOWED:
            return _ALLOWED[qualified]
        if qualified in _CONFIG_CLASSES:
            return ConfigDict
        if qualified.startswith(_NAME_ONLY_PREFIXES):
            return _name_only(qualified)
        raise RefusedGlobal(module, name)


class _RestrictedPickleModule:
    """What torch.load(pickle_module=...) needs: Unpickler and load (the legacy format calls load directly)."""

    __name__ = "stp3.compat.official.restricted_pickle"
    Unpickler = RestrictedUnpickler

    @staticmethod
    def load(f, **kwargs):
        return RestrictedUnpickler(f, **kwargs).load()


def _plain(x):
    """The loaded object with the stand-ins turned into dicts / qualified names (recursively)."""
    if isinstance(x, dict):
        return {(_plain(k) if isinstance(k, type) else k): _plain(v) for k, v in x.items()}
    if isinstance(x, type) and issubclass(x, _ClassName):
        return x.qualified_name
    if isinstance(x, list):
        return [_plain(v) for v in x]
    if isinstance(x, tuple):
        return tuple(_plain(v) for v in x)
    return x


def read_reference_checkpoint(path: str | Path) -> dict:
    """Read a Lightning checkpoint of the reference without executing pickled code.

    Returns the checkpoint dict with config classes as plain dicts and callback classes as their qualified names.
    Raises OfficialCheckpointError (one line) for a missing / unreadable file or a refused global.
    """
    path = Path(path)
    if not path.is_file():
        raise OfficialCheckpointError(f"checkpoint not found: {path}")
    with open(path, "rb") as f:
        head = f.read(4)
    # torch files are zip archives (torch >= 1.6) or start with a pickle protocol opcode (legacy format)
    if head != b"PK\x03\x04" and not head[:1] == b"\x80":
        raise OfficialCheckpointError(
            f"{path} is not a PyTorch checkpoint (neither a zip archive nor a pickle)"
        )
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False, pickle_module=_RestrictedPickleModule)
    except RefusedGlobal as e:
        raise OfficialCheckpointError(
            f"{path}: refused to load: the pickle asks for '{e.global_name}', which is neither a tensor, a plain "
            f"container nor a known config class (code inside a checkpoint is never run)"
        ) from None
    except Exception as e:  # not a torch file, truncated zip, bad pickle opcode...
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise OfficialCheckpointError(f"{path} is not a readable PyTorch checkpoint ({msg})") from None
    if not isinstance(obj, dict):
        raise OfficialCheckpointError(
            f"{path} is not a Lightning checkpoint: it holds a {type(obj).__name__}, "
            "not a dict with 'state_dict' and 'hyper_parameters'"
        )
    obj = _plain(obj)
    for key in ("state_dict", "hyper_parameters"):
        if not isinstance(obj.get(key), dict):
            raise OfficialCheckpointError(
                f"{path} is not a Lightning checkpoint of ST-P3: no '{key}' dict "
                f"(its keys: {', '.join(map(str, list(obj)[:8]))})"
            )
    return obj


# ---------------------------------------------------------------------------------------------- config

_MISSING = object()
# Sections only ST-P3's config has (FIERY's, which it extends, has none of them).
_SIGNATURE = ("PLANNING", "COST_FUNCTION", "LIFT.DISCOUNT", "SEMANTIC_SEG.VEHICLE")


def _get(hp: dict, key: str, default=_MISSING):
    node: Any = hp
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            if default is not _MISSING:
                return default
            raise OfficialCheckpointError(
                f"reference config has no '{key}' (hyper_parameters of an ST-P3 "
                "checkpoint hold its whole config)"
            )
        node = node[part]
    return node


def _floats(n: int) -> Callable:
    def conv(v, key):
        try:
            out = [float(x) for x in (eval_tuple(v) if isinstance(v, str) else v)]
        except (TypeError, ValueError):
            out = None
        if out is None or len(out) != n:
            raise OfficialCheckpointError(f"reference config '{key}' = {v!r}: expected {n} numbers")
        return out

    return conv


def eval_tuple(text: str):
    """'(224, 480)' -> (224, 480): yacs keeps tuples written in YAML as strings until merged."""
    import ast

    return ast.literal_eval(text)


def _ints(n: int) -> Callable:
    conv_f = _floats(n)

    def conv(v, key):
        out = conv_f(v, key)
        if any(x != int(x) for x in out):
            raise OfficialCheckpointError(f"reference config '{key}' = {v!r}: expected {n} integers")
        return [int(x) for x in out]

    return conv


def _num(kind) -> Callable:
    def conv(v, key):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and int(v) != v):
            raise OfficialCheckpointError(f"reference config '{key}' = {v!r}: expected a number")
        return kind(v)

    return conv


def _bool(v, key):
    if not isinstance(v, bool):
        raise OfficialCheckpointError(f"reference config '{key}' = {v!r}: expected true / false")
    return v


def _encoder_name(v, key):
    # the reference builds efficientnet_pytorch's 'efficientnet-b0' or 'efficientnet-b4' only (models/encoder.py)
    if v not in ("efficientnet-b0", "efficientnet-b4"):
        raise OfficialCheckpointError(
            f"reference config '{key}' = {v!r}: the reference builds efficientnet-b0 or efficientnet-b4 only"
        )
    return v.replace("-", "_")


def _cameras(v, key):
    names = list(v)
    unknown = [c for c in names if c not in CAMERAS]
    if unknown or names != [c for c in CAMERAS if c in names]:
        raise OfficialCheckpointError(
            f"reference config '{key}' = {names}: this toolkit reads nuScenes cameras in the order {CAMERAS}"
        )
    return names


def _distribution(v, key):
    kinds = {"GAUSSIAN": "gaussian", "BERNOULLI": "bernoulli"}
    if v not in kinds:
        raise OfficialCheckpointError(
            f"reference config '{key}' = {v!r}: only GAUSSIAN and BERNOULLI have an equivalent here"
        )
    return kinds[v]


def _precision(v, key):
    if v not in (16, 32, "16", "32"):
        raise OfficialCheckpointError(f"reference config '{key}' = {v!r}: expected 16 or 32")
    return str(int(v))  # optim.precision: "16" (mixed precision) | "32"


def _hdmap_layers(v, key):
    return [str(x) for x in v]


# reference key -> (our dotted key(s), converter). Network-shaping keys and those with the same meaning here.
_TRANSLATED: list[tuple[str, tuple[str, ...], Callable]] = [
    ("LIFT.X_BOUND", ("bev.x_bound",), _floats(3)),
    ("LIFT.Y_BOUND", ("bev.y_bound",), _floats(3)),
    ("LIFT.Z_BOUND", ("bev.z_bound",), _floats(3)),
    ("LIFT.D_BOUND", ("lift.d_bound",), _floats(3)),
    ("LIFT.DISCOUNT", ("model.temporal.accumulation_alpha",), _num(float)),
    ("LIFT.GT_DEPTH", ("depth.enabled",), _bool),
    ("IMAGE.NAMES", ("image.cameras",), _cameras),
    ("IMAGE.FINAL_DIM", ("image.final_dim",), _ints(2)),
    ("IMAGE.RESIZE_SCALE", ("image.resize_scale",), _num(float)),
    ("IMAGE.TOP_CROP", ("image.top_crop",), _num(int)),
    ("EGO.WIDTH", ("ego.width",), _num(float)),
    ("EGO.HEIGHT", ("ego.length",), _num(float)),  # the reference calls the length HEIGHT
    ("TIME_RECEPTIVE_FIELD", ("time.receptive_field",), _num(int)),
    ("N_FUTURE_FRAMES", ("time.n_future",), _num(int)),
    ("MODEL.ENCODER.NAME", ("model.encoder.name",), _encoder_name),
    ("MODEL.ENCODER.DOWNSAMPLE", ("model.encoder.downsample",), _num(int)),
    ("MODEL.ENCODER.OUT_CHANNELS", ("model.encoder.out_channels",), _num(int)),
    ("MODEL.TEMPORAL_MODEL.START_OUT_CHANNELS", ("model.temporal.start_out_channels",), _num(int)),
    ("MODEL.TEMPORAL_MODEL.PYRAMID_POOLING", ("model.temporal.pyramid_pooling",), _bool),
    ("MODEL.DISTRIBUTION.LATENT_DIM", ("model.distribution.latent_dim",), _num(int)),
    ("MODEL.DISTRIBUTION.MIN_LOG_SIGMA", ("model.distribution.min_log_sigma",), _num(float)),
    ("MODEL.DISTRIBUTION.MAX_LOG_SIGMA", ("model.distribution.max_log_sigma",), _num(float)),
    ("PROBABILISTIC.METHOD", ("model.distribution.kind",), _distribution),
    ("SEMANTIC_SEG.VEHICLE.WEIGHTS", ("semantic.vehicle_weights",), _floats(2)),
    ("SEMANTIC_SEG.VEHICLE.TOP_K_RATIO", ("semantic.top_k_ratio",), _num(float)),
    ("SEMANTIC_SEG.PEDESTRIAN.WEIGHTS", ("semantic.pedestrian_weights",), _floats(2)),
    ("SEMANTIC_SEG.PEDESTRIAN.ENABLED", ("semantic.use_pedestrian",), _bool),
    ("SEMANTIC_SEG.HDMAP.ELEMENTS", ("data.hdmap_layers",), _hdmap_layers),
    ("FUTURE_DISCOUNT", ("semantic.future_discount",), _num(float)),
    ("PLANNING.GRU_STATE_SIZE", ("planning.gru_hidden",), _num(int)),
    ("PLANNING.SAMPLE_NUM", ("planning.n_samples",), _num(int)),
    ("COST_FUNCTION.SAFETY", ("planning.cell_cost.safety",), _num(float)),
    ("COST_FUNCTION.LAMBDA", ("planning.cell_cost.safety_lambda",), _num(float)),
    ("COST_FUNCTION.HEADWAY", ("planning.cell_cost.headway",), _num(float)),
    ("COST_FUNCTION.LRDIVIDER", ("planning.cell_cost.lane",), _num(float)),
    ("COST_FUNCTION.COMFORT", ("planning.cell_cost.comfort",), _num(float)),
    ("COST_FUNCTION.PROGRESS", ("planning.cell_cost.progress",), _num(float)),
    ("COST_FUNCTION.VOLUME", ("planning.cell_cost.learned",), _num(float)),
    ("MODEL.FUTURE_PRED.N_GRU_BLOCKS", ("model.prediction.spatial_gru_blocks",), _num(int)),
    ("MODEL.FUTURE_PRED.N_RES_LAYERS", ("model.prediction.res_layers",), _num(int)),
    ("MODEL.BN_MOMENTUM", ("model.bn_momentum",), _num(float)),
    ("DATASET.FILTER_INVISIBLE_VEHICLES", ("data.filter_invisible_vehicles",), _bool),
    ("DATASET.IGNORE_INDEX", ("instance.ignore_index",), _num(int)),
    ("OPTIMIZER.LR", ("optim.lr",), _num(float)),
    ("OPTIMIZER.WEIGHT_DECAY", ("optim.weight_decay",), _num(float)),
    ("GRAD_NORM_CLIP", ("optim.grad_clip",), _num(float)),
    ("BATCHSIZE", ("optim.batch_size",), _num(int)),
    ("EPOCHS", ("optim.epochs",), _num(int)),
    ("PRECISION", ("optim.precision",), _precision),
]

# Reference switches for parts our network always has (or never has): the value it must hold, and why.
_FIXED: list[tuple[str, Any, str]] = [
    (
        "DATASET.NAME",
        "nuscenes",
        "only nuScenes checkpoints can be imported (the CARLA model sees other cameras and images)",
    ),
    ("IMAGE.ORIGINAL_HEIGHT", 900, "nuScenes images are 900 x 1600"),
    ("IMAGE.ORIGINAL_WIDTH", 1600, "nuScenes images are 900 x 1600"),
    ("MODEL.ENCODER.USE_DEPTH_DISTRIBUTION", True, "the network always lifts with a depth distribution"),
    ("MODEL.TEMPORAL_MODEL.NAME", "temporal_block", "the network always has the temporal block model"),
    ("MODEL.TEMPORAL_MODEL.EXTRA_IN_CHANNELS", 0, "the temporal blocks take no extra input channels"),
    (
        "MODEL.TEMPORAL_MODEL.INBETWEEN_LAYERS",
        0,
        "the temporal model has no spatial layers between its blocks",
    ),
    ("MODEL.TEMPORAL_MODEL.INPUT_EGOPOSE", True, "the network always appends the 6-DoF egomotion"),
    ("MODEL.FUTURE_PRED.MIXTURE", True, "the predictor mixes the sample as the reference's default does"),
    ("PLANNING.COMMAND", ["LEFT", "FORWARD", "RIGHT"], "commands are LEFT / FORWARD / RIGHT"),
]

# Reference keys that steer only its training run or its tooling: not translated, listed in the output.
_IGNORED_PREFIXES = (
    "LOG_DIR",
    "TAG",
    "GPUS",
    "N_WORKERS",
    "VIS_INTERVAL",
    "LOGGING_INTERVAL",
    "PRETRAINED",
    "DATASET.DATAROOT",
    "DATASET.VERSION",
    "DATASET.MAP_FOLDER",
    "DATASET.SAVE_DIR",
    "MODEL.DECODER",
    "SEMANTIC_SEG.VEHICLE.USE_TOP_K",
    "SEMANTIC_SEG.PEDESTRIAN.USE_TOP_K",
    "SEMANTIC_SEG.PEDESTRIAN.TOP_K_RATIO",
    "SEMANTIC_SEG.HDMAP.WEIGHTS",
    "SEMANTIC_SEG.HDMAP.TRAIN_WEIGHT",
    "SEMANTIC_SEG.HDMAP.USE_TOP_K",
    "SEMANTIC_SEG.HDMAP.TOP_K_RATIO",
)

# Reference switches of decoder heads -> the heads of ours (model.decoder.heads) they build (its models/decoder.py
# builds the cost-volume head only when planning).
_HEAD_SWITCHES = [
    ("SEMANTIC_SEG.PEDESTRIAN.ENABLED", ("pedestrian",)),
    ("SEMANTIC_SEG.HDMAP.ENABLED", ("hdmap",)),
    ("INSTANCE_SEG.ENABLED", ("instance_center", "instance_offset")),
    ("INSTANCE_FLOW.ENABLED", ("instance_flow",)),
    ("PLANNING.ENABLED", ("costvolume",)),
]


def _flat_keys(hp: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in hp.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out += _flat_keys(v, key + ".")
        else:
            out.append(key)
    return out


def _set(data: dict, key: str, value) -> None:
    node = data
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[p]
    if parts[-1] not in node:
        raise KeyError(key)
    node[parts[-1]] = value


def _has(data: dict, key: str) -> bool:
    node = data
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return True


def reference_stage(hp: dict) -> str:
    """Our stage of a reference config: planning when PLANNING.ENABLED, prediction when it predicts frames."""
    if _get(hp, "PLANNING.ENABLED"):
        return "planning"
    return "prediction" if _num(int)(_get(hp, "N_FUTURE_FRAMES"), "N_FUTURE_FRAMES") > 0 else "perception"


def translate_config(hp: dict, base: str = DEFAULT_CONFIG) -> tuple[Config, str, list[str]]:
    """Reference config (hyper_parameters, nested dict) -> (our Config on top of preset ``base``, stage,
    reference keys ignored). Any key that has no equivalent and no neutral value is an OfficialCheckpointError
    naming it."""
    missing = [k for k in _SIGNATURE if _get(hp, k, None) is None]
    if missing:
        raise OfficialCheckpointError(
            f"not an ST-P3 checkpoint: its config has no '{missing[0]}' (a FIERY or "
            "other Lightning checkpoint?)"
        )
    for key, value, why in _FIXED:
        got = _get(hp, key)
        if isinstance(value, list):
            got = list(got)
        if got != value:
            raise OfficialCheckpointError(
                f"reference config '{key}' = {got!r} cannot be imported: {why} (needs {value!r})"
            )
    data = config_to_dict(load_config(base))
    stage = reference_stage(hp)
    for ref_key, ours, conv in _TRANSLATED:
        value = conv(_get(hp, ref_key), ref_key)
        for key in ours:
            try:
                _set(data, key, value)
            except KeyError:
                raise OfficialCheckpointError(
                    f"reference config '{ref_key}' has no equivalent in config '{base}' (no key '{key}')"
                ) from None
    heads = ["segmentation"]
    for ref_key, names in _HEAD_SWITCHES:
        if _bool(_get(hp, ref_key), ref_key):
            heads += names
    if _has(data, "model.decoder.heads"):
        data["model"]["decoder"]["heads"] = heads
    elif len(heads) < 1 + sum(len(n) for _, n in _HEAD_SWITCHES):
        off = next(k for k, n in _HEAD_SWITCHES if n[0] not in heads)
        raise OfficialCheckpointError(
            f"reference config '{off}' is false: config '{base}' always builds that "
            "head (no 'model.decoder.heads')"
        )
    if not _bool(_get(hp, "PROBABILISTIC.ENABLED"), "PROBABILISTIC.ENABLED") and stage != "perception":
        raise OfficialCheckpointError(
            "reference config 'PROBABILISTIC.ENABLED' is false: the network always "
            "samples its future from the present distribution"
        )
    # the weights come from the checkpoint: building the network must not fetch ImageNet weights first
    if _has(data, "model.encoder.pretrained"):
        data["model"]["encoder"]["pretrained"] = False
    if _has(data, "model.encoder.weights"):
        data["model"]["encoder"]["weights"] = ""
    if stage == "planning":  # the reference plans over its N_FUTURE_FRAMES
        data["planning"]["horizon"] = data["time"]["n_future"]
    handled = (
        {k for k, _, _ in _TRANSLATED}
        | {k for k, _, _ in _FIXED}
        | {k for k, _ in _HEAD_SWITCHES}
        | {"PROBABILISTIC.ENABLED"}
    )
    ignored, unknown = [], []
    for key in _flat_keys(hp):
        if key in handled:
            continue
        if key.startswith(_IGNORED_PREFIXES):
            ignored.append(key)
        else:
            unknown.append(key)
    if unknown:
        raise OfficialCheckpointError(
            f"reference config key '{unknown[0]}' is not an ST-P3 setting this importer "
            f"knows ({len(unknown)} such keys); a checkpoint of another version?"
        )
    try:
        cfg = config_from_dict(data)
    except ConfigError as e:
        raise OfficialCheckpointError(
            f"the reference config does not make a valid config here: {e}"
        ) from None
    return cfg, stage, ignored


def config_to_reference(cfg: Config, stage: str) -> dict:
    """Inverse of :func:`translate_config` for the translated keys: a reference config dict (nested, as
    ``hyper_parameters``) whose translation is ``cfg``; the ignored keys get the reference's defaults."""
    hp: dict = {}

    def put(key, value):
        node = hp
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value

    data = config_to_dict(cfg)

    def ours(key):
        node = data
        for p in key.split("."):
            node = node[p]
        return node

    for key, value, _ in _FIXED:
        put(key, list(value) if isinstance(value, list) else value)
    for ref_key, keys, _conv in _TRANSLATED:
        v = ours(keys[0])
        if ref_key == "MODEL.ENCODER.NAME":
            v = v.replace("_", "-")
        elif ref_key == "PROBABILISTIC.METHOD":
            v = v.upper()
        elif ref_key == "PRECISION":
            v = 16 if v == "16" else 32  # bf16 has no Lightning 1.x equivalent: written as 32
        elif ref_key == "IMAGE.FINAL_DIM":
            v = tuple(v)
        put(ref_key, v)
    heads = data["model"]["decoder"].get("heads")
    for ref_key, names in _HEAD_SWITCHES:
        put(ref_key, heads is None or names[0] in heads)
    put("PROBABILISTIC.ENABLED", True)
    put("PLANNING.ENABLED", stage == "planning")
    if stage == "perception":
        put("N_FUTURE_FRAMES", 0)
    elif stage == "planning":
        put("N_FUTURE_FRAMES", cfg.future_frames(True))
    for key, value in (
        ("LOG_DIR", "tensorboard_logs"),
        ("TAG", "default"),
        ("GPUS", [0]),
        ("N_WORKERS", 5),
        ("VIS_INTERVAL", 5000),
        ("LOGGING_INTERVAL", 500),
        ("PRETRAINED.LOAD_WEIGHTS", False),
        ("PRETRAINED.PATH", ""),
        ("DATASET.DATAROOT", "/data/Nuscenes"),
        ("DATASET.VERSION", "trainval"),
        ("DATASET.MAP_FOLDER", "/data/Nuscenes"),
        ("DATASET.SAVE_DIR", "datas"),
        ("SEMANTIC_SEG.VEHICLE.USE_TOP_K", True),
        ("SEMANTIC_SEG.PEDESTRIAN.USE_TOP_K", True),
        ("SEMANTIC_SEG.PEDESTRIAN.TOP_K_RATIO", 0.25),
        ("SEMANTIC_SEG.HDMAP.WEIGHTS", [[1.0, 5.0], [1.0, 1.0]]),
        ("SEMANTIC_SEG.HDMAP.TRAIN_WEIGHT", [1, 1]),
        ("SEMANTIC_SEG.HDMAP.USE_TOP_K", [True, False]),
        ("SEMANTIC_SEG.HDMAP.TOP_K_RATIO", [0.25, 0.25]),
    ):
        put(key, value)
    hp.setdefault("MODEL", {})["DECODER"] = {}
    return hp


# ---------------------------------------------------------------------------------------------- import


def _is_trainer_weight(name: str) -> bool:
    """The reference's TrainingModule adds its learned loss weights to the network as top-level parameters
    (segmentation_weight, pedestrian_weight, hdmap_weight, depths_weight, centerness_weight, offset_weight,
    flow_weight, planning_weight): they belong to its loss, not to the network."""
    return "." not in name and name.endswith("_weight")


def network_state(ckpt: dict, source: str) -> dict[str, torch.Tensor]:
    """The reference network's tensors: ``state_dict`` entries under ``model.``, prefix stripped, without the
    trainer's loss weights."""
    state = ckpt["state_dict"]
    net = {
        k[len("model.") :]: v
        for k, v in state.items()
        if isinstance(k, str) and k.startswith("model.") and not _is_trainer_weight(k[len("model.") :])
    }
    if not net:
        raise OfficialCheckpointError(
            f"{source}: its state_dict has no tensor under 'model.' (e.g. "
            f"'{next(iter(state), '')}'); not a checkpoint of the reference's "
            "TrainingModule"
        )
    bad = [k for k, v in net.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise OfficialCheckpointError(f"{source}: state_dict entry 'model.{bad[0]}' is not a tensor")
    return net


def convert(ckpt: dict, source: str, base: str = DEFAULT_CONFIG) -> dict:
    """A read reference checkpoint -> our checkpoint payload (dict of tensors and plain data).

    The mapped tensors are loaded strictly into a freshly built network of the translated config, so a missing
    tensor, a left-over tensor or a wrong shape is an error here, before anything is written.
    """
    cfg, stage, ignored = translate_config(ckpt["hyper_parameters"], base)
    ref_state = network_state(ckpt, source)
    from stp3.builders import build_model
    from stp3.checkpoint import load_model_state
    from stp3.compat.mapping import reference_to_ours

    try:
        state = reference_to_ours(ref_state, cfg, stage)
    except (UserError, KeyError, ValueError, RuntimeError) as e:
        msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise OfficialCheckpointError(f"{source}: its tensors do not map onto this network ({msg})") from None
    torch.manual_seed(0)  # the parts a perception checkpoint lacks (unused, frozen) get a reproducible init
    model = build_model(cfg, stage)
    # perception: the reference has no distribution / predictor; ours has them, frozen and unused
    unused = ("distribution.", "predictor.") if stage == "perception" else ()
    try:
        missing, _ = load_model_state(model, state, strict=not unused, source=source)
    except UserError as e:
        raise OfficialCheckpointError(
            f"{e} (tensors of the reference mapped by stp3.compat.mapping)"
        ) from None
    if unused:
        bad = [k for k in missing if not k.startswith(unused)] + [
            k for k in state if k not in model.state_dict()
        ]
        if bad:
            raise OfficialCheckpointError(
                f"{source}: tensor '{bad[0]}' of this network is not set by the reference's ({len(bad)} such)"
            )
    return {
        "model": {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()},
        "config": config_to_dict(cfg),
        "stage": stage,
        "step": int(ckpt.get("global_step", 0) or 0),
        "epoch": int(ckpt.get("epoch", 0) or 0),
        "imported_from": {
            "format": "OpenDriveLab/ST-P3 (PyTorch Lightning)",
            "pytorch_lightning_version": str(ckpt.get("pytorch-lightning_version", "")),
            "ignored_keys": ignored,
            "base_config": base,
            # the reference trainer's learned loss weights, for the record (our loss has its own)
            "loss_weights": {
                k[len("model.") :]: float(v)
                for k, v in ckpt["state_dict"].items()
                if isinstance(k, str)
                and k.startswith("model.")
                and _is_trainer_weight(k[6:])
                and isinstance(v, torch.Tensor)
                and v.numel() == 1
            },
        },
    }


def import_checkpoint(src: str | Path, out: str | Path, base: str = DEFAULT_CONFIG) -> dict:
    """``stp3 import-checkpoint``: read ``src`` safely, convert, write ``out`` atomically. Returns a summary dict
    (stage, n_tensors, preset, ignored_keys, out). Nothing is written when anything fails."""
    from stp3.checkpoint import save_checkpoint

    src, out = Path(src), Path(out)
    if out.exists() and out.resolve() == src.resolve():
        raise OfficialCheckpointError(f"--out {out} is the input file; choose another name")
    ckpt = read_reference_checkpoint(src)
    payload = convert(ckpt, str(src), base)
    payload["imported_from"]["sha256"] = file_sha256(src)
    payload["imported_from"]["path"] = str(src)
    check_writable(out.parent, "--out folder")
    save_checkpoint(out, payload)
    return {
        "out": str(out),
        "stage": payload["stage"],
        "n_tensors": len(payload["model"]),
        "preset": base,
        "ignored_keys": payload["imported_from"]["ignored_keys"],
    }


def write_reference_checkpoint(
    path: str | Path,
    ref_state: dict[str, torch.Tensor],
    hp: dict,
    hparams_class: Optional[type] = None,
    callback_class: Optional[type] = None,
) -> None:
    """Write a checkpoint laid out as Lightning 1.2 writes the reference's (for tests and benchmarks/parity.py).

    ref_state: the reference network's tensors without the ``model.`` prefix; hp: its config dict. With
    ``hparams_class`` (a dict subclass) the config is stored as that class; with ``callback_class`` the
    ``callbacks`` entry is keyed by it, as Lightning 1.x does.
    """
    payload = {
        "epoch": 19,
        "global_step": 1000,
        "pytorch-lightning_version": "1.2.5",
        "callbacks": {
            callback_class: {
                "monitor": None,
                "best_model_score": None,
                "best_model_path": "",
                "current_score": None,
                "dirpath": ".",
            }
        }
        if callback_class
        else {},
        "optimizer_states": [],
        "lr_schedulers": [],
        "state_dict": collections.OrderedDict((f"model.{k}", v) for k, v in ref_state.items()),
        "hparams_name": "hparams",
        "hyper_parameters": hparams_class(hp) if hparams_class else hp,
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    Path(path).write_bytes(buf.getvalue())


__all__ = [
    "ConfigDict",
    "OfficialCheckpointError",
    "RestrictedUnpickler",
    "config_to_reference",
    "convert",
    "import_checkpoint",
    "read_reference_checkpoint",
    "reference_stage",
    "translate_config",
    "write_reference_checkpoint",
]
