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
called except the allow-listed functions. numpy values are rebuilt by this module, never by numpy's unpickling: a
dtype from a fixed set of plain number types whose state is exactly what numpy writes, an array from plain bytes
of exactly its size. Budgets bound what a pickle may build: its record size, the operations it executes, and the
size and depth of the result when read as a tree (a list shared level after level expands exponentially), each
failing with one line.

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
import zipfile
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


# ---------------------------------------------------------------------------------------------- budgets

# What one pickle may build. A Lightning checkpoint's pickle holds the config, the callbacks and a few thousand
# tensor records (the tensor data are separate records of the zip file), so these are far above any real one and
# far below what would exhaust the machine.
PICKLE_BYTES_LIMIT = 256 << 20  # the pickle record (data.pkl) of a zip checkpoint
PICKLE_OPS_LIMIT = 5_000_000  # opcodes one pickle may execute (each builds at most one object)


class RefusedPickle(pickle.UnpicklingError):
    """The pickle asks for something the restricted unpickler does not build; the message says what."""


class RefusedGlobal(RefusedPickle):
    """The pickle names a global outside the allow-list."""

    def __init__(self, module: str, name: str):
        super().__init__(
            f"the pickle asks for '{module}.{name}', which is neither a tensor, a plain container nor a known "
            "config class (code inside a checkpoint is never run)"
        )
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


# ---------------------------------------------------------------------------------------------- numpy

# numpy is never asked to build anything from the pickle's own description of memory: ``numpy.dtype`` and
# ``_reconstruct`` return the inert records below, and an array is made only from plain bytes and a dtype of this
# fixed set, after checking that the bytes are exactly shape x item size. (numpy's own unpickling would accept a
# dtype whose flags a BUILD rewrote, e.g. to say that plain bytes hold object pointers.)
_DTYPE_CODES = ("b1", "i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f2", "f4", "f8", "c8", "c16")


class _PickledDtype:
    """What a pickle's ``numpy.dtype(code, align, copy)`` + BUILD(state) asked for; :meth:`dtype` vets it."""

    def __init__(self, code, *flags):
        self.code, self.flags, self.state = code, flags, None

    def __setstate__(self, state):
        self.state = state

    def dtype(self) -> np.dtype:
        """The numpy dtype, when the code is one of the fixed set and the state is exactly what numpy writes for
        it (byte order aside); otherwise RefusedPickle."""
        if self.code not in _DTYPE_CODES or self.flags not in ((), (False,), (False, True)):
            raise RefusedPickle(
                f"the pickle asks for numpy dtype {self.code!r}; only plain numbers are read "
                f"({', '.join(_DTYPE_CODES)})"
            )
        base = np.dtype(self.code)
        if self.state is None:
            return base
        for order in ("<", ">"):
            d = base.newbyteorder(order)
            if self.state == d.__reduce__()[2]:
                return d
        raise RefusedPickle(
            f"the pickle restores numpy dtype {self.code!r} with the state {str(self.state)[:80]}, which numpy "
            "never writes for it (rewritten flags or fields)"
        )


def _np_dtype(code, *flags):
    return _PickledDtype(code, *flags)


class _PickledArray:
    """What a pickle's ``_reconstruct(ndarray, ...)`` + BUILD(state) asked for; :meth:`array` makes the array."""

    def __init__(self):
        self.array_state = None

    def __setstate__(self, state):
        # (version, shape, dtype, is_fortran, raw bytes); pickles of old numpy leave the version out
        if isinstance(state, tuple) and len(state) == 5:
            state = state[1:]
        if not (isinstance(state, tuple) and len(state) == 4):
            raise RefusedPickle("the pickle restores a numpy array from a state numpy never writes")
        shape, dtype, fortran, raw = state
        if not isinstance(dtype, _PickledDtype):
            raise RefusedPickle("the pickle restores a numpy array without a numpy dtype")
        dt = dtype.dtype()
        if not (
            isinstance(shape, tuple)
            and all(type(s) is int and s >= 0 for s in shape)
            and isinstance(fortran, bool)
        ):
            raise RefusedPickle(f"the pickle restores a numpy array of shape {str(shape)[:60]}")
        if not isinstance(raw, bytes):  # object arrays store a list of objects here
            raise RefusedPickle(
                f"the pickle restores a numpy array from a {type(raw).__name__}, not from plain bytes"
            )
        n = 1
        for s in shape:
            n *= s
        if n * dt.itemsize != len(raw):
            raise RefusedPickle(
                f"the pickle restores a numpy array of shape {shape} ({dt}) from {len(raw)} bytes, not "
                f"{n * dt.itemsize}"
            )
        self.array_state = (shape, dt, fortran, raw)

    def array(self) -> np.ndarray:
        if self.array_state is None:
            raise RefusedPickle("the pickle leaves a numpy array without its data")
        shape, dt, fortran, raw = self.array_state
        # a copy: the array owns its memory, nothing points into the pickle's bytes
        return np.frombuffer(raw, dtype=dt).reshape(shape, order="F" if fortran else "C").copy()


