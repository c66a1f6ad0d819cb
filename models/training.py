"""The paper's three-stage curriculum for the UVAE-SSM and the BNSSM, and online fine-tuning.

Pure functions: data (arrays) in, weights and reports out; explicit seeds; optional ``progress`` and
``should_stop`` callbacks. Nothing here touches global RNG state, so a fine-tune can run in a
background thread while other threads use the same model for inference.

Stages (paper section III):

1. representation: UVAE-SSM as a VAE, ``w_nll * NLL(y_k | decode(x_k)) + w_kl * beta_t * KL(q || N(0, I))``
   with ``beta_t`` annealed linearly 0 -> 1 over ``kl_anneal_epochs``; BNSSM as a deterministic AE (MSE);
2. transition consistency: ``w_t * |f(x_k, u_k) - enc(window_{k+1})|^2 + w_o * L_y(decode(f(x_k, u_k)), y_{k+1})``
   (targets encoded from the measured window at k+1 and held fixed), plus the stage-1 loss so that the
   pair stays a valid (V)AE; the BNSSM averages over ``T`` weight draws and adds ``lambda_KL * KL``;
3. rollout: the same two terms summed over a 50-step (5-min) recursion on the model's own states.

``L_y`` is the Gaussian NLL for the UVAE-SSM (its decoder is probabilistic) and MSE for the BNSSM.
Losses are in normalised MAP units ``(y - y_mean) / y_std``. Samples flagged as artefacts are never
used as targets (their windows still enter the encoder as recorded).
"""

from __future__ import annotations

import copy
import math
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from models.bnssm import BNSSM
from models.uvae_ssm import UVAESSM

LOG_2PI = math.log(2.0 * math.pi)


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------
@dataclass
class Series:
    """One recorded subject: MAP readings and the rate running over each following interval."""

    subject_id: str
    map_mmhg: np.ndarray
    infusion_ml_min: np.ndarray
    artefact_mask: np.ndarray | None = None
    hemorrhage_ml_min: np.ndarray | None = None  # the protocol's bleeding over each interval (None: none)


@dataclass
class WindowSet:
    """All encoder windows of a list of series, contiguous per subject (index i+j is step k+j).

    Encoder windows hold the artefact-repaired readings (``hold_last_valid``); ``y_now`` the recorded ones.

    ``map_win[i] = y[k-N+1..k]``, ``inf_win[i] = u[k-N..k-1]``, ``y_now[i] = y[k]``, ``u_now[i] = u[k]``,
    ``h_now[i] = h[k]`` (the bleeding over the interval after reading k: the disturbance input),
    ``valid[i]`` is False where ``y[k]`` is an artefact, ``left[i]`` is how many further steps of the same
    subject follow (so a rollout of H steps from i needs ``left[i] >= H``).
    """

    map_win: torch.Tensor
    inf_win: torch.Tensor
    y_now: torch.Tensor
    u_now: torch.Tensor
    h_now: torch.Tensor
    valid: torch.Tensor
    left: torch.Tensor
    subject: np.ndarray

    def __len__(self) -> int:
        return int(self.y_now.shape[0])

    def starts(self, horizon: int) -> np.ndarray:
        """Indices from which a ``horizon``-step rollout stays inside one subject."""
        return np.flatnonzero(self.left.numpy() >= horizon)


def hold_last_valid(map_mmhg: np.ndarray, artefact_mask: np.ndarray | None) -> np.ndarray:
    """MAP with each flagged artefact replaced by the last valid reading (the first valid one at the start).

    This is what a bedside signal-quality filter feeds the encoder; targets flagged as artefacts are
    excluded from every loss and score instead.
    """
    y = np.asarray(map_mmhg, dtype=np.float64).copy()
    if artefact_mask is None:
        return y
    bad = np.asarray(artefact_mask, dtype=bool) | ~np.isfinite(y)
    if not bad.any():
        return y
    if bad.all():
        raise ValueError("every reading is flagged as an artefact")
    idx = np.where(~bad, np.arange(y.size), -1)
    np.maximum.accumulate(idx, out=idx)
    first_valid = int(np.flatnonzero(~bad)[0])
    idx[idx < 0] = first_valid
    return y[idx]


