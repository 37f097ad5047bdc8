"""The training loop: single process or torchrun DDP, checkpoints, exact resume, logs.

Stages (``stage``): ``perception`` -> ``prediction`` -> ``planning`` (ST-P3's schedule, each usually initialised
from the previous stage's checkpoint with ``init``) and ``ego-mlp`` (the ego-status baseline of
:mod:`stp3.models.baselines`).

Run folder layout (``out_dir``)::

    config.yaml              resolved config
    metrics.jsonl            one JSON object per line: {"split": "train"|"val", "step", "epoch", "loss", ...}
    checkpoints/last.pt      latest checkpoint (atomic: written to last.pt.tmp, then renamed)
    loss_curve.png           train (and val) loss per step, written when the run ends
    tb/                      TensorBoard events, only when tensorboard is importable

A checkpoint is a dict of tensors and plain containers only (loadable with ``torch.load(weights_only=True)``):
``model``, ``loss`` (learnable loss weights), ``optimizer``, ``scaler``, ``step``, ``epoch``, ``batch_in_epoch``,
``nan_skipped``, ``stage``, ``world_size``, ``rng`` (one entry per rank: torch, cuda, numpy, python states),
``config`` (``stp3.config.config_to_dict``) and ``finished``.

Exact resume: the data order is a pure function of (seed, epoch) (:class:`EpochSampler`), the position inside the
epoch is restored by skipping the batches already seen, every RNG is restored per rank, and validation runs under
saved-and-restored RNG states, so a resumed run produces the same losses as an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, Sampler

from stp3.config import Config, config_from_dict, config_to_dict, save_config
from stp3.data.dataset import collate
from stp3.errors import UserError, check_writable
from stp3.metrics import dumps_strict

log = logging.getLogger(__name__)

STAGES = ("perception", "prediction", "planning", "ego-mlp")
CHECKPOINT_NAME = "last.pt"


class TrainingDiverged(UserError):
    """Too many non-finite losses in a row."""

    exit_code = 3


class TrainingInterrupted(UserError):
    """SIGINT / SIGTERM: a checkpoint was saved, the run can be resumed."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.exit_code = 128 + int(signum)


# ---------------------------------------------------------------------------------------------- distributed

@dataclass
class DistInfo:
    """Where this process sits in a (possibly 1-process) job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: Optional[str] = None) -> DistInfo:
    """Initialise torch.distributed from torchrun's environment when WORLD_SIZE > 1.

    Backend: nccl on CUDA, gloo on CPU. ``device`` = "cpu" | "cuda" | None (CUDA when available).
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.cuda.is_available() if device is None else device.startswith("cuda")
    if use_cuda and not torch.cuda.is_available():
        raise UserError("--device cuda was asked for but no CUDA device is visible; use --device cpu")
    dev = torch.device("cuda", local_rank % max(torch.cuda.device_count(), 1)) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", init_method="env://")
    return DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, device=dev)


def cleanup_distributed() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def _all_reduce(t: torch.Tensor, info: DistInfo, op=None) -> torch.Tensor:
    if info.distributed:
        dist.all_reduce(t, op=op or dist.ReduceOp.SUM)
    return t


# ---------------------------------------------------------------------------------------------- data order

