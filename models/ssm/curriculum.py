"""The paper's three-stage curriculum for the UVAE-SSM and the BNSSM (online fine-tuning: ``models.ssm.fine_tune``).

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

import time
from collections.abc import Callable, Sequence

import torch
from torch import nn

from models.ssm.bnssm import BNSSM
from models.ssm.losses import (
    bnssm_ae_loss,
    bnssm_kl_weight,
    bnssm_rollout_loss,
    kl_beta,
    uvae_rollout_loss,
    uvae_vae_loss,
)
from models.ssm.stage_loop import StageSpec, run_stage
from models.ssm.train_config import ProgressFn, StopFn, TrainConfig, TrainReport, default_config
from models.ssm.uvae_ssm import UVAESSM
from models.ssm.windows import Series, WindowSet, build_windows, normalisation_of, split_validation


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
            model,
            data,
            idx,
            cfg,
            cfg.rollout_steps,
            gen,
            bnssm_kl_weight(cfg, n_fit_windows, cfg.rollout_steps),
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
    report = _curriculum(
        model, lambda fit: uvae_stage_specs(model, cfg), train_series, cfg, progress, should_stop
    )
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