def build_windows(series: Sequence[Series], window: int) -> WindowSet:
    maps, infs, ys, us, hs, valid, left, subj = [], [], [], [], [], [], [], []
    for s in series:
        raw = np.asarray(s.map_mmhg, dtype=np.float64)
        y = hold_last_valid(raw, s.artefact_mask)
        u = np.asarray(s.infusion_ml_min, dtype=np.float64)
        h = np.zeros_like(u) if s.hemorrhage_ml_min is None else np.asarray(s.hemorrhage_ml_min, dtype=np.float64)
        if y.shape != u.shape or y.ndim != 1 or h.shape != u.shape:
            raise ValueError(f"{s.subject_id}: MAP and infusion must be 1-D arrays of equal length")
        if y.size <= window + 1:
            raise ValueError(f"{s.subject_id}: {y.size} samples are too few for a window of {window}")
        ks = np.arange(window, y.size)
        y_view = np.lib.stride_tricks.sliding_window_view(y, window)  # row j = y[j..j+N-1]
        u_view = np.lib.stride_tricks.sliding_window_view(u, window)
        maps.append(y_view[ks - window + 1])
        infs.append(u_view[ks - window])
        ys.append(y[ks])
        us.append(u[ks])
        hs.append(h[ks])
        mask = (
            np.zeros(y.size, dtype=bool)
            if s.artefact_mask is None
            else np.asarray(s.artefact_mask, dtype=bool)
        )
        valid.append(~mask[ks] & np.isfinite(y[ks]))
        left.append(y.size - 1 - ks)
        subj.append(np.full(ks.size, s.subject_id, dtype=object))
    return WindowSet(
        map_win=torch.tensor(np.concatenate(maps), dtype=torch.float32),
        inf_win=torch.tensor(np.concatenate(infs), dtype=torch.float32),
        y_now=torch.tensor(np.concatenate(ys), dtype=torch.float32),
        u_now=torch.tensor(np.concatenate(us), dtype=torch.float32),
        h_now=torch.tensor(np.concatenate(hs), dtype=torch.float32),
        valid=torch.tensor(np.concatenate(valid)),
        left=torch.tensor(np.concatenate(left)),
        subject=np.concatenate(subj),
    )


def normalisation_of(series: Sequence[Series]) -> tuple[float, float]:
    """Mean and std of the non-artefact MAP readings (call with training subjects only)."""
    values = []
    for s in series:
        y = np.asarray(s.map_mmhg, dtype=np.float64)
        mask = (
            np.zeros(y.size, dtype=bool)
            if s.artefact_mask is None
            else np.asarray(s.artefact_mask, dtype=bool)
        )
        values.append(y[~mask & np.isfinite(y)])
    flat = np.concatenate(values)
    return float(flat.mean()), float(flat.std())


# ------------------------------------------------------------------------------------------------
# Configuration and reports
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    window: int = 20
    latent_dim: int = 6
    hidden: int = 48
    n_hidden_layers: int = 2
    batch_size: int = 256
    rollout_batch_size: int = 128
    lr: float = 1e-3
    rollout_lr: float = 3e-4
    weight_decay: float = 1e-5
    grad_clip: float = 1.0
    scheduler_patience: int = 4
    scheduler_factor: float = 0.5
    patience: int = 15  # early-stopping patience (epochs without a better validation loss)
    # stage 1
    vae_epochs: int = 160
    w_nll: float = 10.0
    w_kl: float = 1.0
    kl_anneal_epochs: int = 120
    # stages 2-3 keep the stage-1 (V)AE loss with this weight so the pair stays an autoencoder
    dynamics_ae_weight: float = 0.03
    # which parameters stages 2 and 3 train: "all" (joint with the (V)AE term) or "transition" only
    stage2_trains: str = "all"
    stage3_trains: str = "all"
    transition_lr: float = 1e-3
    # stage 2
    transition_epochs: int = 40
    w_t: float = 1.0
    w_o: float = 0.3
    # stage 3
    rollout_epochs: int = 40
    rollout_steps: int = 50
    rollout_starts_per_epoch: int = 2048
    windows_per_epoch: int | None = 4096  # sampled each epoch (None: all windows)
    # BNSSM: the KL is weighed as in the dataset's ELBO, 1 / (number of training windows)
    bnn_mc_samples: int = 4
    kl_scale: float = 1.0  # multiplies 1 / n_windows (1.0: the plain ELBO)
    prior_sigma: float = 1.0
    rho_lr: float = 1e-2  # posterior stds move on a log scale: they need a larger step than the means
    # validation: animals drawn (seeded) from the training subjects, never the held-out ones
    n_validation_subjects: int = 2
    max_validation_samples: int = 1024  # fixed seeded subset of the validation windows, per stage
    # minutes of instrumented baseline rest (no bleed, no fluid) before each record: a study records a
    # baseline before the first bleed, and without it no window ever shows a steady normovolemic state
    rest_baseline_min: float = 30.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# The BNSSM's stage 3 trains the Bayesian transition only (its deterministic AE is fixed after
