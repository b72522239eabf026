"""Plain-PyTorch SGD training, one epoch at a time, with a state that resumes exactly.

Randomness: the initial weights come from torch seeded by (seed, network, size, subset, 'init'); dropout in
epoch e on worker r from (..., 'dropout', e, r); data order and flips from the stream's (..., e). So a run
resumed from the end of epoch k continues bit for bit like an uninterrupted one (on the same device, thread
count and number of workers).

Data parallel: each of the `world` workers takes a share of every batch (cnn.data.rank_slice) and its loss
is its share's summed loss times world / (batch size); DDP averages the workers' gradients, so each step
follows the gradient of the whole batch's mean loss, as one worker's would. The batch size, the steps per
epoch and the schedule are the experiment's, not the cluster's.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import torch
from torch import nn

from cnn.data import batches_per_epoch, to_input
from cnn.networks import build
from ipe.seeding import derive_seed


class DivergedError(RuntimeError):
    """The loss became NaN or infinite."""


LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class TrainSpec:
    network: str
    image_size: int
    lr: float
    momentum: float
    weight_decay: float
    batch_size: int
    epochs: int
    warmup_steps: int  # linear learning-rate ramp from lr/warmup_steps to lr over the first steps
    clip_norm: float   # clip the global gradient norm to this (0 = off)
    augment: bool
    seed_parts: tuple  # stable identifiers of this training: (seed, network, size, subset)
    lr_schedule: str = "constant"  # after the warmup: "constant", or "cosine" decay to 0 at total_steps
    total_steps: int = 0           # SGD steps of the whole training (the cosine needs them)

    def __post_init__(self):
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"cnn.lr_schedule: {self.lr_schedule!r} is not allowed; choose from "
                             f"{', '.join(LR_SCHEDULES)}")
        if self.lr_schedule == "cosine" and self.total_steps < 1:
            raise ValueError(f"total_steps: the cosine schedule needs the training's steps, got {self.total_steps}")

    def as_params(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


def epochs_for(size: int, batch_size: int, epochs: int, min_steps: int) -> int:
    """`epochs` passes, or more for small sets so that every model gets at least `min_steps` SGD steps."""
    per_epoch = batches_per_epoch(size, batch_size)
    if per_epoch < 1:
        raise ValueError(f"{size} images leave no SGD step")
    return max(epochs, math.ceil(min_steps / per_epoch))


def new_model(spec: TrainSpec, pretrained: dict | None = None) -> nn.Module:
    torch.manual_seed(derive_seed(*spec.seed_parts, "init"))
    return build(spec.network, spec.image_size, pretrained)


def new_optimizer(spec: TrainSpec, model: nn.Module) -> torch.optim.Optimizer:
    return torch.optim.SGD(model.parameters(), lr=spec.lr, momentum=spec.momentum, weight_decay=spec.weight_decay)


def lr_at(spec: TrainSpec, step: int) -> float:
    """spec.lr, times a linear warmup over the first warmup_steps, times (cosine) a half cosine from 1 at step
    0 to 0 at total_steps."""
    lr = spec.lr * min(1.0, (step + 1) / spec.warmup_steps) if spec.warmup_steps else spec.lr
    if spec.lr_schedule == "cosine":
        lr *= 0.5 * (1.0 + math.cos(math.pi * min(1.0, step / spec.total_steps)))
    return lr


def train_epoch(spec: TrainSpec, model: nn.Module, opt: torch.optim.Optimizer, batches, epoch: int, step: int,
                device="cpu", rank: int = 0, world: int = 1) -> tuple[dict, int]:
    """One pass over `batches` (uint8 images, fall labels, size of the whole batch: this worker's share of
    it). Returns the epoch's metrics (of this worker's shares) and the next step."""
    model.train()
    torch.manual_seed(derive_seed(*spec.seed_parts, "dropout", epoch, rank))
    loss_sum, correct, n, steps, clipped, t0 = 0.0, 0, 0, 0, 0, time.perf_counter()
    params = [p for p in model.parameters() if p.requires_grad]
    for x, y, n_batch in batches:
        x, y = to_input(x).to(device), y.to(device)
        for g in opt.param_groups:
            g["lr"] = lr_at(spec, step)
        opt.zero_grad(set_to_none=True)
        logits = model(x)
        summed = nn.functional.cross_entropy(logits, y, reduction="sum")
        if not torch.isfinite(summed):
            raise DivergedError(f"{spec.network}: loss is {summed.item()} at epoch {epoch}, step {step} "
                                f"(lr {lr_at(spec, step):g}); lower the lr or raise warmup_steps/clip_norm")
        (summed / (n_batch / world)).backward()  # DDP's mean over workers makes it the batch's mean loss
        if spec.clip_norm:
            norm = nn.utils.clip_grad_norm_(params, spec.clip_norm)
            clipped += int(norm > spec.clip_norm)
        opt.step()
        loss_sum += summed.item()
        correct += int((logits.argmax(1) == y).sum())
        n, steps, step = n + len(y), steps + 1, step + 1
    seconds = time.perf_counter() - t0
    return {"train_loss": loss_sum / max(n, 1), "train_acc": correct / max(n, 1), "lr": lr_at(spec, step - 1),
            "clipped_frac": clipped / max(steps, 1), "epoch_seconds": seconds,
            "images_per_s": n / seconds if seconds else 0.0, "images": n}, step


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if hasattr(model, "module") else model


def state(model, opt, epoch: int, step: int, history: list) -> dict:
    """Everything a resumed run needs after `epoch` (0-based, finished)."""
    return {"model": unwrap(model).state_dict(), "optimizer": opt.state_dict(), "epoch": epoch, "step": step,
            "history": history}


def restore(model, opt, saved: dict) -> tuple[int, int, list]:
    """Load a `state`; returns (first epoch to run, step, history)."""
    unwrap(model).load_state_dict(saved["model"])
    opt.load_state_dict(saved["optimizer"])
    return saved["epoch"] + 1, saved["step"], list(saved["history"])


def fit(spec: TrainSpec, stream, pretrained: dict | None = None, saved: dict | None = None, on_epoch=None,
        stop_after: int | None = None, device="cpu"):
    """Train from scratch (or from a `state`); `on_epoch(state)` after each epoch; `stop_after` ends early
    after that epoch (used to test resuming). Returns (model, history)."""
    model = new_model(spec, pretrained).to(device)
    opt = new_optimizer(spec, model)
    first, step, history = restore(model, opt, saved) if saved else (0, 0, [])
    for epoch in range(first, spec.epochs):
        stream.set_epoch(epoch)
        metrics, step = train_epoch(spec, model, opt, stream, epoch, step, device)
        history.append({"epoch": epoch, **metrics})
        if on_epoch:
            on_epoch(state(model, opt, epoch, step, history))
        if stop_after is not None and epoch >= stop_after:
            break
    return model, history