class EpochSampler(Sampler):
    """This rank's sample indices for one epoch; the order is a pure function of (seed, epoch).

    Like DistributedSampler: a permutation of range(n) (or range(n) unshuffled), padded by wrapping around to a
    multiple of ``world_size``, and rank r takes positions r, r + W, r + 2W, ... ``set_epoch(epoch, skip)``
    drops the first ``skip`` of this rank's indices, which is how a resumed run re-enters an epoch mid-way.
    """

    def __init__(self, n: int, world_size: int = 1, rank: int = 0, shuffle: bool = True, seed: int = 0):
        self.n, self.world_size, self.rank, self.shuffle, self.seed = n, world_size, rank, shuffle, seed
        self.epoch, self.skip = 0, 0
        self.per_rank = math.ceil(n / world_size) if n else 0

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip

    def indices(self) -> list[int]:
        if self.shuffle:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        total = self.per_rank * self.world_size
        order = (order * (total // max(self.n, 1) + 1))[:total]  # wrap-around padding
        return order[self.rank::self.world_size][self.skip:]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices())

    def __len__(self) -> int:
        return max(self.per_rank - self.skip, 0)


# ---------------------------------------------------------------------------------------------- checkpoints

def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` atomically (``<path>.tmp`` then rename). It must hold only tensors / plain data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)``; any failure is a one-line UserError."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # corrupt file, pickled objects, wrong format
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(f"checkpoint {path} cannot be read as a stp3 checkpoint ({first[:200]})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise UserError(f"checkpoint {path} is not a stp3 checkpoint (no 'model' / 'config' entries)")
    return ckpt


def checkpoint_config(ckpt: dict, path: str | Path = "checkpoint") -> Config:
    """The resolved config stored in a checkpoint."""
    try:
        return config_from_dict(ckpt["config"])
    except Exception as e:
        raise UserError(f"checkpoint {path} holds an invalid config: {e}") from None


def load_model_state(model: nn.Module, state: dict, strict: bool, source: str) -> tuple[list[str], list[str]]:
    """Load a state dict; a tensor whose shape does not match the model is a one-line UserError.

    With ``strict`` missing / unexpected keys are errors too; otherwise they are returned (and logged) so that a
    later stage can start from an earlier one (same parameter names across stages).
    """
    own = model.state_dict()
    bad = [k for k, v in state.items() if k in own and tuple(own[k].shape) != tuple(v.shape)]
    if bad:
        k = bad[0]
        raise UserError(f"checkpoint {source} does not fit the config: '{k}' has shape {tuple(state[k].shape)} in "
                        f"the checkpoint but {tuple(own[k].shape)} in the model ({len(bad)} such tensors); "
                        f"use the config the checkpoint was trained with")
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if own and len(missing) == len(own):
        raise UserError(f"checkpoint {source} does not fit the model: none of its {len(state)} tensors has a name "
                        f"of this model (e.g. '{next(iter(state), '')}'); check --stage and the checkpoint")
    if strict and (missing or unexpected):
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise UserError(f"checkpoint {source} does not fit the model: {len(missing)} missing and "
                        f"{len(unexpected)} unexpected keys ({what}); check --stage and --config")
    model.load_state_dict(state, strict=False)
    return missing, unexpected


def _rng_state(device: torch.device) -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        # numpy arrays are not allowed under weights_only: store the MT19937 key as a tensor
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "python": _to_lists(random.getstate()),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _to_lists(x):
    return [_to_lists(v) for v in x] if isinstance(x, (tuple, list)) else x


def _to_tuples(x):
    return tuple(_to_tuples(v) for v in x) if isinstance(x, (tuple, list)) else x


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(_to_tuples(state["python"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------------------------------- builders

def build_model(cfg: Config, stage: str) -> nn.Module:
    """The network of a stage: STP3(cfg, stage), or the ego-status MLP for ``ego-mlp``."""
    if stage not in STAGES:
        raise UserError(f"unknown stage '{stage}' (stages: {', '.join(STAGES)})")
    if stage == "ego-mlp":
        from stp3.models.baselines import EgoMLP

        return EgoMLP(cfg)
    from stp3.models.stp3 import STP3

    return STP3(cfg, stage)


def build_loss(cfg: Config, stage: str) -> nn.Module:
    """The training objective of a stage (an nn.Module; its learnable weights are optimised too)."""
    if stage == "ego-mlp":
        from stp3.models.baselines import EgoMLPLoss

        return EgoMLPLoss()
    from stp3.losses import STP3Loss

    return STP3Loss(cfg, stage)


def build_dataset(cache_dir: str | Path, cfg: Config, split: str, stage: str, dataroot=None):
    """SequenceDataset of a split; the windows include the planning horizon for planning and ego-mlp, and the
    ego-mlp stage reads no images (it sees the ego status only)."""
    from stp3.data.dataset import SequenceDataset

    return SequenceDataset(cache_dir, cfg, split, planning=stage in ("planning", "ego-mlp"), dataroot=dataroot,
                           images="none" if stage == "ego-mlp" else "auto")


def check_cache(cache_dir: str | Path) -> dict:
    """The cache's manifest, after checking that it exists, is readable, has scenes and has this toolkit's schema
    version (stp3.data.cache.SCHEMA_VERSION); otherwise a one-line UserError saying what to rerun."""
    from stp3.data import cache as cache_mod

    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        raise UserError(f"cache not found: {cache_dir}; run `stp3 preprocess --out {cache_dir}` first")
    path = cache_dir / cache_mod.MANIFEST
    if not path.is_file():
        raise UserError(f"cache {cache_dir} is empty or incomplete (no {cache_mod.MANIFEST}); run "
                        f"`stp3 preprocess --out {cache_dir}`")
    try:
        manifest = cache_mod.read_manifest(cache_dir)
    except (OSError, ValueError) as e:
        raise UserError(f"cache manifest {path} cannot be read ({e}); rerun stp3 preprocess") from None
    version = manifest.get("schema_version")
    if version != cache_mod.SCHEMA_VERSION:
        raise UserError(f"cache {cache_dir} has schema version {version}, this toolkit reads version "
                        f"{cache_mod.SCHEMA_VERSION}: rerun `stp3 preprocess --out {cache_dir}` (stale cache)")
    if not manifest.get("scenes"):
        raise UserError(f"cache {cache_dir} holds no scene; rerun `stp3 preprocess --out {cache_dir}`")
    return manifest


def move_to_device(batch: dict, device: torch.device) -> dict:
    """Tensors of a batch dict to ``device`` (lists of strings stay)."""
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


# ---------------------------------------------------------------------------------------------- the loop

class _TrainModule(nn.Module):
    """Model + loss as one module, so that DDP reduces the gradients of the learnable loss weights too."""

    def __init__(self, model: nn.Module, loss: nn.Module):
        super().__init__()
        self.model, self.loss = model, loss

    def forward(self, batch: dict):
        outputs = self.model(batch)
        return outputs, self.loss(outputs, batch)


@dataclass
class TrainResult:
    """What a run did. ``losses``: total loss per step of this process's run (global mean under DDP)."""

    out_dir: Path
    checkpoint: Path
    step: int
    epoch: int
    losses: list[float] = field(default_factory=list)
    nan_skipped: int = 0
    val: list[dict] = field(default_factory=list)
    seconds: float = 0.0


class _StopFlag:
    """SIGINT / SIGTERM handler that only records the signal; the loop saves and exits at a step boundary."""

    def __init__(self):
        self.signum = 0
        self._old = {}

    def __enter__(self):
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.signum:  # a second signal: leave now
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _scalar(v) -> float:
    return float(v.detach().float().item()) if isinstance(v, torch.Tensor) else float(v)


class Trainer:
    """Runs one stage. Use :func:`train` for the usual cache -> run folder path.

    ``train_set`` / ``val_set`` are map-style datasets of sample dicts (see stp3.data.dataset for the keys);
    ``collate`` batches them.
    """

    def __init__(self, cfg: Config, stage: str, out_dir: str | Path, model: nn.Module, loss: nn.Module,
                 train_set, val_set=None, collate: Optional[Callable] = None, info: Optional[DistInfo] = None,
                 max_steps: Optional[int] = None, progress: bool = True, time_budget_s: Optional[float] = None):
        self.cfg, self.stage = cfg, stage
        self.time_budget_s = time_budget_s
        self.out_dir = Path(out_dir)
        self.info = info or DistInfo()
        self.train_set, self.val_set, self.collate = train_set, val_set, collate
        self.progress = progress
        if len(train_set) == 0:
            raise UserError(f"the training split has no samples; check the cache (stage {stage})")
        dev = self.info.device
        self.module = _TrainModule(model, loss).to(dev)
        self.amp = bool(cfg.optim.amp) and dev.type == "cuda"
        params = [p for p in self.module.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        if self.info.distributed:
            self.ddp = nn.parallel.DistributedDataParallel(
                self.module, device_ids=[dev.index] if dev.type == "cuda" else None,
                find_unused_parameters=True)  # stage heads that a stage does not use
        else:
            self.ddp = self.module
        B = cfg.optim.batch_size
        self.sampler = EpochSampler(len(train_set), self.info.world_size, self.info.rank, shuffle=True,
                                    seed=cfg.optim.seed)
        self.steps_per_epoch = math.ceil(self.sampler.per_rank / B)
        steps = max_steps if max_steps else cfg.optim.max_steps
        self.total_steps = int(steps) if steps else cfg.optim.epochs * self.steps_per_epoch
        self.step, self.nan_skipped, self.nan_streak = 0, 0, 0
        self.ckpt_path = self.out_dir / "checkpoints" / CHECKPOINT_NAME
        self._tb = None

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        rng = _rng_state(self.info.device)
        if self.info.distributed:
            gathered = [None] * self.info.world_size
            dist.all_gather_object(gathered, rng)
            rngs = gathered
        else:
            rngs = [rng]
        return {
            "model": self.module.model.state_dict(),
            "loss": self.module.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "step": self.step,
            "epoch": self.step // self.steps_per_epoch,
            "batch_in_epoch": self.step % self.steps_per_epoch,
            "nan_skipped": self.nan_skipped,
            "nan_streak": self.nan_streak,
            "stage": self.stage,
            "world_size": self.info.world_size,
            "rng": rngs,
            "config": config_to_dict(self.cfg),
            "finished": self.step >= self.total_steps,
        }

    def save(self) -> Path:
        state = self.state_dict()  # every rank joins the RNG gather
        if self.info.is_main:
            save_checkpoint(self.ckpt_path, state)
        if self.info.distributed:
            dist.barrier()
        return self.ckpt_path

    def load_state(self, ckpt: dict, source: str) -> None:
        """Continue a run exactly from ``ckpt`` (same stage; model must fit)."""
        if ckpt.get("stage") != self.stage:
            raise UserError(f"checkpoint {source} is from stage '{ckpt.get('stage')}', not '{self.stage}'; "
                            f"use --init to start a new stage from it")
        load_model_state(self.module.model, ckpt["model"], strict=True, source=source)
        try:
            self.module.loss.load_state_dict(ckpt["loss"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise UserError(f"checkpoint {source} does not fit the config (loss/optimizer state: "
                            f"{str(e).splitlines()[0][:160]})") from None
        if self.amp and ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.step = int(ckpt["step"])
        self.nan_skipped = int(ckpt.get("nan_skipped", 0))
        self.nan_streak = int(ckpt.get("nan_streak", 0))
        rngs = ckpt.get("rng") or []
        if len(rngs) == self.info.world_size:
            _set_rng_state(rngs[self.info.rank], self.info.device)
        else:
            log.warning("checkpoint has RNG states for %d processes, this run has %d: reseeding; the resumed run "
                        "will not repeat the uninterrupted one exactly", len(rngs), self.info.world_size)
            seed_everything(self.cfg.optim.seed + 7919 * self.step + self.info.rank)

    # ------------------------------------------------------------------ logging
    def _log_row(self, row: dict) -> None:
        if not self.info.is_main:
            return
        with open(self.out_dir / "metrics.jsonl", "a") as f:
            f.write(dumps_strict(row) + "\n")  # strict JSON: a NaN loss is written as null
        if self._tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self._tb.add_scalar(f"{row['split']}/{k}", v, row["step"])

    def _open_tb(self) -> None:
        if not self.info.is_main:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # tensorboard is optional
            log.info("tensorboard is not installed: no event files")
            return
        self._tb = SummaryWriter(str(self.out_dir / "tb"))

    def _truncate_log(self) -> None:
        """On resume, drop log rows written after the checkpoint (they will be produced again)."""
        path = self.out_dir / "metrics.jsonl"
        if not self.info.is_main or not path.exists():
            return
        rows = [ln for ln in path.read_text().splitlines() if ln.strip()]
        keep = [ln for ln in rows if json.loads(ln).get("step", 0) <= self.step]
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(ln + "\n" for ln in keep))
        os.replace(tmp, path)

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> dict:
        """Mean loss terms over the val split (sharded across ranks, reduced), under preserved RNG states."""
        if self.val_set is None or len(self.val_set) == 0:
            return {}
        saved = _rng_state(self.info.device)  # validation must not shift the training RNG stream
        sampler = EpochSampler(len(self.val_set), self.info.world_size, self.info.rank, shuffle=False)
        # padding repeats samples when n % W != 0; drop them so every sample counts once
        idx = [i for j, i in enumerate(sampler.indices()) if j * self.info.world_size + self.info.rank
               < len(self.val_set)]
        loader = DataLoader(self.val_set, batch_size=self.cfg.optim.batch_size, sampler=idx,
                            collate_fn=self.collate, num_workers=0)
        self.module.eval()
        sums: dict[str, float] = {}
        count = 0
        # present-frame IoU beside the losses (not for the ego-status MLP, which has no BEV outputs)
        iou = None
        if self.stage != "ego-mlp":
            from stp3.metrics.segmentation import PerceptionMetrics

            iou = PerceptionMetrics.from_config(self.cfg)
        with torch.no_grad():
            for batch in loader:
                batch = move_to_device(batch, self.info.device)
                with torch.autocast("cuda", enabled=self.amp):
                    outputs, losses = self.module(batch)
                if iou is not None and not {"segmentation", "pedestrian", "hdmap"} <= set(outputs):
                    iou = None  # a model without BEV outputs (same on every rank): losses only
                if iou is not None:
                    iou.update(outputs, batch)
                n = len(batch["scene"]) if "scene" in batch else 1
                for k, v in losses.items():
                    if isinstance(v, torch.Tensor) and v.numel() == 1:
                        sums[k] = sums.get(k, 0.0) + _scalar(v) * n
                count += n
        self.module.train()
        _set_rng_state(saved, self.info.device)
        keys = sorted(sums)
        t = torch.tensor([sums[k] for k in keys] + [float(count)], dtype=torch.float64)
        t = _all_reduce(t, self.info)
        total_n = max(t[-1].item(), 1.0)
        out = {k: t[i].item() / total_n for i, k in enumerate(keys)} | {"samples": int(t[-1].item())}
        if iou is not None:
            if self.info.world_size > 1:
                iou.all_reduce()
            out |= {f"iou_{k}": v for k, v in iou.compute().items()}
        return out

    # ------------------------------------------------------------------ main loop
    def fit(self) -> TrainResult:
        from tqdm.auto import tqdm

        cfg, info = self.cfg, self.info
        t0 = time.time()
        if info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, self.out_dir / "config.yaml")
            self._truncate_log()
        self._open_tb()
        result = TrainResult(self.out_dir, self.ckpt_path, self.step, 0)
        B = cfg.optim.batch_size
        val_every = cfg.logging.val_every
        bar = tqdm(total=self.total_steps, initial=self.step, disable=not (info.is_main and self.progress),
                   desc=f"train {self.stage}", dynamic_ncols=True)
        window: list[float] = []
        last_log = time.time()
        self.module.train()
        with _StopFlag() as stop:
            while self.step < self.total_steps:
                epoch, in_epoch = divmod(self.step, self.steps_per_epoch)
                self.sampler.set_epoch(epoch, skip=in_epoch * B)
                # the loader's own generator keeps it off the global RNG (worker seeds from (seed, epoch))
                gen = torch.Generator().manual_seed(cfg.optim.seed * 1_000_003 + epoch)
                loader = DataLoader(self.train_set, batch_size=B, sampler=self.sampler, collate_fn=self.collate,
                                    num_workers=cfg.data.num_workers, generator=gen,
                                    pin_memory=cfg.data.pin_memory and info.device.type == "cuda")
                for batch in loader:
                    loss_value, grad_norm, terms = self._train_step(batch)
                    self.step += 1
                    result.losses.append(loss_value)
                    bar.update(1)
                    if math.isfinite(loss_value):
                        window.append(loss_value)
                        bar.set_postfix(loss=f"{loss_value:.4f}", skipped=self.nan_skipped)
                    if self.step % cfg.logging.log_every == 0 or self.step == self.total_steps:
                        now = time.time()
                        row = {"split": "train", "step": self.step, "epoch": epoch, "loss": loss_value,
                               "loss_avg": float(np.mean(window)) if window else float("nan"),
                               "grad_norm": grad_norm, "lr": self.optimizer.param_groups[0]["lr"],
                               "nan_skipped": self.nan_skipped,
                               "it_s": len(window) / max(now - last_log, 1e-9)} | terms
                        self._log_row(row)
                        window, last_log = [], now
                    end_of_epoch = self.step % self.steps_per_epoch == 0
                    if (val_every and self.step % val_every == 0) or (not val_every and end_of_epoch):
                        v = self.validate()
                        if v:
                            v = {"split": "val", "step": self.step, "epoch": epoch} | v
                            result.val.append(v)
                            self._log_row(v)
                    if cfg.logging.ckpt_every and self.step % cfg.logging.ckpt_every == 0:
                        self.save()
                    if self._stop_requested(stop):
                        self.save()
                        bar.close()
                        name = signal.Signals(stop.signum or signal.SIGTERM).name
                        raise TrainingInterrupted(
                            f"{name} at step {self.step}: checkpoint saved to {self.ckpt_path}; rerun with --resume "
                            f"to continue", stop.signum or signal.SIGTERM)
                    if self.step >= self.total_steps:
                        break
                    if self._over_budget(t0):
                        log.warning("time budget of %.0f s reached at step %d: stopping", self.time_budget_s,
                                    self.step)
                        self.total_steps = self.step
                        break
        bar.close()
        self.save()
        if info.is_main:
            from stp3.viz import plot_loss_curve

            plot_loss_curve(self.out_dir / "metrics.jsonl", self.out_dir / "loss_curve.png")
        if self._tb is not None:
            self._tb.close()
        result.step, result.epoch = self.step, self.step // self.steps_per_epoch
        result.nan_skipped = self.nan_skipped
        result.seconds = time.time() - t0
        return result

    def _over_budget(self, t0: float) -> bool:
        if not self.time_budget_s:
            return False
        flag = torch.tensor([float(time.time() - t0 > self.time_budget_s)])
        return bool(_all_reduce(flag, self.info, dist.ReduceOp.MAX).item()) if self.info.distributed else \
            bool(flag.item())

    def _stop_requested(self, stop: _StopFlag) -> bool:
        flag = torch.tensor([float(stop.signum)])
        if self.info.distributed:  # all ranks leave at the same step, else the others hang in all-reduce
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            if flag.item() and not stop.signum:
                stop.signum = int(flag.item())
        return bool(flag.item())

    def _train_step(self, batch: dict) -> tuple[float, float, dict]:
        """One optimisation step; a non-finite loss or gradient skips it (counted, and capped by nan_patience)."""
        cfg, info = self.cfg, self.info
        batch = move_to_device(batch, info.device)
        with torch.autocast("cuda", enabled=self.amp):
            _, losses = self.ddp(batch)
        total = losses["total"]
        # backward runs even for a non-finite loss so DDP's gradient reduction stays in step across ranks
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        self.scaler.unscale_(self.optimizer)
        params = [p for p in self.module.parameters() if p.grad is not None]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip) if params else torch.zeros(())
        stats = torch.tensor([_scalar(total), float(torch.isfinite(total.detach()).all())], dtype=torch.float64)
        if info.distributed:
            dist.all_reduce(stats)
            stats[0] /= info.world_size
        finite = stats[1].item() == info.world_size and (self.amp or math.isfinite(_scalar(grad_norm)))
        if finite:
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.nan_streak = 0
        else:
            self.optimizer.zero_grad(set_to_none=True)
            if self.amp:
                self.scaler.update()
            self.nan_skipped += 1
            self.nan_streak += 1
            log.warning("non-finite loss at step %d: step skipped (%d in a row)", self.step + 1, self.nan_streak)
            if self.nan_streak >= cfg.logging.nan_patience:
                raise TrainingDiverged(
                    f"training diverged: {self.nan_streak} non-finite losses in a row at step {self.step + 1} "
                    f"(logging.nan_patience={cfg.logging.nan_patience}); lower optim.lr or check the data")
        terms = {f"loss/{k}": _scalar(v) for k, v in losses.items()
                 if k != "total" and isinstance(v, torch.Tensor) and v.numel() == 1}
        return (stats[0].item() if finite else float("nan")), _scalar(grad_norm), terms


def train(cache_dir: str | Path, cfg: Config, stage: str, out_dir: str | Path, init: Optional[str | Path] = None,
          resume: bool = False, max_steps: Optional[int] = None, device: Optional[str] = None,
          progress: bool = True, info: Optional[DistInfo] = None, time_budget_s: Optional[float] = None,
          dataroot: Optional[str | Path] = None) -> TrainResult:
    """Train one stage from a cache into ``out_dir`` (see the module docstring for what lands there).

    ``init``: a checkpoint of an earlier stage (or any compatible one) whose matching tensors initialise the model
    (strict=False; missing / unexpected keys are logged). ``resume``: continue ``out_dir/checkpoints/last.pt``
    exactly. Under torchrun (WORLD_SIZE > 1) every process calls this; rank 0 logs and saves.
    ``time_budget_s``: stop (and save) after that many seconds of training; ``dataroot``: where images are read
    when the cache holds none.
    """
    if stage not in STAGES:
        raise UserError(f"unknown stage '{stage}' (stages: {', '.join(STAGES)})")
    out_dir = Path(out_dir)
    own_info = info is None
    info = info or setup_distributed(device)
    try:
        if info.is_main:
            check_writable(out_dir)
        ckpt_path = out_dir / "checkpoints" / CHECKPOINT_NAME
        if resume and not ckpt_path.is_file():
            raise UserError(f"--resume: no checkpoint at {ckpt_path}; drop --resume to start a new run")
        if not resume and ckpt_path.is_file():
            raise UserError(f"{out_dir} already holds a run ({ckpt_path}); pass --resume to continue it or choose "
                            f"another --out")
        cache_dir = Path(cache_dir)
        check_cache(cache_dir)
        train_set = build_dataset(cache_dir, cfg, "train", stage, dataroot)
        if len(train_set) == 0:
            raise UserError(f"the train split of {cache_dir} has no samples; check the cache or the split")
        try:
            val_set = build_dataset(cache_dir, cfg, "val", stage, dataroot)
        except UserError as e:  # a cache without a val split trains without validation
            log.warning("no validation: %s", e)
            val_set = None
        seed_everything(cfg.optim.seed)  # the same initial weights on every rank
        model = build_model(cfg, stage)
        loss = build_loss(cfg, stage)
        if init is not None and not resume:
            ck = load_checkpoint(init)
            missing, unexpected = load_model_state(model, ck["model"], strict=False, source=str(init))
            log.info("initialised from %s (stage %s): %d missing keys, %d unexpected keys", init, ck.get("stage"),
                     len(missing), len(unexpected))
            if missing:
                log.info("missing (trained from scratch): %s", ", ".join(missing[:20]))
            if unexpected:
                log.info("unexpected (ignored): %s", ", ".join(unexpected[:20]))
            if ck.get("stage") == stage and "loss" in ck:
                try:
                    loss.load_state_dict(ck["loss"])
                except RuntimeError:
                    pass
        trainer = Trainer(cfg, stage, out_dir, model, loss, train_set, val_set, collate, info, max_steps,
                          progress=progress, time_budget_s=time_budget_s)
        seed_everything(cfg.optim.seed + 1 + info.rank)  # per-rank streams for stochastic layers
        if resume:
            ck = load_checkpoint(ckpt_path, map_location=info.device)
            trainer.load_state(ck, str(ckpt_path))
            log.info("resumed %s at step %d", ckpt_path, trainer.step)
        return trainer.fit()
    finally:
        if own_info:
            cleanup_distributed()


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a metrics.jsonl file."""
    return [json.loads(ln) for ln in Path(path).read_text().splitlines() if ln.strip()]
