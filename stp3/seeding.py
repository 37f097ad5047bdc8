"""This process's random number generators: seeding them, and their states as checkpoint data.

The generators are torch's (CPU), CUDA's (of one device), numpy's global one and python's ``random``. A state is
stored as tensors and plain containers only, so that a checkpoint holding one per rank still loads with
``torch.load(weights_only=True)`` (stp3.checkpoint); the trainer (stp3.training) saves and restores them for an
exact resume and around validation. Imports nothing of the project.
"""

from __future__ import annotations

import random

import numpy as np
import torch


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's (``seed`` mod 2**32) and torch's generators (torch seeds every CUDA device too)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state(device: torch.device) -> dict:
    """This process's torch, numpy, python (and CUDA on a CUDA ``device``) RNG states, as checkpoint data:
    ``torch`` (uint8 tensor), ``numpy`` (``key``: (624,) int64 tensor, ``pos``, ``has_gauss``,
    ``cached_gaussian``), ``python`` (nested lists) and, on CUDA, ``cuda`` (uint8 tensor)."""
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        # numpy arrays are not allowed under weights_only: store the MT19937 key as a tensor
        "numpy": {
            "key": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": _to_lists(random.getstate()),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict, device: torch.device) -> None:
    """Restore what :func:`rng_state` returned (its CUDA state only on a CUDA ``device``)."""
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    random.setstate(_to_tuples(state["python"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def _to_lists(x):
    """Nested tuples -> nested lists (python's state as plain data)."""
    return [_to_lists(v) for v in x] if isinstance(x, (tuple, list)) else x


def _to_tuples(x):
    """Nested lists -> nested tuples (what ``random.setstate`` takes)."""
    return tuple(_to_tuples(v) for v in x) if isinstance(x, (tuple, list)) else x
