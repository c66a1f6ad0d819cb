"""Online fine-tuning: only the transition changes, the input is never mutated, the gate works."""

from __future__ import annotations

import copy
import threading

import numpy as np
import pytest
import torch

from models.fine_tune import fine_tune_transition
from models.uvae_ssm import UVAESSM
from tests.modeling_toy import toy_series

torch.set_num_threads(1)  # tiny networks: threads only add contention on the shared 2-core machine


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    s = toy_series(1, 300, seed=5)[0]
    return s.map_mmhg, s.infusion_ml_min


@pytest.fixture
def model() -> UVAESSM:
    torch.manual_seed(0)
    m = UVAESSM(window=20, latent_dim=6, hidden=16)
    m.set_normalisation(60.0, 20.0)
    return m


def test_only_transition_parameters_change_and_the_input_is_untouched(model: UVAESSM, data) -> None:
    before = copy.deepcopy(model.state_dict())
    result = fine_tune_transition(model, *data, epochs=12, lr=2e-3, seed=1)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), f"input model mutated at {key}"
    assert result.model is not model and result.epochs_run == 12 and result.n_windows == 280
    assert result.accepted, result.reason
    assert result.rmse_after_mmhg <= result.rmse_before_mmhg
    changed = {k for k, v in result.model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("transition_net.") for k in changed), changed
    assert all(p.requires_grad for p in result.model.parameters())


def test_the_gate_rejects_a_worse_network(model: UVAESSM, data) -> None:
    good = fine_tune_transition(model, *data, epochs=30, lr=3e-3, seed=1)
    assert good.accepted, good.reason
    result = fine_tune_transition(good.model, *data, epochs=2, lr=1.0, seed=1)  # a destructive step size
    assert not result.accepted and "rejected" in result.reason
    assert result.rmse_after_mmhg > result.rmse_before_mmhg == pytest.approx(good.rmse_after_mmhg)
    for key, value in result.model.state_dict().items():
        assert torch.equal(value, good.model.state_dict()[key])


def test_cancellation_and_too_little_data(model: UVAESSM, data) -> None:
    result = fine_tune_transition(model, *data, should_stop=lambda: True)
    assert result.cancelled and not result.accepted and result.epochs_run == 0
    short = fine_tune_transition(model, data[0][:25], data[1][:25])
    assert not short.accepted and "too little data" in short.reason
    with pytest.raises(ValueError):
        fine_tune_transition(model, data[0], data[1][:-1])


def test_fine_tuning_in_a_thread_beside_inference_is_deterministic(model: UVAESSM, data) -> None:
    reference = fine_tune_transition(model, *data, epochs=2, seed=3)
    results = []
    worker = threading.Thread(
        target=lambda: results.append(fine_tune_transition(model, *data, epochs=2, seed=3))
    )
    worker.start()
    for _ in range(20):
        model.predict(np.full(20, 60.0), np.zeros(20), np.full(20, 40.0), n_samples=5)
    worker.join()
    for key, value in reference.model.state_dict().items():
        assert torch.equal(value, results[0].model.state_dict()[key]), key
