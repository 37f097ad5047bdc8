"""The training loop: single process or torchrun DDP, checkpoints, exact resume, logs.

What a stage is (future frames, windows, images, model and loss, learning-rate factor, skipped losses) comes from
the stage registry, :mod:`stp3.stages`; the checkpoint format from :mod:`stp3.checkpoint`; ranks, reductions and
the data order from :mod:`stp3.distributed`; seeding and RNG states from :mod:`stp3.seeding`; the loaders from
:func:`stp3.data.dataset.make_dataloader`.

Run folder layout (``out_dir``)::

    config.yaml              resolved config
    metrics.jsonl            one JSON object per line: {"split": "train"|"val", "step", "epoch", "loss", ...}
    checkpoints/last.pt      latest checkpoint (atomic: stp3.files.atomic_write); format in stp3.checkpoint
    loss_curve.png           train (and val) loss per step, written when the run ends
    tb/                      TensorBoard events: the metrics.jsonl rows as scalars

Exact resume: the data order is a pure function of (seed, epoch) (:class:`stp3.distributed.EpochSampler`), the
position inside the epoch is restored by skipping the batches already seen, every RNG is restored per rank, and
validation runs under saved-and-restored RNG states, so a resumed run produces the same losses as an uninterrupted
one.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from stp3.builders import build_loss, build_model
from stp3.checkpoint import CHECKPOINT_NAME, load_checkpoint, load_model_state, save_checkpoint
from stp3.config import Config, config_to_dict, save_config
from stp3.data import cache as cache_mod
from stp3.data.dataset import collate, make_dataloader, move_to_device
from stp3.distributed import DistInfo, EpochSampler, all_reduce, cleanup_distributed, setup_distributed
from stp3.errors import CacheError, UserError, check_writable
from stp3.files import atomic_write, check_outside_inputs
from stp3.metrics import dumps_strict
from stp3.precision import require_native_cpu_bf16
from stp3.seeding import rng_state, seed_everything, set_rng_state
from stp3.stages import STAGES, get_stage, lr_factor


def core_seconds() -> float:
    """CPU seconds of this process (all its threads) per intra-op thread: a clock that advances like wall time on
    an otherwise idle machine and slower when other jobs take the cores, so that a time budget measured with it
    buys about the same training on a machine shared lightly. Not under heavy sharing: a thread that waits at a
    parallel region's barrier for a descheduled sibling spins, and spinning counts as CPU time (measured: 413
    perception steps per 900 s at load 4 on 2 cores, against 867 at load ~1.5)."""
    return time.process_time() / max(torch.get_num_threads(), 1)


def autocast_dtype(precision: str, device_type: str) -> Optional[torch.dtype]:
    """The dtype that ``optim.precision`` autocasts to on this device, None for fp32: "16" -> fp16 on CUDA only
    (the CPU has neither fast fp16 kernels nor the gradient scaling it needs), "bf16" -> bf16 on CUDA and on the
    CPU (oneDNN's bf16 kernels: AMX / AVX512-BF16; a Trainer refuses it on a CPU without them, stp3.precision),
    "32" -> None."""
    if precision == "bf16" and device_type in ("cuda", "cpu"):
        return torch.bfloat16
    if precision == "16" and device_type == "cuda":
        return torch.float16
    return None


def lr_multiplier(schedule: str, progress: float, step: int, warmup_steps: int, floor: float) -> float:
    """The factor on the stage's learning rate for the next step.

    ``progress``: the fraction of the run done, in [0, 1] (steps, or the time budget, see Trainer); ``step``: the
    steps done. "constant" is 1; "cosine" falls from 1 at progress 0 to ``floor`` at progress 1 along half a
    cosine. A linear warm-up ((step + 1) / warmup_steps) multiplies either over the first ``warmup_steps``."""
    p = min(max(progress, 0.0), 1.0)
    factor = 1.0 if schedule == "constant" else floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * p))
    if step < warmup_steps:
        factor *= (step + 1) / warmup_steps
    return factor


def refuse_emulated_bf16(precision: str, device_type: str) -> None:
    """bf16 autocast on a CPU without native bf16 is emulated, orders of magnitude slower: a ConfigError naming the
    CPU and the measured slowdown (stp3.precision.require_native_cpu_bf16; its override env var warns instead)."""
    if autocast_dtype(precision, device_type) == torch.bfloat16 and device_type == "cpu":
        require_native_cpu_bf16()


def precision_autocast(precision: str, device_type: str) -> torch.autocast:
    """The autocast context in which a forward runs under ``optim.precision`` (disabled where it means fp32)."""
    dtype = autocast_dtype(precision, device_type)
    return torch.autocast(device_type, dtype=dtype or torch.float32, enabled=dtype is not None)


# what ``time_budget_s`` is measured with
BUDGET_CLOCKS: dict[str, Callable[[], float]] = {"wall": time.time, "cpu": core_seconds}

log = logging.getLogger(__name__)


class TrainingDiverged(UserError):
    """Too many non-finite losses in a row."""

    exit_code = 3


class TrainingInterrupted(UserError):
    """SIGINT / SIGTERM: a checkpoint was saved, the run can be resumed."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.exit_code = 128 + int(signum)


# ---------------------------------------------------------------------------------------------- builders


def build_dataset(cache_dir: str | Path, cfg: Config, split: str, stage: str, dataroot=None):
    """SequenceDataset of a split for ``stage``: planning windows and images as the stage registry says."""
    from stp3.data.dataset import SequenceDataset

    st = get_stage(stage)
    return SequenceDataset(
        cache_dir,
        cfg,
        split,
        planning=st.planning_window,
        dataroot=dataroot,
        images="auto" if st.reads_images else "none",
    )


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


def _scalar_terms(losses: dict) -> dict[str, float]:
    """The loss terms that are one number each (tensors of one element: () or (1,)), ``total`` among them, as
    floats; other entries a loss may return (per-sample tensors, non-tensors) are left out."""
    return {k: _scalar(v) for k, v in losses.items() if isinstance(v, torch.Tensor) and v.numel() == 1}


class Trainer:
    """Runs one stage. Use :func:`train` for the usual cache -> run folder path.

    ``train_set`` / ``val_set`` are map-style datasets of sample dicts (see stp3.data.dataset for the keys);
    ``collate`` batches them.
    """

    def __init__(
        self,
        cfg: Config,
        stage: str,
        out_dir: str | Path,
        model: nn.Module,
        loss: nn.Module,
        train_set,
        val_set=None,
        collate: Optional[Callable] = None,
        info: Optional[DistInfo] = None,
        max_steps: Optional[int] = None,
        progress: bool = True,
        time_budget_s: Optional[float] = None,
        budget_clock: str = "wall",
        schedule_s: Optional[float] = None,
    ):
        self.cfg, self.stage = cfg, stage
        self.time_budget_s = time_budget_s
        # the clock seconds a timed learning-rate schedule spans (default: what earlier calls of the run spent
        # plus this call's budget; a caller that trains one budget in several calls gives the whole of it)
        self.schedule_s = schedule_s
        if budget_clock not in BUDGET_CLOCKS:
            raise UserError(f"unknown budget clock {budget_clock!r}; one of {', '.join(BUDGET_CLOCKS)}")
        self._clock = BUDGET_CLOCKS[budget_clock]
        self.out_dir = Path(out_dir)
        self.info = info or DistInfo()
        self.train_set, self.val_set, self.collate = train_set, val_set, collate
        self.progress = progress
        if len(train_set) == 0:
            raise UserError(f"the training split has no samples; check the cache (stage {stage})")
        dev = self.info.device
        # ``module``: model + loss, the plain module (its state is what a checkpoint holds); ``net``: what a training
        # step calls, the module itself or, under torchrun, its DDP wrapper (net.module is module)
        self.module = _TrainModule(model, loss).to(dev)
        amp_dtype = autocast_dtype(cfg.optim.precision, dev.type)  # the forwards use precision_autocast
        refuse_emulated_bf16(cfg.optim.precision, dev.type)
        self.scaled = amp_dtype == torch.float16  # bf16 has fp32's range: no scaler
        params = [p for p in self.module.parameters() if p.requires_grad]
        self.lr = cfg.optim.lr * lr_factor(cfg, stage)
        self.optimizer = torch.optim.Adam(params, lr=self.lr, weight_decay=cfg.optim.weight_decay)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.scaled)
        if self.info.distributed:
            self.net = nn.parallel.DistributedDataParallel(
                self.module,
                device_ids=[dev.index] if dev.type == "cuda" else None,
                find_unused_parameters=True,
            )  # stage heads that a stage does not use
        else:
            self.net = self.module
        B = cfg.optim.batch_size
        self.sampler = EpochSampler(
            len(train_set), self.info.world_size, self.info.rank, shuffle=True, seed=cfg.optim.seed
        )
        self.steps_per_epoch = math.ceil(self.sampler.per_rank / B)
        # one loader for the whole run, so that persistent workers persist; fit() reseeds its generator per epoch
        self.train_loader = make_dataloader(
            train_set, cfg, sampler=self.sampler, batch_size=B, collate_fn=self.collate, device=dev
        )
        self._val_loader = None
        steps = max_steps if max_steps else cfg.optim.max_steps
        self.total_steps = int(steps) if steps else cfg.optim.epochs * self.steps_per_epoch
        self.step, self.nan_skipped, self.nan_streak = 0, 0, 0
        # clock seconds of training of earlier calls of this run (a resume continues a timed schedule from them)
        self.spent_before, self._t0 = 0.0, None
        self.resume_changes: list[dict] = []  # settings changed by resumes: [{key, was, now, step}]
        self.ckpt_path = self.out_dir / "checkpoints" / CHECKPOINT_NAME
        self._tb = None

    # ------------------------------------------------------------------ state
    def _data_source(self) -> dict:
        """What the training data was, for the checkpoint: the image path (the closed loop feeds the same one) and
        the synthetic towns of its scenes (a benchmark refuses to evaluate on them)."""
        from stp3.metrics.breakdown import scene_towns

        src = dict(getattr(self.train_set, "image_provenance", {"images": "unknown"}))
        scenes = getattr(self.train_set, "scenes", [])
        src["towns"] = scene_towns(getattr(r, "attrs", {}).get("description") for r in scenes)
        return src

    def state_dict(self) -> dict:
        rng = rng_state(self.info.device)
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
            # the image path the network was trained on (a closed loop must feed it the same)
            "data_source": self._data_source(),
            "finished": self.step >= self.total_steps,
            "resume_changes": list(self.resume_changes),
            "budget_spent_s": self.spent_s(),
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
            raise UserError(
                f"checkpoint {source} is from stage '{ckpt.get('stage')}', not '{self.stage}'; "
                f"use --init to start a new stage from it"
            )
        load_model_state(self.module.model, ckpt["model"], strict=True, source=source)
        try:
            self.module.loss.load_state_dict(ckpt["loss"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise UserError(
                f"checkpoint {source} does not fit the config (loss/optimizer state: "
                f"{str(e).splitlines()[0][:160]})"
            ) from None
        if self.scaled and ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.step = int(ckpt["step"])
        self.nan_skipped = int(ckpt.get("nan_skipped", 0))
        self.nan_streak = int(ckpt.get("nan_streak", 0))
        self.resume_changes = list(ckpt.get("resume_changes", []))
        self.spent_before = float(ckpt.get("budget_spent_s", 0.0))
        rngs = ckpt.get("rng") or []
        if len(rngs) == self.info.world_size:
            set_rng_state(rngs[self.info.rank], self.info.device)
        else:
            log.warning(
                "checkpoint has RNG states for %d processes, this run has %d: reseeding; the resumed run "
                "will not repeat the uninterrupted one exactly",
                len(rngs),
                self.info.world_size,
            )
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
        except ImportError:  # a dependency (pyproject.toml); a stripped environment still trains
            log.warning("tensorboard is not installed: no event files in %s", self.out_dir / "tb")
            return
        self._tb = SummaryWriter(str(self.out_dir / "tb"))

    def _truncate_log(self) -> None:
        """On resume, drop log rows written after the checkpoint (they will be produced again)."""
        path = self.out_dir / "metrics.jsonl"
        if not self.info.is_main or not path.exists():
            return
        # a torn last line (full disk mid-append) is dropped here with a warning; one in the middle is an error
        keep = [ln for ln, row in _jsonl_lines(path) if row.get("step", 0) <= self.step]
        with atomic_write(path) as tmp:
            tmp.write_text("".join(ln + "\n" for ln in keep))

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> dict:
        """Mean loss terms over the val split (sharded across ranks, reduced), under preserved RNG states."""
        if self.val_set is None or len(self.val_set) == 0:
            return {}
        saved = rng_state(self.info.device)  # validation must not shift the training RNG stream
        sampler = EpochSampler(len(self.val_set), self.info.world_size, self.info.rank, shuffle=False)
        if self._val_loader is None:
            # padding repeats samples when n % W != 0; drop them so every sample counts once
            idx = [
                i
                for j, i in enumerate(sampler.indices())
                if j * self.info.world_size + self.info.rank < len(self.val_set)
            ]
            self._val_loader = make_dataloader(
                self.val_set, self.cfg, sampler=idx, collate_fn=self.collate, device=self.info.device
            )
        loader = self._val_loader
        self.module.eval()
        sums: dict[str, float] = {}
        count = 0
        # present-frame IoU beside the losses (not for a baseline, which has no BEV outputs)
        iou = None
        if self.stage not in STAGES or STAGES[self.stage].network:
            from stp3.metrics.segmentation import PerceptionMetrics

            iou = PerceptionMetrics.from_config(self.cfg)
        try:  # restored also when a CacheError stops the run here: the checkpoint then saved is the training state
            for batch in loader:
                # the plain module, not its DDP wrapper: validation has no gradients to reduce
                batch, outputs, losses = self._shared_step(self.module, batch)
                if iou is not None and not {"segmentation", "pedestrian", "hdmap"} <= set(outputs):
                    iou = None  # a model without BEV outputs (same on every rank): losses only
                if iou is not None:
                    iou.update(outputs, batch)
                n = len(batch["scene"]) if "scene" in batch else 1
                for k, v in _scalar_terms(losses).items():
                    sums[k] = sums.get(k, 0.0) + v * n
                count += n
        finally:
            self.module.train()
            set_rng_state(saved, self.info.device)
        keys = sorted(sums)
        t = torch.tensor([sums[k] for k in keys] + [float(count)], dtype=torch.float64)
        t = all_reduce(t, self.info)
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
        t0, b0 = time.time(), self._clock()
        self._t0 = b0
        if info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, self.out_dir / "config.yaml")
            self._truncate_log()
        self._open_tb()
        result = TrainResult(self.out_dir, self.ckpt_path, self.step, 0)
        # with a time budget the bar counts seconds of the budget (the step total would be an epoch count that the
        # budget cuts short); otherwise steps
        timed = bool(self.time_budget_s)
        bar = tqdm(
            total=int(math.ceil(self.time_budget_s)) if timed else self.total_steps,
            initial=0 if timed else self.step,
            unit="s" if timed else "it",
            disable=not (info.is_main and self.progress),
            dynamic_ncols=True,
            desc=f"train {self.stage}" + (f" ({self.time_budget_s:.0f} s budget)" if timed else ""),
        )
        self.module.train()
        with _StopFlag() as stop:
            try:
                self._loop(stop, result, bar, b0)
            except CacheError as e:  # the cache was replaced under the run: keep what it learnt, then stop
                bar.close()
                raise self._stopped_by_cache(e) from None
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

    def _stopped_by_cache(self, e: CacheError) -> CacheError:
        """Save last.pt after a CacheError (step boundary: the failed batch was not trained on) and return the
        error with where the checkpoint went. Under torchrun the other ranks cannot join the save (they wait in
        the next all-reduce), so only the periodic checkpoints exist there."""
        if self.info.distributed:
            note = f"training stopped at step {self.step}; under torchrun no checkpoint could be saved now"
        else:
            try:
                self.save()
                note = (
                    f"training stopped at step {self.step}, checkpoint saved to {self.ckpt_path}: continue with "
                    f"--resume"
                )
            except UserError as save_err:
                note = f"training stopped at step {self.step}; saving the checkpoint failed too: {save_err}"
        err = CacheError(f"{e} ({note})")
        err.worker_traceback = e.worker_traceback
        return err

    def _loop(self, stop: _StopFlag, result: TrainResult, bar, t0: float) -> None:
        """The epochs until ``total_steps`` (or the time budget, or a stop signal); ``t0``: the budget clock at the
        start."""
        cfg = self.cfg
        window: list[float] = []
        last_log = time.time()
        B = cfg.optim.batch_size
        val_every = cfg.logging.val_every
        timed = bool(self.time_budget_s)
        while self.step < self.total_steps:
            epoch, in_epoch = divmod(self.step, self.steps_per_epoch)
            self.sampler.set_epoch(epoch, skip=in_epoch * B)
            # the loader's own generator keeps it off the global RNG: worker seeds from (seed, epoch) (from the
            # run's first epoch with persistent workers; the dataset draws no random numbers)
            self.train_loader.generator.manual_seed(cfg.optim.seed * 1_000_003 + epoch)
            for batch in self.train_loader:
                self._set_lr()
                loss_value, grad_norm, terms = self._train_step(batch)
                self.step += 1
                result.losses.append(loss_value)
                if timed:
                    bar.n = min(int(self._clock() - t0), bar.total)
                    bar.set_postfix(step=self.step, refresh=False)
                bar.update(0 if timed else 1)
                if math.isfinite(loss_value):
                    window.append(loss_value)
                    bar.set_postfix(step=self.step, loss=f"{loss_value:.4f}", skipped=self.nan_skipped)
                if self.step % cfg.logging.log_every == 0 or self.step == self.total_steps:
                    now = time.time()
                    row = {
                        "split": "train",
                        "step": self.step,
                        "epoch": epoch,
                        "loss": loss_value,
                        "loss_avg": float(np.mean(window)) if window else float("nan"),
                        "grad_norm": grad_norm,
                        "lr": self.optimizer.param_groups[0]["lr"],
                        "nan_skipped": self.nan_skipped,
                        "it_s": len(window) / max(now - last_log, 1e-9),
                    } | terms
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
                        f"to continue",
                        stop.signum or signal.SIGTERM,
                    )
                if self.step >= self.total_steps:
                    break
                if self._over_budget(t0):
                    log.warning(
                        "time budget of %.0f s reached at step %d: stopping", self.time_budget_s, self.step
                    )
                    self.total_steps = self.step
                    return

    def spent_s(self) -> float:
        """Clock seconds of training of this run: earlier calls' and this one's so far."""
        return self.spent_before + (self._clock() - self._t0 if self._t0 is not None else 0.0)

    def _set_lr(self) -> None:
        """The schedule's rate for the next step. Progress: the steps done over the run's steps, or, with a time
        budget, the larger of that and the seconds spent over the seconds the schedule spans."""
        o = self.cfg.optim
        p = self.step / max(self.total_steps, 1)
        if self.time_budget_s:
            span = self.schedule_s or self.spent_before + self.time_budget_s
            p = max(p, self.spent_s() / span)
            if self.info.distributed and o.schedule != "constant":  # every rank steps at the same rate
                p = float(all_reduce(torch.tensor([p]), self.info, dist.ReduceOp.MAX).item())
        lr = self.lr * lr_multiplier(o.schedule, p, self.step, o.warmup_steps, o.lr_floor)
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def _over_budget(self, t0: float) -> bool:
        if not self.time_budget_s:
            return False
        flag = torch.tensor([float(self._clock() - t0 > self.time_budget_s)])
        return (
            bool(all_reduce(flag, self.info, dist.ReduceOp.MAX).item())
            if self.info.distributed
            else bool(flag.item())
        )

    def _stop_requested(self, stop: _StopFlag) -> bool:
        flag = torch.tensor([float(stop.signum)])
        if self.info.distributed:  # all ranks leave at the same step, else the others hang in all-reduce
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            if flag.item() and not stop.signum:
                stop.signum = int(flag.item())
        return bool(flag.item())

    def _shared_step(self, net: nn.Module, batch: dict) -> tuple[dict, dict, dict]:
        """The forward of training and validation: ``batch`` (the collated dict, see stp3.data.dataset) moved to
        this rank's device, then ``net`` (model + loss: :attr:`net` to train, :attr:`module` to validate) under
        ``optim.precision``'s autocast. Returns (batch on the device, outputs, loss terms with ``total``)."""
        batch = move_to_device(batch, self.info.device)
        with precision_autocast(self.cfg.optim.precision, self.info.device.type):
            outputs, losses = net(batch)
        return batch, outputs, losses

    def _train_step(self, batch: dict) -> tuple[float, float, dict]:
        """One optimisation step; a non-finite loss or gradient skips it (counted, and capped by nan_patience)."""
        cfg, info = self.cfg, self.info
        _, _, losses = self._shared_step(self.net, batch)
        total = losses["total"]
        # backward runs even for a non-finite loss so DDP's gradient reduction stays in step across ranks
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()
        self.scaler.unscale_(self.optimizer)
        params = [p for p in self.module.parameters() if p.grad is not None]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip) if params else torch.zeros(())
        stats = torch.tensor(
            [_scalar(total), float(torch.isfinite(total.detach()).all())], dtype=torch.float64
        )
        if info.distributed:
            dist.all_reduce(stats)
            stats[0] /= info.world_size
        finite = stats[1].item() == info.world_size and (self.scaled or math.isfinite(_scalar(grad_norm)))
        if finite:
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.nan_streak = 0
        else:
            self.optimizer.zero_grad(set_to_none=True)
            if self.scaled:
                self.scaler.update()
            self.nan_skipped += 1
            self.nan_streak += 1
            log.warning(
                "non-finite loss at step %d: step skipped (%d in a row)", self.step + 1, self.nan_streak
            )
            if self.nan_streak >= cfg.logging.nan_patience:
                raise TrainingDiverged(
                    f"training diverged: {self.nan_streak} non-finite losses in a row at step {self.step + 1} "
                    f"(logging.nan_patience={cfg.logging.nan_patience}); lower optim.lr or check the data"
                )
        terms = {f"loss/{k}": v for k, v in _scalar_terms(losses).items() if k != "total"}
        return (stats[0].item() if finite else float("nan")), _scalar(grad_norm), terms