# stage 2): on the validation animals this gave a lower VPG error than joint training.
BNSSM_OVERRIDES: dict[str, Any] = {
    "stage3_trains": "transition",
    "rollout_lr": 5e-4,
    "dynamics_ae_weight": 0.1,
}


def default_config(model: str, seed: int = 0, *, quick: bool = False) -> TrainConfig:
    """The shipped hyperparameters of ``model`` ("uvae_ssm" or "bnssm")."""
    if model not in ("uvae_ssm", "bnssm"):
        raise ValueError(f"unknown model {model!r}")
    cfg = TrainConfig(seed=seed)
    if model == "bnssm":
        cfg = replace(cfg, **BNSSM_OVERRIDES)
    return replace(cfg, **QUICK_OVERRIDES) if quick else cfg


QUICK_OVERRIDES: dict[str, Any] = {
    "vae_epochs": 30,
    "kl_anneal_epochs": 20,
    "transition_epochs": 8,
    "rollout_epochs": 6,
    "windows_per_epoch": 2048,
    "rollout_starts_per_epoch": 512,
    "patience": 5,
}


@dataclass
class ProgressEvent:
    model: str
    stage: str
    epoch: int
    epochs: int
    train_loss: float
    val_loss: float
    lr: float


@dataclass
class StageReport:
    model: str
    stage: str
    epochs_run: int
    best_epoch: int
    best_val_loss: float
    train_loss_before: float  # the stage objective on a fixed training subset, before the stage
    train_loss_after: float  # ... and after (best weights restored)
    stopped_early: bool
    cancelled: bool
    seconds: float


@dataclass
class TrainReport:
    stages: list[StageReport] = field(default_factory=list)
    seconds: float = 0.0
    cancelled: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "seconds": self.seconds,
            "cancelled": self.cancelled,
            "stages": [asdict(s) for s in self.stages],
        }


class TrainingCancelled(Exception):
    """Raised internally when ``should_stop`` answers True."""


ProgressFn = Callable[[ProgressEvent], None]
StopFn = Callable[[], bool]


def kl_beta(epoch: int, anneal_epochs: int) -> float:
    """Linear KL annealing: 0 at epoch 0, 1 from ``anneal_epochs`` on (epochs counted from 0)."""
    if anneal_epochs <= 0:
        return 1.0
    return min(1.0, epoch / anneal_epochs)