_NDARRAY = _name_only("numpy.ndarray")


def _np_reconstruct(subtype, shape, dtype):
    """numpy's array unpickling entry point, for plain ndarrays only: an inert record until BUILD gives it data."""
    if subtype is not _NDARRAY:
        raise RefusedGlobal("numpy.core.multiarray", f"_reconstruct({getattr(subtype, '__name__', subtype)})")
    return _PickledArray()


def _np_scalar(dtype, data=None):
    """numpy scalar from (dtype, bytes) of a vetted dtype; object dtypes would unpickle nested objects: refused."""
    if not isinstance(dtype, _PickledDtype):
        raise RefusedGlobal("numpy.core.multiarray", "scalar(not a numpy dtype)")
    dt = dtype.dtype()
    if data is None:
        return dt.type()
    if not isinstance(data, bytes) or len(data) != dt.itemsize:
        raise RefusedPickle(
            f"the pickle restores a numpy {dt} scalar from something other than {dt.itemsize} bytes"
        )
    return np.frombuffer(data, dtype=dt, count=1)[0].copy()


# ---------------------------------------------------------------------------------------------- allow-list


def _reconstructor(cls, base, state):
    """copyreg._reconstructor for protocol 0/1 pickles of the config stand-in only."""
    if cls is not ConfigDict or base not in (dict, object):
        raise RefusedGlobal("copyreg", f"_reconstructor({getattr(cls, '__name__', cls)})")
    obj = ConfigDict()
    if state:
        obj.update(state)
    return obj


_TEXT_ENCODINGS = {"latin1", "latin-1", "utf-8", "utf8", "ascii"}


def _codecs_encode(text, encoding="utf-8", errors="strict"):
    """Protocol-2 pickles store bytes as _codecs.encode(str, 'latin1'); strings in, bytes out, nothing else."""
    if not isinstance(text, str) or encoding not in _TEXT_ENCODINGS or errors != "strict":
        raise RefusedGlobal("_codecs", "encode(non-string or other encoding)")
    return text.encode(encoding, errors)


def _empty_bytes(*args):
    """Protocol-2 pickles write b"" as builtins.bytes() (an empty numpy array's data); nothing else."""
    if args:
        raise RefusedGlobal("builtins", "bytes(...)")
    return b""


def _ints(seq) -> bool:
    return isinstance(seq, (tuple, list)) and all(type(s) is int for s in seq)


def _tensor_rebuild(name: str, fn: Callable, hooks_at: int) -> Callable:
    """torch._utils' rebuild function ``fn``, called only with a storage from the file, integer sizes / strides and
    no backward hooks (a hook would be a callable taken from the file). torch checks the offset, sizes and strides
    against the storage's length."""

    def rebuild(*args):
        if name == "_rebuild_parameter":
            if not isinstance(args[0], torch.Tensor):
                raise RefusedGlobal("torch._utils", f"{name}(not a tensor)")
        else:
            storage, offset, size, stride = (list(args) + [None] * 4)[:4]
            if not (
                isinstance(storage, torch.storage.TypedStorage)
                and type(offset) is int
                and _ints(size)
                and _ints(stride)
            ):
                raise RefusedGlobal("torch._utils", f"{name}(not a storage, offset, sizes and strides)")
        hooks = args[hooks_at] if len(args) > hooks_at else None
        if hooks:
            raise RefusedGlobal("torch._utils", f"{name}(with backward hooks)")
        return fn(*args)

    return rebuild


def _sized(ctor: Callable) -> Callable:
    """A container constructor that takes only containers the pickle built itself (their size bounded by it)."""

    def build(*args):
        if any(not isinstance(a, (tuple, list, dict, set, frozenset, bytes, str, int, float)) for a in args):
            raise RefusedGlobal(
                getattr(ctor, "__module__", "builtins") or "builtins", f"{ctor.__name__}(...)"
            )
        return ctor(*args)

    build.__name__ = ctor.__name__
    return build