# ---------------------------------------------------------------------------------------------- run folder

TRAIN_LOCK = ".train.lock"
# Keys a resumed run may change: they steer how long it runs, how often it logs / validates / saves and how the
# data are loaded, never the numbers it computes (the data order is a function of the seed and the epoch alone,
# validation runs under saved RNG states). Any other change is refused: the checkpoint's optimizer, loss weights and
# RNG states belong to the config they were trained with, and a resume that took some of a new config and kept the
# rest (the optimizer keeps its stored learning rate) would be neither run.
RESUME_MAY_CHANGE = (
    "preset",
    "optim.max_steps",
    "optim.epochs",
    "logging.",
    "data.num_workers",
    "data.pin_memory",
    "data.persistent_workers",
)


def _flat(data: dict, prefix: str = "") -> dict[str, Any]:
    """Nested config data -> {dotted key: value} (lists are values)."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, dict) and v:
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def _differences(a: dict, b: dict) -> list[tuple[str, Any, Any]]:
    """(dotted key, value in a, value in b) for every key whose value differs, in key order."""
    fa, fb = _flat(a), _flat(b)
    missing = object()
    return [
        (k, fa.get(k), fb.get(k))
        for k in sorted(set(fa) | set(fb))
        if fa.get(k, missing) != fb.get(k, missing)
    ]


def _may_change(key: str) -> bool:
    return any(key == p or (p.endswith(".") and key.startswith(p)) for p in RESUME_MAY_CHANGE)


def resume_changes(cfg: Config, ckpt: dict, ckpt_path: Path, out_dir: Path) -> list[dict[str, Any]]:
    """What ``--resume`` with ``cfg`` changes in the run's config, as [{key, was, now}], when every change is one
    a resume may make (:data:`RESUME_MAY_CHANGE`); otherwise a UserError naming the key. Also a UserError when the
    run folder's config.yaml differs both from the checkpoint's config and from ``cfg`` (the file was edited: its
    change is neither what the run trained with nor what this command asks for)."""
    from stp3.checkpoint import checkpoint_config
    from stp3.config import load_config

    stored = config_to_dict(checkpoint_config(ckpt, ckpt_path))
    wanted = config_to_dict(cfg)
    yaml_path = out_dir / "config.yaml"
    if yaml_path.is_file():
        try:
            on_disk = config_to_dict(load_config(str(yaml_path)))
        except UserError as e:
            raise UserError(
                f"{yaml_path} was changed after the run wrote it and is no longer a valid config ({e}); restore it "
                f"or remove it (it is rewritten from the checkpoint's config)"
            ) from None
        edited = _differences(stored, on_disk)
        if edited and _differences(on_disk, wanted):
            key, was, now = edited[0]
            raise UserError(
                f"{yaml_path} was changed after the run wrote it ('{key}': {now!r} in the file, {was!r} in "
                f"{ckpt_path}{f', and {len(edited) - 1} more key(s)' if len(edited) > 1 else ''}); editing it "
                f"changes nothing: restore it (or remove it) and pass a change a resume may make with --set"
            )
    changes = _differences(stored, wanted)
    refused = [c for c in changes if not _may_change(c[0])]
    if refused:
        key, was, now = refused[0]
        more = f" and {len(refused) - 1} more key(s)" if len(refused) > 1 else ""
        raise UserError(
            f"--resume: the requested config changes '{key}' ({was!r} in {ckpt_path}, {now!r} requested){more}; a "
            f"resumed run keeps the settings it was trained with (it may change only optim.max_steps, "
            f"optim.epochs, logging.*, data.num_workers / pin_memory / persistent_workers): rerun with "
            f"--config {yaml_path}, or start a new run from this one with --init {ckpt_path}"
        )
    return [{"key": k, "was": was, "now": now} for k, was, now in changes]


def _shape_text(v) -> str:
    return str(tuple(v.shape)) if isinstance(v, torch.Tensor) else type(v).__name__


def load_loss_state(loss: nn.Module, state: dict, source: str) -> list[str]:
    """Start ``loss`` from the loss state of ``source`` (an ``--init`` checkpoint of the same stage): every tensor
    of ``state`` whose name and shape ``loss`` has is loaded; the rest are not, and one warning names them (those
    ``loss`` has and ``state`` lacks keep their initial values, a learned log-variance 0; those only ``state`` has,
    or with another shape, are ignored). So a config that adds or drops a term (a map layer, the pedestrian head)
    still starts from the weights it shares, like the model's strict=False start; ``--resume`` refuses instead.
    Returns the names not loaded, sorted."""
    own = loss.state_dict()
    fits = {
        k: v
        for k, v in state.items()
        if k in own and isinstance(v, torch.Tensor) and tuple(v.shape) == tuple(own[k].shape)
    }
    lacking = [k for k in own if k not in state]
    ignored = [k for k in state if k not in own]
    reshaped = [k for k in state if k in own and k not in fits]
    loss.load_state_dict(fits, strict=False)
    if lacking or ignored or reshaped:
        parts = []
        if lacking:
            parts.append(f"not in the checkpoint (initial values kept): {', '.join(lacking)}")
        if ignored:
            parts.append(f"not in this loss (ignored): {', '.join(ignored)}")
        if reshaped:
            named = ", ".join(f"{k} {_shape_text(state[k])} for {_shape_text(own[k])}" for k in reshaped)
            parts.append(f"another shape (initial values kept): {named}")
        log.warning(
            "--init %s: loaded %d of the loss's %d tensors; %s",
            source,
            len(fits),
            len(own),
            "; ".join(parts),
        )
    return sorted(lacking + ignored + reshaped)


def _stored_dataroot(cache_dir: str | Path) -> Optional[str]:
    """The dataroot the cache's manifest names (images are read there when not cached); None when unreadable
    (the manifest check that follows names the problem)."""
    try:
        stored = json.loads((Path(cache_dir) / cache_mod.MANIFEST).read_text()).get("dataroot")
    except (OSError, ValueError, AttributeError):
        return None
    return stored if isinstance(stored, str) and stored else None


def _run_lock(out_dir: Path):
    """The run folder's writer lock (stp3.files.hold_lock on ``TRAIN_LOCK``), or a UserError naming the holder."""
    from stp3.files import LockHeld, hold_lock

    try:
        return hold_lock(out_dir / TRAIN_LOCK)
    except LockHeld as e:
        raise UserError(
            f"another stp3 train (pid {e.owner or 'unknown'}) is writing {out_dir}; wait for it to finish or "
            f"choose another --out"
        ) from None


