"""Activation recomputation (``model.recompute``): a module's activations are not kept for the backward pass but
recomputed from its inputs when the gradient reaches it (torch.utils.checkpoint, non-reentrant).

The module is the same function either way; the saving is the activation memory of the recomputed modules
(benchmarks/model.py measures it), the cost one more forward of them per training step. BatchNorm in train mode
would update its running statistics a second time during the recomputation: here the recomputation runs with
every BatchNorm's momentum at 0 and its batch counter restored, so running statistics (and the model after a
step) are exactly those of the plain forward. Random layers (dropout) replay the same draws (the checkpoint
restores the RNG state).
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

_BN = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


@contextlib.contextmanager
def frozen_batch_norm_stats(module: nn.Module):
    """Inside: the BatchNorms of ``module`` normalise with batch statistics as usual but do not change their
    running statistics (momentum 0: running = 1 * running + 0 * batch) nor their batch counters."""
    bns = [m for m in module.modules() if isinstance(m, _BN) and m.track_running_stats]
    saved = [
        (m.momentum, None if m.num_batches_tracked is None else m.num_batches_tracked.clone()) for m in bns
    ]
    for m in bns:
        m.momentum = 0.0
    try:
        yield
    finally:
        for m, (momentum, count) in zip(bns, saved):
            m.momentum = momentum
            if count is not None:
                m.num_batches_tracked.copy_(count)


def recomputed(module: nn.Module, *args: Any, enabled: bool = True, fn: Callable | None = None) -> Any:
    """``(fn or module)(*args)``; when ``enabled``, the module trains and gradients are on, its activations are
    recomputed in the backward pass instead of kept (module docstring). Tensors of any shape; the outputs may be
    any structure of tensors (a dict, a tuple)."""
    call = fn or module
    if not (enabled and module.training and torch.is_grad_enabled()):
        return call(*args)
    calls = 0

    def run(*a):
        nonlocal calls
        calls += 1
        if calls == 1:  # the forward pass
            return call(*a)
        with frozen_batch_norm_stats(module):  # the recomputation in backward
            return call(*a)

    return checkpoint(run, *args, use_reentrant=False, preserve_rng_state=True)