def _allowed_globals() -> dict[str, Any]:
    u = torch._utils
    allowed: dict[str, Any] = {
        "_codecs.encode": _codecs_encode,
        "builtins.bytes": _empty_bytes,
        "collections.OrderedDict": collections.OrderedDict,
        "builtins.set": _sized(set),
        "builtins.frozenset": _sized(frozenset),
        "builtins.complex": complex,
        "builtins.slice": slice,
        "copyreg._reconstructor": _reconstructor,
        "torch.Size": _sized(torch.Size),
        "torch.device": torch.device,
        "numpy.dtype": _np_dtype,
        "numpy.ndarray": _NDARRAY,
    }
    for name, hooks_at in (
        ("_rebuild_tensor", 99),
        ("_rebuild_tensor_v2", 5),
        ("_rebuild_tensor_v3", 5),
        ("_rebuild_parameter", 2),
    ):
        if hasattr(u, name):
            allowed[f"torch._utils.{name}"] = _tensor_rebuild(name, getattr(u, name), hooks_at)
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[f"{mod}._reconstruct"] = _np_reconstruct
        allowed[f"{mod}.scalar"] = _np_scalar
    for name in dir(torch):  # dtypes are pickled as globals (torch.float32)
        if isinstance(getattr(torch, name, None), torch.dtype):
            allowed[f"torch.{name}"] = getattr(torch, name)
    # numpy's scalar types and dtype classes may be *named* (a config holding np.float32): inert names, never
    # called (np.float32(x) builds arrays from whatever x is)
    for name in dir(np):
        obj = getattr(np, name, None)
        if isinstance(obj, type) and issubclass(obj, np.generic):
            allowed[f"numpy.{name}"] = _name_only(f"numpy.{name}")
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        for name in dir(dtypes):
            obj = getattr(dtypes, name)
            if isinstance(obj, type) and issubclass(obj, np.dtype):
                allowed[f"numpy.dtypes.{name}"] = _name_only(f"numpy.dtypes.{name}")
    return allowed


_ALLOWED: Optional[dict[str, Any]] = None


def _counted(op: Callable) -> Callable:
    def run(self):
        self.ops += 1
        if self.ops > PICKLE_OPS_LIMIT:
            raise RefusedPickle(
                f"the pickle executes more than {PICKLE_OPS_LIMIT:,} operations (a real checkpoint's needs "
                "far fewer)"
            )
        op(self)

    return run


def _load_build(self) -> None:
    """BUILD (restore an object's state) only on the stand-ins and on OrderedDicts (state dicts carry their
    ``_metadata`` attribute that way); setting attributes on anything else could alter allowed functions."""
    state = self.stack.pop()
    inst = self.stack[-1]
    if isinstance(inst, (ConfigDict, _PickledDtype, _PickledArray)):
        inst.__setstate__(state)
    elif (
        type(inst) is collections.OrderedDict
        and isinstance(state, dict)
        and all(isinstance(k, str) and not k.startswith("__") for k in state)
    ):
        inst.__dict__.update(state)
    else:
        raise RefusedPickle(f"the pickle restores the state of a {type(inst).__name__}, which is never done")


class RestrictedUnpickler(pickle._Unpickler):
    """Python's own unpickler whose ``find_class`` (the only way a pickle reaches code) serves the allow-list only,
    whose BUILD acts on the stand-ins only, and which counts the operations it executes (PICKLE_OPS_LIMIT).

    The pure-Python implementation, because the C one offers no hook per opcode; a Lightning checkpoint's pickle is
    small (tensor data are not in it), so the speed does not matter. Storage classes never reach ``find_class``:
    torch.load's wrapper answers names containing 'Storage' itself (a dtype tag).
    """

    dispatch = {code: _counted(op) for code, op in pickle._Unpickler.dispatch.items()}
    dispatch[pickle.BUILD[0]] = _counted(_load_build)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.ops = 0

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
    """The loaded object with the stand-ins turned into dicts / qualified names / numpy values (recursively; the
    caller has bounded its size and depth, stp3.checkpoint.expansion_problem)."""
    if isinstance(x, dict):
        return {_plain_key(k): _plain(v) for k, v in x.items()}
    if isinstance(x, type) and issubclass(x, _ClassName):
        return x.qualified_name
    if isinstance(x, _PickledArray):
        return x.array()
    if isinstance(x, _PickledDtype):
        return x.dtype()
    if isinstance(x, list):
        return [_plain(v) for v in x]
    if isinstance(x, tuple):
        return tuple(_plain(v) for v in x)
    if isinstance(x, (set, frozenset)):
        return type(x)(_plain_key(v) for v in x)
    return x


def _plain_key(k):
    if isinstance(k, (type, _PickledDtype, tuple)):
        return _plain(k)
    if isinstance(k, _PickledArray):
        raise RefusedPickle("the pickle uses a numpy array as a dict key")
    return k


