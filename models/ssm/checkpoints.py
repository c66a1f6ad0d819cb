"""Shipped weights: save and load the UVAE-SSM and BNSSM with a model card that proves what they are.

A checkpoint folder holds ``uvae_ssm.pt``, ``bnssm.pt``, ``model_card.json`` (one card per model:
version, sha256 of the weight file, architecture config, cohort generator version and seed, split,
hyperparameters, training time, evaluation figures) and a human-readable ``model_card.md``.
Loading recomputes the sha256 and compares the stored architecture with the card; any mismatch
raises ``CheckpointError`` with a message that says which file and which field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import torch

from models.ssm.bnssm import BNSSM
from models.ssm.uvae_ssm import UVAESSM

DEFAULT_DIR = Path(__file__).resolve().parents[1] / "checkpoints"  # models/checkpoints/: the shipped weights
CARD_FILE = "model_card.json"
CARD_MARKDOWN = "model_card.md"
MODEL_VERSION = "2.0.0"  # 2: disturbance input, process noise, calibrated sigma (cohort-2)
CHECKPOINT_FORMAT = "rdss-checkpoint-2"

ModelKind = Literal["uvae_ssm", "bnssm"]
FILE_NAMES: dict[str, str] = {"uvae_ssm": "uvae_ssm.pt", "bnssm": "bnssm.pt"}
VERSION_PREFIX: dict[str, str] = {"uvae_ssm": "uvae-ssm", "bnssm": "bnssm"}


class CheckpointError(Exception):
    """A checkpoint is missing, corrupted, or does not match its model card."""


@dataclass
class ModelCard:
    """What a shipped weight file is, where it came from and how well it does."""

    model: str
    version: str
    file: str
    sha256: str
    config: dict[str, Any]
    cohort: dict[str, Any] = field(default_factory=dict)  # name, generator_version, seed
    split: dict[str, Any] = field(default_factory=dict)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)  # wall time, epochs run, final losses
    metrics: dict[str, Any] = field(default_factory=dict)  # evaluation figures (percent)
    created_utc: str = ""
    notes: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelCard:
        names = {f.name for f in dataclasses.fields(cls)}
        missing = {"model", "version", "file", "sha256", "config"} - data.keys()
        if missing:
            raise CheckpointError(f"model card entry lacks {sorted(missing)}")
        return cls(**{k: v for k, v in data.items() if k in names})


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 16), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_cards(directory: Path) -> dict[str, ModelCard]:
    path = directory / CARD_FILE
    if not path.is_file():
        raise CheckpointError(
            f"no model card at {path}; train with `python -m models train --out {directory}`"
        )
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"cannot read model card {path}: {exc}") from exc
    return {kind: ModelCard.from_dict(entry) for kind, entry in raw.get("models", {}).items()}


def write_cards(directory: Path, cards: dict[str, ModelCard]) -> None:
    payload = {"format": CHECKPOINT_FORMAT, "models": {k: c.to_dict() for k, c in sorted(cards.items())}}
    (directory / CARD_FILE).write_text(
        json.dumps(payload, indent=2, allow_nan=False) + "\n", encoding="utf-8"
    )
    (directory / CARD_MARKDOWN).write_text(render_markdown(cards), encoding="utf-8")


def save_model(
    model: UVAESSM | BNSSM,
    directory: Path,
    *,
    cohort: dict[str, Any] | None = None,
    split: dict[str, Any] | None = None,
    hyperparameters: dict[str, Any] | None = None,
    training: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    notes: str = "",
) -> ModelCard:
    """Write the weights and (re)write this model's entry of the folder's model card."""
    kind: ModelKind = "uvae_ssm" if isinstance(model, UVAESSM) else "bnssm"
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / FILE_NAMES[kind]
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "kind": kind, "config": model.config, "state_dict": state}, path)
    digest = sha256_of(path)
    cards = read_cards(directory) if (directory / CARD_FILE).is_file() else {}
    card = ModelCard(
        model=kind,
        version=f"{VERSION_PREFIX[kind]}-{MODEL_VERSION}+{digest[:12]}",
        file=path.name,
        sha256=digest,
        config=model.config,
        cohort=cohort or {},
        split=split or {},
        hyperparameters=hyperparameters or {},
        training=training or {},
        metrics=metrics or {},
        created_utc=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        notes=notes,
    )
    cards[kind] = card
    write_cards(directory, cards)
    return card


def update_metrics(directory: Path, kind: ModelKind, metrics: dict[str, Any]) -> ModelCard:
    """Record evaluation figures in an existing card (the weights and their hash are untouched)."""
    cards = read_cards(directory)
    if kind not in cards:
        raise CheckpointError(f"model card in {directory} has no entry for {kind}")
    cards[kind].metrics = metrics
    write_cards(directory, cards)
    return cards[kind]


def _resolve(path: Path | None, kind: ModelKind) -> tuple[Path, Path]:
    """(weight file, folder) from a folder, a weight file, or the default folder."""
    target = DEFAULT_DIR if path is None else Path(path)
    if target.is_dir():
        return target / FILE_NAMES[kind], target
    return target, target.parent


def _load(path: Path | None, kind: ModelKind) -> tuple[dict[str, Any], ModelCard]:
    weights, directory = _resolve(path, kind)
    if not weights.is_file():
        raise CheckpointError(f"no {kind} checkpoint at {weights}")
    cards = read_cards(directory)
    card = cards.get(kind)
    if card is None:
        raise CheckpointError(f"model card in {directory} has no entry for {kind}")
    if card.file != weights.name:
        raise CheckpointError(f"model card for {kind} describes {card.file!r}, not {weights.name!r}")
    digest = sha256_of(weights)
    if digest != card.sha256:
        raise CheckpointError(
            f"sha256 mismatch for {weights}: file has {digest[:12]}..., model card expects {card.sha256[:12]}... "
            "(the weights were changed or replaced without updating the card)"
        )
    try:
        payload = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a corrupt archive
        raise CheckpointError(f"cannot read {weights}: {exc}") from exc
    if payload.get("format") != CHECKPOINT_FORMAT or payload.get("kind") != kind:
        raise CheckpointError(f"{weights} is not a {kind} checkpoint of format {CHECKPOINT_FORMAT}")
    if payload["config"] != card.config:
        diff = sorted(
            k
            for k in set(payload["config"]) | set(card.config)
            if payload["config"].get(k) != card.config.get(k)
        )
        raise CheckpointError(
            f"configuration mismatch between {weights} and its model card in field(s) {diff}"
        )
    return payload, card


def _build(model: UVAESSM | BNSSM, payload: dict[str, Any], kind: str) -> None:
    expected = model.config
    if payload["config"] != expected:
        diff = sorted(k for k in expected if payload["config"].get(k) != expected.get(k))
        raise CheckpointError(f"{kind} checkpoint config differs from this code's architecture in {diff}")
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{kind} weights do not fit the architecture: {exc}") from exc
    model.eval()


def load_uvae_ssm(path: Path | None = None) -> tuple[UVAESSM, ModelCard]:
    """The UVAE-SSM from a checkpoint folder or ``uvae_ssm.pt`` (default: the shipped one)."""
    payload, card = _load(path, "uvae_ssm")
    model = UVAESSM.from_config(payload["config"])
    _build(model, payload, "uvae_ssm")
    return model, card


def load_bnssm(path: Path | None = None) -> tuple[BNSSM, ModelCard]:
    """The BNSSM from a checkpoint folder or ``bnssm.pt`` (default: the shipped one)."""
    payload, card = _load(path, "bnssm")
    model = BNSSM.from_config(payload["config"])
    _build(model, payload, "bnssm")
    return model, card


def render_markdown(cards: dict[str, ModelCard]) -> str:
    """A short human-readable model card (the JSON is authoritative)."""
    lines = ["# Model card: shipped UVAE-SSM and BNSSM weights", ""]
    lines.append(
        "Synthetic data only: every figure below comes from the cohort generator named in its section."
    )
    for kind, card in sorted(cards.items()):
        lines += ["", f"## {kind}: `{card.version}`", ""]
        lines.append(f"- file `{card.file}`, sha256 `{card.sha256}`")
        lines.append(f"- created {card.created_utc}")
        if card.cohort:
            lines.append(
                "- training cohort: " + ", ".join(f"{k} `{v}`" for k, v in sorted(card.cohort.items()))
            )
        if card.split:
            lines.append(
                "- split: " + "; ".join(f"{k}: {', '.join(map(str, v))}" for k, v in card.split.items())
            )
        lines.append("- architecture: " + ", ".join(f"{k}={v}" for k, v in card.config.items()))
        if card.hyperparameters:
            lines.append("- hyperparameters: `" + json.dumps(card.hyperparameters, sort_keys=True) + "`")
        if card.training:
            lines.append("- training: `" + json.dumps(card.training, sort_keys=True) + "`")
        if card.metrics:
            lines += [
                "",
                "| cohort | subject | RMSE % | MAE % | MDAPE % | +-2 sigma coverage % |",
                "|---|---|---|---|---|---|",
            ]
            for cohort_name, subjects in card.metrics.items():
                if not isinstance(subjects, dict):
                    continue
                for subject, m in subjects.items():
                    if not isinstance(m, dict):
                        continue
                    cov = m.get("coverage_2sigma")
                    lines.append(
                        f"| {cohort_name} | {subject} | {m.get('rmse', float('nan')):.2f} | {m.get('mae', float('nan')):.2f} "
                        f"| {m.get('mdape', float('nan')):.2f} | {'' if cov is None else f'{cov:.1f}'} |"
                    )
        if card.notes:
            lines += ["", card.notes]
    return "\n".join(lines) + "\n"
