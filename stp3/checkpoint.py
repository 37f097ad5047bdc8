"""Checkpoints: the file (save / load), the config inside it, fitting its tensors into a model, and the trained
model of a checkpoint.

A checkpoint is a dict of tensors and plain containers only (loadable with ``torch.load(weights_only=True)``):
``model``, ``loss`` (learnable loss weights), ``optimizer``, ``scaler``, ``step``, ``epoch``, ``batch_in_epoch``,
``nan_skipped``, ``nan_streak``, ``stage``, ``world_size``, ``rng`` (one entry per rank: torch, cuda, numpy,
python states, as :func:`stp3.seeding.rng_state` returns them), ``config`` (``stp3.config.config_to_dict``) and
``finished``. The trainer (stp3.training) writes it; evaluation and inference read it through this module only.
"""

from __future__ import annotations

import copy
import errno
import pickle
import shutil
from pathlib import Path

import torch
from torch import nn

from stp3.builders import build_model
from stp3.config import Config, ConfigError, config_from_dict
from stp3.errors import UserError
from stp3.files import atomic_write

CHECKPOINT_NAME = "last.pt"


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` atomically (stp3.files.atomic_write). It must hold only tensors / plain data.

    A write that fails (full disk, quota, file-size limit) is one UserError naming the disk and the checkpoint;
    the temporary is removed and an existing ``path`` is left as it was."""
    path = Path(path)
    existed = path.is_file()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as tmp:
            torch.save(payload, tmp)
    except OSError as e:
        if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            raise _write_failed(path, payload, existed, e.strerror or str(e), e.errno) from None
        raise UserError(f"cannot write checkpoint {path}: {e.strerror or e}") from None
    except RuntimeError as e:
        # torch's zip writer reports a short write as "[enforce fail at inline_container.cc:N] . unexpected pos"
        # or "PytorchStreamWriter failed writing file ...", without the errno
        text = str(e)
        if "inline_container" in text or "PytorchStreamWriter" in text:
            # "unexpected pos 768 vs 662" says only that fewer bytes reached the file than were written
            reason = "short write" if "enforce fail" in text else text.strip().splitlines()[0]
            raise _write_failed(path, payload, existed, reason, None) from None
        raise
    return path


def _nbytes(x) -> int:
    """Bytes of the tensors in a nested payload (what torch.save needs at least)."""
    if isinstance(x, torch.Tensor):
        return x.numel() * x.element_size()
    if isinstance(x, dict):
        return sum(_nbytes(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return sum(_nbytes(v) for v in x)
    return 0


def _mount_point(path: Path) -> Path:
    """The mount point of the file system holding ``path`` (the longest parent on the same device)."""
    path = path.resolve()
    dev = path.stat().st_dev
    while path != path.parent and path.parent.stat().st_dev == dev:
        path = path.parent
    return path


def _device_of(mount: Path) -> str:
    try:
        for line in Path("/proc/self/mounts").read_text().splitlines():
            fields = line.split()
            if len(fields) > 1 and fields[1] == str(mount):
                return fields[0]
    except OSError:
        pass
    return "?"


def _write_failed(path: Path, payload: dict, existed: bool, reason: str, code: int | None) -> UserError:
    """The one line for a checkpoint write that failed for want of space (worded from the free space)."""
    try:
        mount = _mount_point(path.parent)
        free = shutil.disk_usage(path.parent).free
        where = f"{_device_of(mount)} (mounted at {mount})"
    except OSError:
        mount, free, where = path.parent, None, str(path.parent)
    need = _nbytes(payload)
    kept = f"the previous {path.name} is unchanged" if existed else "nothing was written"
    if code == errno.EDQUOT:
        return UserError(
            f"disk quota exceeded on {where} while writing checkpoint {path}; {kept}; free some space "
            f"and rerun (train: --resume)"
        )
    if code == errno.ENOSPC or (free is not None and free < need + (1 << 20)):
        return UserError(
            f"no space left on {where} while writing checkpoint {path} "
            f"({(free or 0) / 1e6:.1f} MB free, about {need / 1e6:.1f} MB needed); {kept}; free some "
            f"space and rerun (train: --resume)"
        )
    return UserError(
        f"cannot write checkpoint {path}: the write failed ({reason}) although {where} has "
        f"{free / 1e6:.0f} MB free (a file-size limit, `ulimit -f`, or a quota?); {kept}"
    )


def _file_kind(path: Path) -> str:
    """ "zip" (torch's format), "pickle" (torch's legacy format), "empty", "text" or "binary", from its first bytes."""
    with open(path, "rb") as f:
        head = f.read(512)
    if not head:
        return "empty"
    if head.startswith(b"PK\x03\x04"):
        return "zip"
    if head[0] == 0x80:  # pickle protocol >= 2
        return "pickle"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        # a cut multi-byte character at the end of the sniffed block still counts as text
        try:
            text = head[:-3].decode("utf-8")
        except UnicodeDecodeError:
            return "binary"
    return "text" if all(c.isprintable() or c in "\t\r\n" for c in text) else "binary"


# What a checkpoint's containers may expand to when read as a tree (tensors count one each). Ours hold a model and
# an optimizer state of a few thousand tensors and a config of a few hundred values; a pickle whose lists refer to
# one list twice, level after level, is a few hundred bytes and expands exponentially (or forever, when a list holds
# itself) in any code that walks it, such as the config validation.
EXPANDED_LIMIT = 2_000_000
DEPTH_LIMIT = 64


def _children(x) -> list | None:
    """The values a container holds (dict keys too), None for a leaf (tensors, numbers, strings...)."""
    if isinstance(x, dict):
        return [*x.keys(), *x.values()]
    if isinstance(x, (list, tuple, set, frozenset)):
        return list(x)
    return None


def expansion_problem(obj, max_nodes: int = EXPANDED_LIMIT, max_depth: int = DEPTH_LIMIT) -> str | None:
    """Why ``obj`` (a loaded pickle: containers and leaves) may not be walked, or None.

    Counts the values a recursive walk would visit (a container shared by several parents once per parent) without
    walking that way: each container's expanded size is computed once, so the cost is linear in the distinct
    objects however much sharing multiplies them. A container that holds itself (directly or deeper), nesting deeper
    than ``max_depth`` or more than ``max_nodes`` expanded values is refused, in words for an error message."""
    sizes: dict[int, int] = {}  # id -> expanded size of a finished container (all of them stay alive in obj)
    on_path: set[int] = set()
    frames: list[list] = []  # [container, children, next child, expanded size so far, depth]
    total = 0

    def enter(x, depth: int) -> int | None:
        kids = _children(x)
        if kids is None:
            return 1
        if id(x) in sizes:
            return sizes[id(x)]
        if id(x) in on_path:
            raise _Refused("a container holds itself (a self-referencing list or dict)")
        if depth > max_depth:
            raise _Refused(f"containers are nested more than {max_depth} levels deep")
        on_path.add(id(x))
        frames.append([x, kids, 0, 1, depth])
        return None

    def add(n: int) -> None:
        nonlocal total
        if frames:
            frames[-1][3] += n
            grown = frames[-1][3]
        else:
            total += n
            grown = total
        if grown > max_nodes:
            raise _Refused(
                f"its containers expand to more than {max_nodes:,} values when read (containers shared "
                "level after level: a memo bomb)"
            )

    try:
        n = enter(obj, 1)
        if n is not None:
            add(n)
        while frames:
            f = frames[-1]
            if f[2] < len(f[1]):
                child = f[1][f[2]]
                f[2] += 1
                n = enter(child, f[4] + 1)
                if n is not None:
                    add(n)
            else:
                frames.pop()
                on_path.discard(id(f[0]))
                sizes[id(f[0])] = f[3]
                add(f[3])
    except _Refused as e:
        return str(e)
    return None


class _Refused(Exception):
    pass


def load_checkpoint(
    path: str | Path, map_location: str | torch.device = "cpu", check_config: bool = True
) -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)``; any failure is a one-line UserError saying what
    the file is and why it is refused. With ``check_config`` the stored config is validated too (ranges,
    resolvers: stp3.config.config_from_dict), so that a bad one is refused naming the checkpoint and the key."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint not found: {path}")
    kind = _file_kind(path)
    size = path.stat().st_size
    if kind == "empty":
        raise UserError(f"checkpoint {path} is empty (0 bytes), not a PyTorch checkpoint")
    if kind == "text":
        first = path.read_text(errors="replace").strip().splitlines()[:1] or [""]
        raise UserError(
            f"checkpoint {path} is a text file (first line: {first[0][:60]!r}), not a PyTorch "
            f"checkpoint; pass the .pt file written by stp3 train (RUN/checkpoints/last.pt)"
        )
    if kind == "binary":
        raise UserError(
            f"checkpoint {path} is not a PyTorch checkpoint (neither torch's zip format nor a pickle: "
            f"{size} bytes starting {path.read_bytes()[:8].hex(' ')})"
        )
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        reason = " ".join(str(e).split())  # torch's whole reason and warning, on one line
        if "Weights only load failed" in reason:
            raise UserError(
                f"checkpoint {path} is refused: it holds pickled Python objects, which could run code "
                f"when loaded; stp3 checkpoints hold tensors and plain data only (torch.load with "
                f"weights_only=True: {reason})"
            ) from None
        raise UserError(
            f"checkpoint {path} ({kind} file, {size} bytes) is truncated or corrupt: {reason}"
        ) from None
    except Exception as e:  # a cut zip, a damaged record
        reason = " ".join(str(e).split()) or "no message"
        raise UserError(
            f"checkpoint {path} ({'zip' if kind == 'zip' else 'pickle'} file, {size} bytes) is "
            f"truncated or corrupt: torch.load failed with {type(e).__name__}: {reason}"
        ) from None
    # before anything walks it (the config validation, a dict comprehension): a few hundred crafted bytes can
    # expand to billions of values
    problem = expansion_problem(ckpt)
    if problem:
        raise UserError(
            f"checkpoint {path} is refused: {problem}; stp3 checkpoints hold a tree of plain data"
        )
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        what = (
            f"a dict with keys {sorted(map(str, ckpt))[:5]}"
            if isinstance(ckpt, dict)
            else f"a {type(ckpt).__name__}"
        )
        raise UserError(
            f"checkpoint {path} is a PyTorch file but not a stp3 checkpoint ({what}; a stp3 checkpoint "
            f"has 'model' and 'config' entries)"
        )
    if check_config:
        checkpoint_config(ckpt, path)
    return ckpt


def checkpoint_config(ckpt: dict, path: str | Path = "checkpoint") -> Config:
    """The resolved config stored in a checkpoint (one written before ``optim.precision`` replaced
    ``optim.amp`` reads as precision "16" for amp on, "32" for amp off)."""
    data = ckpt["config"]
    optim = data.get("optim") if isinstance(data, dict) else None
    if isinstance(optim, dict) and "amp" in optim:
        optim = {k: v for k, v in optim.items() if k != "amp"} | {"precision": "16" if optim["amp"] else "32"}
        data = data | {"optim": optim}
    try:
        return config_from_dict(data)
    except (ConfigError, ValueError, TypeError) as e:  # ConfigError names the key
        why = " ".join(str(e).split())
        raise UserError(f"checkpoint {path} holds an invalid config: {why}") from None


def load_model_state(model: nn.Module, state: dict, strict: bool, source: str) -> tuple[list[str], list[str]]:
    """Load a state dict; a tensor whose shape does not match the model is a one-line UserError.

    With ``strict`` missing / unexpected keys are errors too; otherwise they are returned (and logged) so that a
    later stage can start from an earlier one (same parameter names across stages).
    """
    own = model.state_dict()
    bad = [k for k, v in state.items() if k in own and tuple(own[k].shape) != tuple(v.shape)]
    if bad:
        k = bad[0]
        raise UserError(
            f"checkpoint {source} does not fit the config: '{k}' has shape {tuple(state[k].shape)} in "
            f"the checkpoint but {tuple(own[k].shape)} in the model ({len(bad)} such tensors); "
            f"use the config the checkpoint was trained with"
        )
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if own and len(missing) == len(own):
        raise UserError(
            f"checkpoint {source} does not fit the model: none of its {len(state)} tensors has a name "
            f"of this model (e.g. '{next(iter(state), '')}'); check --stage and the checkpoint"
        )
    if strict and (missing or unexpected):
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise UserError(
            f"checkpoint {source} does not fit the model: {len(missing)} missing and "
            f"{len(unexpected)} unexpected keys ({what}); check --stage and --config"
        )
    model.load_state_dict(state, strict=False)
    return missing, unexpected


def load_trained_model(checkpoint: str | Path, device: torch.device | str = "cpu"):
    """(model in eval mode, config, checkpoint dict) from a checkpoint; its own config builds the model."""
    ckpt = load_checkpoint(checkpoint)
    cfg = checkpoint_config(ckpt, checkpoint)
    stage = ckpt.get("stage", "planning")
    # every weight comes from the checkpoint: building without ImageNet initialisation needs no download (an
    # offline machine evaluates a `paper` checkpoint); the returned config still says how it was trained
    build_cfg = copy.deepcopy(cfg)
    build_cfg.model.encoder.pretrained, build_cfg.model.encoder.weights = False, ""
    model = build_model(build_cfg, stage)
    load_model_state(model, ckpt["model"], strict=True, source=str(checkpoint))
    return model.to(device).eval(), cfg, ckpt