def _zip_problem(path: Path) -> Optional[str]:
    """Why the zip file's records are refused before torch reads them (None: they are not): the pickle record
    over PICKLE_BYTES_LIMIT, or records that unpack to more than the file holds (torch writes them
    uncompressed, so a record larger than the file is a compressed one that would unpack a bomb)."""
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return None  # torch.load names the damage
    size = path.stat().st_size
    for info in infos:
        if info.filename.endswith("data.pkl") and info.file_size > PICKLE_BYTES_LIMIT:
            return f"its pickle record is {info.file_size:,} bytes (at most {PICKLE_BYTES_LIMIT:,} are read)"
    total = sum(i.file_size for i in infos)
    if total > size + (1 << 20):
        return (
            f"its records unpack to {total:,} bytes from a file of {size:,} (torch writes them uncompressed)"
        )
    return None


def read_reference_checkpoint(path: str | Path) -> dict:
    """Read a Lightning checkpoint of the reference without executing pickled code.

    Returns the checkpoint dict with config classes as plain dicts and callback classes as their qualified names.
    Raises OfficialCheckpointError (one line) for a missing / unreadable file, a refused global, or a pickle over
    the budgets (PICKLE_BYTES_LIMIT, PICKLE_OPS_LIMIT, and stp3.checkpoint's size and depth when expanded).
    """
    from stp3.checkpoint import expansion_problem

    path = Path(path)
    if path.is_dir():
        raise OfficialCheckpointError(
            f"{path} is a directory, expected a checkpoint file (the reference's Lightning .ckpt)"
        )
    if not path.is_file():
        raise OfficialCheckpointError(f"checkpoint not found: {path}")
    with open(path, "rb") as f:
        head = f.read(4)
    # torch files are zip archives (torch >= 1.6) or start with a pickle protocol opcode (legacy format)
    if head != b"PK\x03\x04" and not head[:1] == b"\x80":
        raise OfficialCheckpointError(
            f"{path} is not a PyTorch checkpoint (neither a zip archive nor a pickle)"
        )
    problem = _zip_problem(path) if head == b"PK\x03\x04" else None
    if problem:
        raise OfficialCheckpointError(f"{path}: refused to load: {problem}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False, pickle_module=_RestrictedPickleModule)
    except RefusedPickle as e:
        raise OfficialCheckpointError(f"{path}: refused to load: {e}") from None
    except Exception as e:  # not a torch file, truncated zip, bad pickle opcode...
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise OfficialCheckpointError(f"{path} is not a readable PyTorch checkpoint ({msg})") from None
    problem = expansion_problem(obj)
    if problem:
        raise OfficialCheckpointError(f"{path}: refused to load: {problem}")
    if not isinstance(obj, dict):
        raise OfficialCheckpointError(
            f"{path} is not a Lightning checkpoint: it holds a {type(obj).__name__}, "
            "not a dict with 'state_dict' and 'hyper_parameters'"
        )
    try:
        obj = _plain(obj)
    except RefusedPickle as e:
        raise OfficialCheckpointError(f"{path}: refused to load: {e}") from None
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
    """The reference network's tensors (each of its own shape, as stored): ``state_dict`` entries under
    ``model.``, prefix stripped, without the trainer's loss weights. A non-tensor entry or a floating tensor with a
    NaN / Inf value is an OfficialCheckpointError naming it."""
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
    # a NaN or Inf weight makes every output it reaches NaN; evaluation would then score masked, finite numbers
    for k, v in net.items():
        if v.is_floating_point() or v.is_complex():
            finite = torch.isfinite(v)
            if not bool(finite.all()):
                raise OfficialCheckpointError(
                    f"{source}: tensor 'model.{k}' holds {int((~finite).sum())} NaN / Inf values of "
                    f"{v.numel()}; a network with non-finite weights is not imported"
                )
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


def import_checkpoint(
    src: str | Path, out: str | Path, base: str = DEFAULT_CONFIG, force: bool = False
) -> dict:
    """``stp3 import-checkpoint``: read ``src`` safely, convert, write ``out`` atomically. Returns a summary dict
    (stage, n_tensors, preset, ignored_keys, out). Nothing is written when anything fails; an existing ``out`` is
    refused unless ``force`` (then it is replaced atomically, only once the import has succeeded)."""
    from stp3.checkpoint import save_checkpoint

    src, out = Path(src), Path(out)
    if out.exists() and out.resolve() == src.resolve():
        raise OfficialCheckpointError(f"--out {out} is the input file; choose another name")
    if out.is_dir():
        raise OfficialCheckpointError(f"--out {out} is a directory, expected the checkpoint file to write")
    if out.exists() and not force:
        raise OfficialCheckpointError(
            f"--out {out} already exists; pass --force to replace it or choose another name"
        )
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
