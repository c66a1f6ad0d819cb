"""Training hyperparameters (``TrainConfig``, the shipped defaults per model) and the reports and
callbacks of a training run."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any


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


ProgressFn = Callable[[ProgressEvent], None]
StopFn = Callable[[], bool]
