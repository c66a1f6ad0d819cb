"""The generic training stage: Adam, gradient clipping, learning-rate decay and early stopping."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from models.ssm.train_config import ProgressEvent, ProgressFn, StageReport, StopFn, TrainConfig
from models.ssm.windows import WindowSet

# loss_fn(data, idx, epoch, generator): generator None means a deterministic evaluation pass.
LossFn = Callable[[WindowSet, torch.Tensor, int, torch.Generator | None], torch.Tensor]


def _eval_loss(
    model: nn.Module, loss_fn: LossFn, data: WindowSet, pool: np.ndarray, epoch: int, batch: int
) -> float:
    """Deterministic (posterior means, no sampling) stage loss over ``pool``."""
    if pool.size == 0:
        return math.nan
    was_training = model.training
    model.eval()
    total, n = 0.0, 0
    with torch.no_grad():
        for start in range(0, pool.size, batch):
            idx = torch.as_tensor(pool[start : start + batch])
            total += float(loss_fn(data, idx, epoch, None)) * idx.numel()
            n += idx.numel()
    model.train(was_training)
    return total / n


@dataclass
class StageSpec:
    model_name: str
    stage: str
    params: list[nn.Parameter]
    loss_fn: LossFn
    horizon: int  # steps after k a sample needs inside its subject
    epochs: int
    batch_size: int
    per_epoch: int | None
    lr: float
    seed: int
    min_epochs: int = 0  # early stopping and LR decay only from here (KL annealing must finish)
    fast_params: list[nn.Parameter] = field(default_factory=list)  # trained at ``fast_lr`` instead
    fast_lr: float = 0.0


def run_stage(
    model: nn.Module,
    spec: StageSpec,
    fit: WindowSet,
    val: WindowSet | None,
    cfg: TrainConfig,
    *,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> StageReport:
    """Adam + weight decay + gradient clipping + ReduceLROnPlateau + early stopping on ``val``.

    The best validation weights are restored at the end (without validation data: the last ones).
    """
    started = time.perf_counter()
    rng = np.random.default_rng(spec.seed)
    gen = torch.Generator().manual_seed(spec.seed)
    train_pool = fit.starts(spec.horizon)
    if train_pool.size == 0:
        raise ValueError(f"{spec.stage}: no training sample has {spec.horizon} future steps")
    val_pool = val.starts(spec.horizon) if val is not None else np.zeros(0, dtype=np.int64)
    if val_pool.size > cfg.max_validation_samples:
        val_pool = np.sort(rng.choice(val_pool, size=cfg.max_validation_samples, replace=False))
    fixed_train = np.sort(rng.choice(train_pool, size=min(train_pool.size, 1024), replace=False))
    last_epoch = max(spec.epochs - 1, 0)
    before = _eval_loss(model, spec.loss_fn, fit, fixed_train, last_epoch, spec.batch_size)
    fast_ids = {id(p) for p in spec.fast_params}
    groups: list[dict[str, Any]] = [
        {"params": [p for p in spec.params if id(p) not in fast_ids], "lr": spec.lr}
    ]
    fast = [p for p in spec.params if id(p) in fast_ids]
    if fast:  # no weight decay on log-scale parameters
        groups.append({"params": fast, "lr": spec.fast_lr, "weight_decay": 0.0})
    optimiser = torch.optim.Adam(groups, lr=spec.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
        optimiser, factor=cfg.scheduler_factor, patience=cfg.scheduler_patience
    )
    best_val, best_epoch = math.inf, -1
    best_state = copy.deepcopy(model.state_dict())
    epochs_run, stopped_early, cancelled = 0, False, False
    model.train()
    for epoch in range(spec.epochs):
        if should_stop is not None and should_stop():
            cancelled = True
            break
        if spec.per_epoch is None or spec.per_epoch >= train_pool.size:
            pool = rng.permutation(train_pool)
        else:
            pool = rng.choice(train_pool, spec.per_epoch, replace=False)
        running, count = 0.0, 0
        for start in range(0, pool.size, spec.batch_size):
            idx = torch.as_tensor(pool[start : start + spec.batch_size])
            loss = spec.loss_fn(fit, idx, epoch, gen)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(spec.params, cfg.grad_clip)
            optimiser.step()
            running += float(loss.detach()) * idx.numel()
            count += idx.numel()
        epochs_run = epoch + 1
        train_loss = running / max(count, 1)
        if val is not None and val_pool.size:
            val_loss = _eval_loss(model, spec.loss_fn, val, val_pool, epoch, spec.batch_size)
        else:  # no validation animals: monitor the deterministic loss on the fixed training subset
            val_loss = _eval_loss(model, spec.loss_fn, fit, fixed_train, epoch, spec.batch_size)
        monitoring = epoch >= spec.min_epochs - 1
        if monitoring:
            scheduler.step(val_loss)
            if val_loss < best_val:
                best_val, best_epoch = val_loss, epoch
                best_state = copy.deepcopy(model.state_dict())
        if progress is not None:
            progress(
                ProgressEvent(
                    spec.model_name,
                    spec.stage,
                    epoch + 1,
                    spec.epochs,
                    train_loss,
                    val_loss,
                    optimiser.param_groups[0]["lr"],
                )
            )
        if monitoring and epoch - best_epoch >= cfg.patience:
            stopped_early = True
            break
    if best_epoch >= 0:
        model.load_state_dict(best_state)
    model.eval()
    after = _eval_loss(model, spec.loss_fn, fit, fixed_train, last_epoch, spec.batch_size)
    return StageReport(
        model=spec.model_name,
        stage=spec.stage,
        epochs_run=epochs_run,
        best_epoch=best_epoch + 1,
        best_val_loss=best_val,
        train_loss_before=before,
        train_loss_after=after,
        stopped_early=stopped_early,
        cancelled=cancelled,
        seconds=time.perf_counter() - started,
    )
