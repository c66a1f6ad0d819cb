"""Online fine-tuning: only the transition changes, the input is never mutated, the gate works."""

from __future__ import annotations

import copy
import threading

import numpy as np
import pytest
import torch

from models.ssm.fine_tune import FineTuneGate, fine_tune_transition, moving_average
from models.ssm.uvae_ssm import UVAESSM
from tests.modeling_toy import toy_series

torch.set_num_threads(1)  # tiny networks: threads only add contention on the shared 2-core machine

# An untrained toy network has no meaningful step-response gain: these tests open the gain check and
# test it on its own below.
OPEN_GAIN = FineTuneGate(max_gain_ratio=float("inf"), anchor_weight=0.0)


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
    result = fine_tune_transition(model, *data, epochs=12, lr=2e-3, seed=1, gate=OPEN_GAIN)
    for key, value in model.state_dict().items():
        assert torch.equal(value, before[key]), f"input model mutated at {key}"
    assert result.model is not model and result.epochs_run == 12 and result.n_windows == 280
    assert result.accepted, result.reason
    assert result.rmse_after_mmhg <= result.rmse_before_mmhg
    changed = {k for k, v in result.model.state_dict().items() if not torch.equal(v, before[k])}
    assert changed and all(k.startswith("transition_net.") for k in changed), changed
    assert all(p.requires_grad for p in result.model.parameters())


def test_the_gate_rejects_a_worse_network(model: UVAESSM, data) -> None:
    good = fine_tune_transition(model, *data, epochs=30, lr=3e-3, seed=1, gate=OPEN_GAIN)
    assert good.accepted, good.reason
    # A destructive step size. Whether one such step lands worse depends on the CPU's floating-point
    # kernels (seed 1 alone got better on one AVX-512 machine), so several seeds: every one that made
    # the held-back fit worse is refused, with the weights it started from.
    results = [
        fine_tune_transition(good.model, *data, epochs=2, lr=1.0, seed=seed, gate=OPEN_GAIN)
        for seed in range(1, 7)
    ]
    worse = [r for r in results if r.rmse_after_mmhg > r.rmse_before_mmhg]
    assert worse, [(r.rmse_before_mmhg, r.rmse_after_mmhg) for r in results]
    for result in worse:
        assert not result.accepted and "rejected" in result.reason
        assert result.rmse_before_mmhg == pytest.approx(good.rmse_after_mmhg)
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
    reference = fine_tune_transition(model, *data, epochs=2, seed=3, gate=OPEN_GAIN)
    results = []
    worker = threading.Thread(
        target=lambda: results.append(fine_tune_transition(model, *data, epochs=2, seed=3, gate=OPEN_GAIN))
    )
    worker.start()
    for _ in range(20):
        model.predict(np.full(20, 60.0), np.zeros(20), np.full(20, 40.0), n_samples=5)
    worker.join()
    for key, value in reference.model.state_dict().items():
        assert torch.equal(value, results[0].model.state_dict()[key]), key


def test_too_few_valid_held_back_readings_refuse_the_update(model: UVAESSM, data) -> None:
    """Issue 12 item 3: a held-back slice of flagged readings cannot judge an update (it used to pass)."""
    mask = np.zeros(data[0].size, dtype=bool)
    mask[-60:] = True  # the whole held-back 20 % (60 readings) flagged
    result = fine_tune_transition(model, *data, epochs=4, seed=1, artefact_mask=mask, gate=OPEN_GAIN)
    assert not result.accepted and "too few valid held-back readings" in result.reason
    assert result.checks["valid_holdback"] == {"value": 0, "min": 30, "passed": False}
    for key, value in model.state_dict().items():
        assert torch.equal(value, result.model.state_dict()[key])