def _several_caches(caches: list, dataroot) -> list:
    """Several caches train side by side (e.g. a world's cache and the cache of drives recorded in it): each
    one's manifest checked; -> one dataroot per cache, the one its manifest names (None where it is gone), as
    each cache's images come from itself or its own dataroot."""
    if dataroot is not None:
        raise UserError("--dataroot names the images of one cache; with several caches each reads its own")
    roots = [cache_mod.check_manifest(c).get("dataroot") for c in caches]
    return [d if isinstance(d, str) and d and Path(d).is_dir() else None for d in roots]


def train(
    cache_dir: str | Path | list,
    cfg: Config,
    stage: str,
    out_dir: str | Path,
    init: Optional[str | Path] = None,
    resume: bool = False,
    max_steps: Optional[int] = None,
    device: Optional[str] = None,
    progress: bool = True,
    info: Optional[DistInfo] = None,
    time_budget_s: Optional[float] = None,
    dataroot: Optional[str | Path] = None,
    budget_clock: str = "wall",
    schedule_s: Optional[float] = None,
) -> TrainResult:
    """Train one stage from a cache into ``out_dir`` (see the module docstring for what lands there).

    ``init``: a checkpoint of an earlier stage (or any compatible one) whose matching tensors initialise the model
    (strict=False; missing / unexpected keys are logged); one of the same stage also gives its loss weights, those
    that fit (:func:`load_loss_state`: the others are named in a warning). ``resume``: continue ``out_dir/checkpoints/last.pt``
    exactly. Under torchrun (WORLD_SIZE > 1) every process calls this; rank 0 logs and saves.
    ``time_budget_s``: stop (and save) after that many seconds of training, measured by ``budget_clock`` ("wall",
    or "cpu": this process's CPU seconds per torch thread, see :func:`core_seconds`); ``dataroot``: where images
    are read when the cache holds none. ``cache_dir`` may be a list of caches (:func:`_several_caches`).
    ``schedule_s``: the clock seconds a timed ``optim.schedule`` spans (default: those earlier calls of the run
    spent plus ``time_budget_s``), for a budget trained in several calls.
    """
    get_stage(stage)  # an unknown stage is a UserError before anything is written
    out_dir = Path(out_dir)
    own_info = info is None
    info = info or setup_distributed(device)
    lock = None
    if isinstance(cache_dir, (list, tuple)):
        cache_dir = [Path(c) for c in cache_dir] if len(cache_dir) != 1 else cache_dir[0]
    several = isinstance(cache_dir, list)
    try:
        caches = cache_dir if several else [cache_dir]
        for c in caches:
            check_outside_inputs(
                out_dir, {"cache": c, "dataroot": dataroot, "dataroot of the cache": _stored_dataroot(c)}
            )
        refuse_emulated_bf16(cfg.optim.precision, info.device.type)  # before the run folder exists
        if info.is_main:
            check_writable(out_dir)
            lock = _run_lock(out_dir)  # one writer per run folder, held until this run ends
        ckpt_path = out_dir / "checkpoints" / CHECKPOINT_NAME
        if resume and not ckpt_path.is_file():
            raise UserError(f"--resume: no checkpoint at {ckpt_path}; drop --resume to start a new run")
        if not resume and ckpt_path.is_file():
            raise UserError(
                f"{out_dir} already holds a run ({ckpt_path}); pass --resume to continue it or choose "
                f"another --out"
            )
        resumed, changes = None, []
        if resume:  # the config check comes before anything is built or written
            resumed = load_checkpoint(ckpt_path, map_location=info.device)
            changes = resume_changes(cfg, resumed, ckpt_path, out_dir)
        if several:
            dataroot, stored = _several_caches(cache_dir, dataroot), None
        else:
            cache_dir = Path(cache_dir)
            manifest = cache_mod.check_manifest(cache_dir)
            stored = manifest.get("dataroot")
            if dataroot is None and stored and Path(stored).is_dir():
                dataroot = stored  # used only when the images are not cached (logged below)
        train_set = build_dataset(cache_dir, cfg, "train", stage, dataroot)
        if getattr(train_set, "images", None) == "dataroot" and str(dataroot) == str(stored):
            log.info(
                "images are not cached in %s: reading them from the dataroot it was made from, %s",
                cache_dir,
                stored,
            )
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
            log.info(
                "initialised from %s (stage %s): %d missing keys, %d unexpected keys",
                init,
                ck.get("stage"),
                len(missing),
                len(unexpected),
            )
            if missing:
                log.info("missing (trained from scratch): %s", ", ".join(missing[:20]))
            if unexpected:
                log.info("unexpected (ignored): %s", ", ".join(unexpected[:20]))
            if ck.get("stage") == stage and "loss" in ck:
                load_loss_state(loss, ck["loss"], str(init))
        trainer = Trainer(
            cfg,
            stage,
            out_dir,
            model,
            loss,
            train_set,
            val_set,
            collate,
            info,
            max_steps,
            progress=progress,
            time_budget_s=time_budget_s,
            budget_clock=budget_clock,
            schedule_s=schedule_s,
        )
        seed_everything(cfg.optim.seed + 1 + info.rank)  # per-rank streams for stochastic layers
        if resumed is not None:
            trainer.load_state(resumed, str(ckpt_path))
            log.info("resumed %s at step %d", ckpt_path, trainer.step)
            if changes:
                log.warning(
                    "resumed with changed settings (recorded in the checkpoint's resume_changes and in "
                    "config.yaml): %s",
                    ", ".join(f"{c['key']} {c['was']!r} -> {c['now']!r}" for c in changes),
                )
                trainer.resume_changes += [c | {"step": trainer.step} for c in changes]
            del resumed
        return trainer.fit()
    finally:
        if lock is not None:
            lock.close()
        if own_info:
            cleanup_distributed()


def _jsonl_lines(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """(line, row) of each non-empty line of an append-only JSON-lines log.

    A last line without its newline that is not valid JSON is an append that was cut (full disk, kill): it is
    dropped with a warning naming the file. Any other line that is not a JSON object is a UserError naming the
    file and the line."""
    text = Path(path).read_text(errors="replace")
    lines = text.split("\n")
    torn_allowed = not text.endswith("\n")  # the last piece is a partial append only when no newline ended it
    out = []
    for i, ln in enumerate(lines, start=1):
        if not ln.strip():
            continue
        try:
            row = json.loads(ln)
            if not isinstance(row, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            if torn_allowed and i == len(lines):
                log.warning(
                    "%s: the last line (line %d) is torn (an append that was cut, e.g. by a full disk): "
                    "dropped",
                    path,
                    i,
                )
                continue
            raise UserError(
                f"{path} line {i} is not a JSON row ({str(e).splitlines()[0]}); the log is damaged "
                f"in the middle: remove that line (or the file) and rerun"
            ) from None
        out.append((ln, row))
    return out


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a metrics.jsonl file (a torn last line is dropped with a warning, see :func:`_jsonl_lines`)."""
    return [row for _, row in _jsonl_lines(Path(path))]
