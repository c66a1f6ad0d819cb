"""UVAE-SSM weights <-> bytes for the model_versions table (a state dict; the architecture comes from the card)."""

from __future__ import annotations

import copy
import hashlib
import io
from typing import Any

import torch

from models.ssm.uvae_ssm import UVAESSM


def to_bytes(model: UVAESSM) -> bytes:
    buffer = io.BytesIO()
    torch.save({"config": model.config, "state_dict": model.state_dict()}, buffer)
    return buffer.getvalue()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class IntegrityError(RuntimeError):
    """Stored weights whose sha256 is not the one recorded with them (corruption or tampering)."""


def verified(data: bytes, expected_sha256: str) -> bytes:
    digest = sha256(data)
    if digest != expected_sha256:
        raise IntegrityError(
            f"weights sha256 {digest[:12]}... does not match the recorded {expected_sha256[:12]}..."
        )
    return data


def from_bytes(data: bytes) -> UVAESSM:
    payload: dict[str, Any] = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    model = UVAESSM.from_config(payload["config"])
    model.load_state_dict(payload["state_dict"], strict=True)
    model.eval()
    return model


def private_copy(model: UVAESSM) -> UVAESSM:
    """Each session owns its model: a deep copy, so a fine-tune never touches another session."""
    clone = copy.deepcopy(model)
    clone.eval()
    return clone