def test_a_flat_infusion_or_a_moving_disturbance_is_refused(model: UVAESSM, data) -> None:
    flat = np.full(data[1].size, 40.0)
    result = fine_tune_transition(model, data[0], flat, epochs=2, seed=1, gate=OPEN_GAIN)
    assert not result.accepted and "excitation" in result.reason
    moving = np.linspace(0.0, 60.0, data[0].size)  # the controller's disturbance estimate ramps up
    result = fine_tune_transition(model, *data, epochs=2, seed=1, gate=OPEN_GAIN, disturbance_ml_min=moving)
    assert not result.accepted and "disturbance" in result.reason
    assert result.checks["disturbance"]["passed"] is False


def test_the_disturbance_check_reads_the_smoothed_estimate_not_its_noise(model: UVAESSM, data) -> None:
    """Issue 11: a steady but noisy estimate (raw range ~40 ml/min) passes; a bleed starting mid-window
    (a 25 ml/min step in the estimate, under the same noise) is still refused."""
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 7.0, data[0].size)
    steady = 30.0 + noise
    result = fine_tune_transition(model, *data, epochs=1, seed=1, gate=OPEN_GAIN, disturbance_ml_min=steady)
    check = result.checks["disturbance"]
    assert check["raw_range_ml_min"] > 30.0 and check["range_ml_min"] < 10.0 and check["passed"] is True
    step = steady + np.where(np.arange(data[0].size) >= 150, 25.0, 0.0)
    result = fine_tune_transition(model, *data, epochs=1, seed=1, gate=OPEN_GAIN, disturbance_ml_min=step)
    assert not result.accepted and result.checks["disturbance"]["passed"] is False
    assert result.checks["disturbance"]["range_ml_min"] > 20.0


def test_moving_average_is_the_mean_of_each_run_of_values() -> None:
    values = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert np.allclose(moving_average(values, 2), [1.5, 2.5, 3.5, 4.5])
    assert np.allclose(moving_average(values, 50), [3.0])  # longer than the data: the overall mean
    assert np.array_equal(moving_average(values, 1), values)


def test_the_gain_check_refuses_an_update_that_collapses_the_infusion_gain(data) -> None:
    """Issue 11 item 4: a fine-tune may not shrink the model's response to fluid beyond a factor."""
    torch.manual_seed(0)
    model = UVAESSM(window=20, latent_dim=6, hidden=16)
    model.set_normalisation(60.0, 20.0)
    with torch.no_grad():  # a model whose MAP clearly responds to the infusion
        model.transition_net.layers[0].weight[:, 6] = 2.0
    reference_gain = fine_tune_transition(model, *data, epochs=0, seed=1, gate=OPEN_GAIN).gain_reference_mmhg
    assert abs(reference_gain) > 0.05
    # a destructive update changes the gain far beyond x2: refused, with the gains recorded
    result = fine_tune_transition(
        model, *data, epochs=3, lr=0.5, seed=1, gate=FineTuneGate(anchor_weight=0.0)
    )
    assert not result.accepted and "gain" in result.reason, result.reason
    assert result.gain_before_mmhg == pytest.approx(result.gain_reference_mmhg)
    assert not (0.5 <= result.gain_after_mmhg / result.gain_reference_mmhg <= 2.0)


def test_the_anchor_keeps_the_update_close_to_the_reference(model: UVAESSM, data) -> None:
    free = fine_tune_transition(model, *data, epochs=8, lr=3e-3, seed=1, gate=OPEN_GAIN)
    anchored = fine_tune_transition(
        model,
        *data,
        epochs=8,
        lr=3e-3,
        seed=1,
        gate=FineTuneGate(max_gain_ratio=float("inf"), anchor_weight=1e3),
    )

    def distance(tuned: UVAESSM) -> float:
        return sum(
            float(((a.detach() - b.detach()) ** 2).sum())
            for a, b in zip(tuned.transition_net.parameters(), model.transition_net.parameters(), strict=True)
        )

    assert distance(anchored.model) < 0.5 * distance(free.model)