# ------------------------------------------------------------------------------------------------
# Loss pieces (normalised units)
# ------------------------------------------------------------------------------------------------
def gaussian_nll(
    y: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood over the samples with ``weight`` 1 (all in y_std units)."""
    nll = 0.5 * ((y - mu) / sigma) ** 2 + torch.log(sigma) + 0.5 * LOG_2PI
    return (nll * weight).sum() / weight.sum().clamp_min(1.0)


def masked_mse(a: torch.Tensor, b: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return (((a - b) ** 2) * weight).sum() / weight.sum().clamp_min(1.0)


def kl_standard_normal(mu: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of ``KL(N(mu, std^2) || N(0, I))`` summed over latent dimensions."""
    return (0.5 * (mu**2 + std**2 - 1.0) - torch.log(std)).sum(-1).mean()


def _norm(model: UVAESSM | BNSSM, y: torch.Tensor) -> torch.Tensor:
    return (y - model.y_mean) / model.y_std


# --- UVAE-SSM objectives ---------------------------------------------------------------------
def uvae_vae_loss(
    model: UVAESSM,
    data: WindowSet,
    idx: torch.Tensor,
    cfg: TrainConfig,
    beta: float,
    gen: torch.Generator | None,
) -> torch.Tensor:
    mu_x, std_x = model.encode(data.map_win[idx], data.inf_win[idx])
    x = model.sample_latent(mu_x, std_x, gen) if gen is not None else mu_x
    mu_y, sigma_y = model.decode(x)
    w = data.valid[idx].float()
    nll = gaussian_nll(_norm(model, data.y_now[idx]), _norm(model, mu_y), sigma_y / model.y_std, w)
    return cfg.w_nll * nll + cfg.w_kl * beta * kl_standard_normal(mu_x, std_x)


def uvae_rollout_loss(
    model: UVAESSM,
    data: WindowSet,
    idx: torch.Tensor,
    cfg: TrainConfig,
    steps: int,
    gen: torch.Generator | None,
    targets: torch.Tensor | None = None,
    disturbance: torch.Tensor | None = None,
) -> torch.Tensor:
    """``w_t |x_hat_{k+j} - enc(window_{k+j})|^2 + w_o NLL(y_{k+j})`` averaged over j = 1..steps.

    The NLL's variance is the decoder's plus the process noise accumulated over j steps. The disturbance
    input is the record's bleeding (``data.h_now``) unless ``disturbance`` (one value per window) is given.
    ``targets`` may hold precomputed encoder means of every window of ``data`` (frozen encoder).
    """
    mu_x, std_x = model.encode(data.map_win[idx], data.inf_win[idx])
    x = model.sample_latent(mu_x, std_x, gen) if gen is not None else mu_x
    ahead = idx[:, None] + torch.arange(1, steps + 1)  # [B, steps]
    d_all = data.h_now if disturbance is None else disturbance
    states = []
    for j in range(steps):
        x = model.transition(x, data.u_now[ahead[:, j] - 1], d_all[ahead[:, j] - 1])
        states.append(x)
    xs = torch.stack(states, dim=1)  # [B, steps, L]
    if targets is None:
        with torch.no_grad():
            flat = ahead.reshape(-1)
            target = model.encode(data.map_win[flat], data.inf_win[flat])[0].reshape(xs.shape)
    else:
        target = targets[ahead]
    mu_y, sigma_y = model.decode(xs)
    w = data.valid[ahead].float()
    l_x = ((xs - target) ** 2).sum(-1).mean()
    steps_ahead = torch.arange(1, steps + 1, dtype=sigma_y.dtype)
    sigma_total = torch.sqrt((sigma_y / model.y_std) ** 2 + steps_ahead * torch.exp(model.log_process_var))
    l_y = gaussian_nll(_norm(model, data.y_now[ahead]), _norm(model, mu_y), sigma_total, w)
    return cfg.w_t * l_x + cfg.w_o * l_y


# --- BNSSM objectives ------------------------------------------------------------------------
def bnssm_ae_loss(model: BNSSM, data: WindowSet, idx: torch.Tensor) -> torch.Tensor:
    x = model.encode(data.map_win[idx], data.inf_win[idx])
    y_hat = model.decode(x)
    return masked_mse(_norm(model, y_hat), _norm(model, data.y_now[idx]), data.valid[idx].float())


def bnssm_rollout_loss(
    model: BNSSM,
    data: WindowSet,
    idx: torch.Tensor,
    cfg: TrainConfig,
    steps: int,
    gen: torch.Generator | None,
    kl_weight: float = 0.0,
) -> torch.Tensor:
    """Negative ELBO per data point: expected transition loss over ``T`` weight draws (one draw per
    trajectory, Gaussian likelihood with the learned observation std) + ``kl_weight * KL``."""
    n_draws = cfg.bnn_mc_samples if gen is not None else 1
    weights = model.transition_net.sample_weights(n_draws, gen) if gen is not None else None
    x = model.encode(data.map_win[idx], data.inf_win[idx]).unsqueeze(0).expand(n_draws, -1, -1)
    ahead = idx[:, None] + torch.arange(1, steps + 1)  # [B, steps]
    states = []
    for j in range(steps):
        x = model.transition(
            x,
            data.u_now[ahead[:, j] - 1].unsqueeze(0).expand(n_draws, -1),
            weights,
            data.h_now[ahead[:, j] - 1].unsqueeze(0).expand(n_draws, -1),
        )
        states.append(x)
    xs = torch.stack(states, dim=2)  # [T, B, steps, L]
    with torch.no_grad():
        flat = ahead.reshape(-1)
        target = model.encode(data.map_win[flat], data.inf_win[flat]).reshape(xs.shape[1:])
    w = data.valid[ahead].float().expand(n_draws, -1, -1)
    l_x = ((xs - target) ** 2).sum(-1).mean()
    obs_std = torch.exp(model.log_obs_std).expand(w.shape)
    l_y = gaussian_nll(
        _norm(model, data.y_now[ahead]).expand(n_draws, -1, -1), _norm(model, model.decode(xs)), obs_std, w
    )
    return cfg.w_t * l_x + cfg.w_o * l_y + kl_weight * model.kl()


# ------------------------------------------------------------------------------------------------
# The generic stage loop
# ------------------------------------------------------------------------------------------------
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
    groups: list[dict[str, Any]] = [{"params": [p for p in spec.params if id(p) not in fast_ids], "lr": spec.lr}]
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


# ------------------------------------------------------------------------------------------------
# Curricula
# ------------------------------------------------------------------------------------------------
def split_validation(
    series: Sequence[Series], n_validation: int, seed: int
) -> tuple[list[Series], list[Series]]:
    """Seeded choice of ``n_validation`` of the training subjects for early stopping (the rest fit)."""
    if n_validation <= 0:
        return list(series), []
    if n_validation >= len(series):
        raise ValueError(f"need more than {n_validation} training subjects, got {len(series)}")
    rng = np.random.default_rng(seed + 7919)
    chosen = set(rng.choice(len(series), size=n_validation, replace=False).tolist())
    return [s for i, s in enumerate(series) if i not in chosen], [
        s for i, s in enumerate(series) if i in chosen
    ]


def _trained(model: UVAESSM | BNSSM, which: str) -> list[nn.Parameter]:
    if which == "all":
        return list(model.parameters())
    if which == "transition":  # the transition and the noise it carries (process or observation)
        noise = model.log_process_var if isinstance(model, UVAESSM) else model.log_obs_std
        return [*model.transition_net.parameters(), noise]
    raise ValueError(f"unknown parameter group {which!r}; expected 'all' or 'transition'")


def uvae_stage_specs(model: UVAESSM, cfg: TrainConfig) -> list[StageSpec]:
    """The UVAE-SSM curriculum: VAE pretraining, transition consistency, 50-step rollout."""
    enc_dec = list(model.encoder.parameters()) + list(model.decoder.parameters())
    stage2 = _trained(model, cfg.stage2_trains)
    stage3 = _trained(model, cfg.stage3_trains)

    def vae(data: WindowSet, idx: torch.Tensor, epoch: int, gen: torch.Generator | None) -> torch.Tensor:
        return uvae_vae_loss(model, data, idx, cfg, kl_beta(epoch, cfg.kl_anneal_epochs), gen)

    def consistency(
        data: WindowSet, idx: torch.Tensor, epoch: int, gen: torch.Generator | None
    ) -> torch.Tensor:
        return cfg.dynamics_ae_weight * uvae_vae_loss(model, data, idx, cfg, 1.0, gen) + uvae_rollout_loss(
            model, data, idx, cfg, 1, gen
        )

    def rollout(data: WindowSet, idx: torch.Tensor, epoch: int, gen: torch.Generator | None) -> torch.Tensor:
        return cfg.dynamics_ae_weight * uvae_vae_loss(model, data, idx, cfg, 1.0, gen) + uvae_rollout_loss(
            model, data, idx, cfg, cfg.rollout_steps, gen
        )

    return [
        StageSpec(
            "uvae_ssm",
            "1-vae",
            enc_dec,
            vae,
            0,
            cfg.vae_epochs,
            cfg.batch_size,
            cfg.windows_per_epoch,
            cfg.lr,
            cfg.seed + 11,
            min(cfg.kl_anneal_epochs, cfg.vae_epochs),
        ),
        StageSpec(
            "uvae_ssm",
            "2-transition",
            stage2,
            consistency,
            1,
            cfg.transition_epochs,
            cfg.batch_size,
            cfg.windows_per_epoch,
            cfg.transition_lr,
            cfg.seed + 12,
        ),
        StageSpec(
            "uvae_ssm",
            "3-rollout",
            stage3,
            rollout,
            cfg.rollout_steps,
            cfg.rollout_epochs,
            cfg.rollout_batch_size,
            cfg.rollout_starts_per_epoch,
            cfg.rollout_lr,
            cfg.seed + 13,
        ),
    ]


def bnssm_kl_weight(cfg: TrainConfig, n_fit_windows: int, steps: int) -> float:
    """The KL's weight per likelihood term in the ELBO: ``w_o`` (the likelihood's weight) / terms.

    The loss is a mean over windows and rollout steps, so the ELBO
    ``sum_{i,j} E_q[log p(y_{i+j} | w)] - KL(q || p)`` divided by its number of likelihood terms
    (``N`` windows x ``steps``) gives ``mean NLL + KL / (N steps)``.
    """
    return cfg.kl_scale * cfg.w_o / max(n_fit_windows * steps, 1)


def bnssm_stage_specs(model: BNSSM, cfg: TrainConfig, n_fit_windows: int = 25_000) -> list[StageSpec]:
    """The BNSSM curriculum: AE (MSE), Bayesian transition consistency, 50-step rollout (negative ELBO)."""
    enc_dec = list(model.encoder.parameters()) + list(model.decoder.parameters())
    stage2 = _trained(model, cfg.stage2_trains)
    stage3 = _trained(model, cfg.stage3_trains)
    rhos = [p for name, p in model.transition_net.named_parameters() if name.endswith("_rho")]

    def ae(data: WindowSet, idx: torch.Tensor, epoch: int, gen: torch.Generator | None) -> torch.Tensor:
        return bnssm_ae_loss(model, data, idx)

    def consistency(
        data: WindowSet, idx: torch.Tensor, epoch: int, gen: torch.Generator | None
    ) -> torch.Tensor:
        return cfg.dynamics_ae_weight * bnssm_ae_loss(model, data, idx) + bnssm_rollout_loss(
            model, data, idx, cfg, 1, gen, bnssm_kl_weight(cfg, n_fit_windows, 1)
        )

    def rollout(data: WindowSet, idx: torch.Tensor, epoch: int, gen: torch.Generator | None) -> torch.Tensor:
        return cfg.dynamics_ae_weight * bnssm_ae_loss(model, data, idx) + bnssm_rollout_loss(
            model, data, idx, cfg, cfg.rollout_steps, gen, bnssm_kl_weight(cfg, n_fit_windows, cfg.rollout_steps)
        )

    return [
        StageSpec(
            "bnssm",
            "1-ae",
            enc_dec,
            ae,
            0,
            cfg.vae_epochs,
            cfg.batch_size,
            cfg.windows_per_epoch,
            cfg.lr,
            cfg.seed + 21,
        ),
        StageSpec(
            "bnssm",
            "2-transition",
            stage2,
            consistency,
            1,
            cfg.transition_epochs,
            cfg.batch_size,
            cfg.windows_per_epoch,
            cfg.transition_lr,
            cfg.seed + 22,
            fast_params=rhos,
            fast_lr=cfg.rho_lr,
        ),
        StageSpec(
            "bnssm",
            "3-rollout",
            stage3,
            rollout,
            cfg.rollout_steps,
            cfg.rollout_epochs,
            cfg.rollout_batch_size,
            cfg.rollout_starts_per_epoch,
            cfg.rollout_lr,
            cfg.seed + 23,
            fast_params=rhos,
            fast_lr=cfg.rho_lr,
        ),
    ]


def _curriculum(
    model: UVAESSM | BNSSM,
    make_specs: Callable[[WindowSet], list[StageSpec]],
    train_series: Sequence[Series],
    cfg: TrainConfig,
    progress: ProgressFn | None,
    should_stop: StopFn | None,
) -> TrainReport:
    started = time.perf_counter()
    model.set_normalisation(*normalisation_of(train_series))
    fit_series, val_series = split_validation(train_series, cfg.n_validation_subjects, cfg.seed)
    fit = build_windows(fit_series, cfg.window)
    val = build_windows(val_series, cfg.window) if val_series else None
    specs = make_specs(fit)
    report = TrainReport()
    for spec in specs:
        stage_report = run_stage(model, spec, fit, val, cfg, progress=progress, should_stop=should_stop)
        report.stages.append(stage_report)
        if stage_report.cancelled:
            report.cancelled = True
            break
    report.seconds = time.perf_counter() - started
    return report


def train_uvae_ssm(
    train_series: Sequence[Series],
    cfg: TrainConfig | None = None,
    *,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> tuple[UVAESSM, TrainReport]:
    """Train a UVAE-SSM from scratch (normalisation from ``train_series`` only)."""
    cfg = cfg or default_config("uvae_ssm")
    torch.manual_seed(cfg.seed)  # initial weights; training itself uses explicit generators
    model = UVAESSM(
        window=cfg.window, latent_dim=cfg.latent_dim, hidden=cfg.hidden, n_hidden_layers=cfg.n_hidden_layers
    )
    report = _curriculum(model, lambda fit: uvae_stage_specs(model, cfg), train_series, cfg, progress, should_stop)
    return model, report


def train_bnssm(
    train_series: Sequence[Series],
    cfg: TrainConfig | None = None,
    *,
    progress: ProgressFn | None = None,
    should_stop: StopFn | None = None,
) -> tuple[BNSSM, TrainReport]:
    """Train a BNSSM from scratch (normalisation from ``train_series`` only)."""
    cfg = cfg or default_config("bnssm")
    torch.manual_seed(cfg.seed + 1)
    model = BNSSM(
        window=cfg.window,
        latent_dim=cfg.latent_dim,
        hidden=cfg.hidden,
        n_hidden_layers=cfg.n_hidden_layers,
        prior_sigma=cfg.prior_sigma,
    )
    report = _curriculum(
        model, lambda fit: bnssm_stage_specs(model, cfg, len(fit)), train_series, cfg, progress, should_stop
    )
    return model, report


def series_from_records(
    records: Sequence[Any], *, rest_baseline_min: float = 0.0, seed: int = 0
) -> list[Series]:
    """``Series`` from ``models.cohort.SubjectRecord``-like objects, optionally with a rest baseline.

    The Rafie records start with the bleed at t = 0, so a window of steady baseline MAP without fluid
    never occurs in them and a model trained on them alone extrapolates a fall from any steady state.
    With ``rest_baseline_min > 0`` each record is preceded by that many minutes of instrumented rest
    (no bleed, no fluid) simulated by ``models.cohort.PhysiologyPatient`` with the subject's own
    parameters and fresh sensor noise (seeded by subject id and ``seed``).
    """
    out = []
    for r in records:
        y = np.asarray(r.map_mmhg, dtype=np.float64)
        u = np.asarray(r.infusion_ml_min, dtype=np.float64)
        mask = getattr(r, "artefact_mask", None)
        bleed = getattr(r, "hemorrhage_ml_min", None)
        h = np.zeros_like(u) if bleed is None else np.asarray(bleed, dtype=np.float64)
        n_rest = round(rest_baseline_min / 0.1)
        if n_rest > 0:
            from models.physiology.patient import PhysiologyPatient

            sensor_seed = (zlib.crc32(r.subject_id.encode()) + seed) % 2**31
            patient = PhysiologyPatient(r.params, seed=sensor_seed, noise=True)
            rest = [patient.map_mmhg] + [patient.step(0.0, 0.0) for _ in range(n_rest - 1)]
            y = np.concatenate((rest, y))
            u = np.concatenate((np.zeros(n_rest), u))
            h = np.concatenate((np.zeros(n_rest), h))
            base = np.zeros(r.map_mmhg.size, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
            mask = np.concatenate((np.zeros(n_rest, dtype=bool), base))
        out.append(Series(r.subject_id, y, u, mask, h))
    return out