def _reference_rollout_loss(model, data, idx, cfg, steps, gen, targets, disturbance):
    """uvae_rollout_loss as it was before its fast path: model.encode and model.transition per step."""
    from models.ssm.losses import _norm, gaussian_nll

    mu_x, std_x = model.encode(data.map_win[idx], data.inf_win[idx])
    x = model.sample_latent(mu_x, std_x, gen)
    ahead = idx[:, None] + torch.arange(1, steps + 1)
    states = []
    for j in range(steps):
        x = model.transition(x, data.u_now[ahead[:, j] - 1], disturbance[ahead[:, j] - 1])
        states.append(x)
    xs = torch.stack(states, dim=1)
    mu_y, sigma_y = model.decode(xs)
    w = data.valid[ahead].float()
    l_x = ((xs - targets[ahead]) ** 2).sum(-1).mean()
    steps_ahead = torch.arange(1, steps + 1, dtype=sigma_y.dtype)
    sigma_total = torch.sqrt((sigma_y / model.y_std) ** 2 + steps_ahead * torch.exp(model.log_process_var))
    l_y = gaussian_nll(_norm(model, data.y_now[ahead]), _norm(model, mu_y), sigma_total, w)
    return cfg.w_t * l_x + cfg.w_o * l_y


def test_the_fine_tune_fast_path_is_the_plain_computation_bit_for_bit(model: UVAESSM, data) -> None:
    """The fine-tune's cheaper loss (rates scaled once, transition weights fetched once, the frozen
    encoder's posterior computed once for all windows) gives the same loss and gradients, bit for bit,
    as model.encode / model.transition step by step: it learns exactly what it learnt before."""
    from models.ssm.losses import uvae_rollout_loss
    from models.ssm.train_config import TrainConfig
    from models.ssm.windows import Series, build_windows

    y, u = data
    windows = build_windows([Series("recent", y, u, None)], model.window)
    dist = torch.linspace(0.0, 30.0, len(windows))
    idx = torch.arange(0, 32) * 5
    with torch.no_grad():
        posterior = model.encode(windows.map_win, windows.inf_win)
    cfg = TrainConfig()
    losses, grads = [], []
    for fast in (True, False):
        model.zero_grad(set_to_none=True)
        gen = torch.Generator().manual_seed(3)
        if fast:
            loss = uvae_rollout_loss(model, windows, idx, cfg, 20, gen, posterior[0], dist, posterior)
        else:
            loss = _reference_rollout_loss(model, windows, idx, cfg, 20, gen, posterior[0], dist)
        loss.backward()
        losses.append(loss.detach())
        grads.append([p.grad.clone() for p in model.transition_net.parameters()])
    assert torch.equal(losses[0], losses[1])
    assert all(torch.equal(a, b) for a, b in zip(*grads, strict=True))


def test_mlp_forward_is_the_module_calls_bit_for_bit() -> None:
    from models.ssm.nets import MLP

    torch.manual_seed(1)
    mlp = MLP(8, 48, 6)
    h = torch.randn(32, 8)
    reference = h
    for i, layer in enumerate(mlp.layers):
        reference = layer(reference)
        if i < len(mlp.layers) - 1:
            reference = torch.tanh(reference)
    assert torch.equal(mlp(h), reference)


def test_the_gain_is_the_rollouts_last_mean_bit_for_bit(model: UVAESSM, data) -> None:
    from models.ssm.fine_tune import GAIN_HORIZON_STEPS, GAIN_STEP_ML_MIN, step_response_gain_mmhg
    from models.ssm.windows import Series, build_windows

    windows = build_windows([Series("recent", *data, None)], model.window)
    m, i = windows.map_win[-1], windows.inf_win[-1]
    with torch.no_grad():
        x0 = model.encode(m[None], i[None])[0].expand(2, -1)
        rates = torch.tensor([[30.0], [30.0 + GAIN_STEP_ML_MIN]]).expand(2, GAIN_HORIZON_STEPS)
        mu, _ = model.rollout(x0, rates, torch.full((2, GAIN_HORIZON_STEPS), 5.0))
    assert step_response_gain_mmhg(model, m, i, 30.0, 5.0) == float(mu[1, -1] - mu[0, -1])
