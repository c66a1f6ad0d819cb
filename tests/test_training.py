"""The three-stage curriculum: KL schedule, window convention, each stage lowering its own loss."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from models.ssm.bnssm import BNSSM
from models.ssm.curriculum import bnssm_stage_specs, train_uvae_ssm, uvae_stage_specs
from models.ssm.losses import kl_beta
from models.ssm.stage_loop import run_stage
from models.ssm.train_config import TrainConfig
from models.ssm.uvae_ssm import UVAESSM
from models.ssm.windows import build_windows, hold_last_valid, normalisation_of, series_from_records
from tests.modeling_toy import toy_series

torch.set_num_threads(1)  # tiny networks: threads only add contention on the shared 2-core machine

TINY = TrainConfig(
    seed=3,
    window=5,
    latent_dim=3,
    hidden=12,
    batch_size=64,
    rollout_batch_size=32,
    lr=3e-3,
    rollout_lr=2e-3,
    vae_epochs=8,
    kl_anneal_epochs=4,
    transition_epochs=4,
    rollout_epochs=3,
    rollout_steps=6,
    rollout_starts_per_epoch=96,
    windows_per_epoch=None,
    bnn_mc_samples=2,
    n_validation_subjects=0,
    patience=50,
)


def test_kl_annealing_goes_linearly_from_zero_to_one_over_the_anneal_epochs() -> None:
    assert kl_beta(0, 120) == 0.0
    assert kl_beta(60, 120) == pytest.approx(0.5)
    assert kl_beta(119, 120) < 1.0
    assert kl_beta(120, 120) == 1.0 and kl_beta(400, 120) == 1.0
    assert kl_beta(3, 0) == 1.0


def test_windows_follow_the_contract_convention() -> None:
    series = toy_series(1, 40)
    data = build_windows(series, 5)
    y, u = series[0].map_mmhg, series[0].infusion_ml_min
    k = 12
    i = k - 5  # windows start at k = N
    np.testing.assert_allclose(data.map_win[i].numpy(), y[k - 4 : k + 1], rtol=1e-6)
    np.testing.assert_allclose(data.inf_win[i].numpy(), u[k - 5 : k], rtol=1e-6)
    assert float(data.y_now[i]) == pytest.approx(y[k], rel=1e-6) and float(data.u_now[i]) == pytest.approx(
        u[k]
    )
    assert int(data.left[i]) == 40 - 1 - k
    assert data.starts(30).max() == len(data) - 1 - 30


def test_artefacts_are_held_in_inputs_and_excluded_as_targets() -> None:
    y = np.array([70.0, 71.0, 250.0, 3.0, 72.0, 73.0])
    mask = np.array([False, False, True, True, False, False])
    np.testing.assert_array_equal(hold_last_valid(y, mask), [70, 71, 71, 71, 72, 73])
    np.testing.assert_array_equal(
        hold_last_valid(y, np.array([True, False, False, False, False, False])), [71, 71, 250, 3, 72, 73]
    )
    series = toy_series(1, 30)[0]
    series.artefact_mask = np.zeros(30, dtype=bool)
    series.artefact_mask[10] = True
    series.map_mmhg = series.map_mmhg.copy()
    series.map_mmhg[10] = 300.0
    data = build_windows([series], 5)
    assert not bool(data.valid[10 - 5]) and float(data.map_win.max()) < 200.0
    mean, _ = normalisation_of([series])
    assert mean < 100.0


@pytest.mark.parametrize("model_kind", ["uvae_ssm", "bnssm"])
def test_each_stage_lowers_its_own_loss_on_a_small_synthetic_set(model_kind: str) -> None:
    series = toy_series(3, 160, seed=1)
    torch.manual_seed(0)
    model = (
        UVAESSM(window=5, latent_dim=3, hidden=12)
        if model_kind == "uvae_ssm"
        else BNSSM(window=5, latent_dim=3, hidden=12)
    )
    model.set_normalisation(*normalisation_of(series))
    data = build_windows(series, 5)
    specs = uvae_stage_specs(model, TINY) if model_kind == "uvae_ssm" else bnssm_stage_specs(model, TINY)
    for spec in specs:
        report = run_stage(model, spec, data, None, TINY)
        assert report.train_loss_after < report.train_loss_before, report


def test_training_is_seeded_and_takes_normalisation_from_training_subjects_only() -> None:
    series = toy_series(3, 160, seed=2)
    cfg = replace(TINY, vae_epochs=3, kl_anneal_epochs=2, transition_epochs=2, rollout_epochs=1)
    a, report = train_uvae_ssm(series, cfg)
    b, _ = train_uvae_ssm(series, cfg)
    for key, value in a.state_dict().items():
        assert torch.equal(value, b.state_dict()[key]), key
    assert float(a.y_mean) == pytest.approx(np.concatenate([s.map_mmhg for s in series]).mean(), rel=1e-5)
    assert [s.stage for s in report.stages] == ["1-vae", "2-transition", "3-rollout"]


def test_progress_and_cancellation_callbacks() -> None:
    series = toy_series(3, 120, seed=4)
    events = []
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] > 2

    _, report = train_uvae_ssm(series, TINY, progress=events.append, should_stop=stop)
    assert report.cancelled and report.stages[0].epochs_run == 2 and len(report.stages) == 1
    assert [e.epoch for e in events] == [1, 2] and events[0].stage == "1-vae"


def test_optional_rest_baseline_precedes_each_record() -> None:
    from models.physiology.cohort import make_sheep_cohort

    record = make_sheep_cohort().in_split("train")[0]
    plain, rested = series_from_records([record])[0], series_from_records([record], rest_baseline_min=10.0)[0]
    assert plain.map_mmhg.size == record.map_mmhg.size
    assert rested.map_mmhg.size == record.map_mmhg.size + 100
    np.testing.assert_array_equal(rested.map_mmhg[100:], record.map_mmhg)
    assert not rested.infusion_ml_min[:100].any() and not rested.artefact_mask[:100].any()
    assert abs(np.median(rested.map_mmhg[:100]) - record.params["map_baseline_mmhg"]) < 5.0


def test_the_rollout_likelihoods_train_the_noise_terms_and_see_the_bleeding() -> None:
    """The process noise (UVAE-SSM) and the observation std (BNSSM) get gradients from the multi-step
    likelihood, and the recorded bleeding enters both transitions as the disturbance input."""
    from models.ssm.losses import bnssm_kl_weight, bnssm_rollout_loss, uvae_rollout_loss
    from models.ssm.windows import Series

    base = toy_series(1, 200, seed=2)[0]
    bleeding = np.zeros(200)
    bleeding[50:120] = 60.0
    bled = build_windows([Series("b", base.map_mmhg, base.infusion_ml_min, None, bleeding)], TINY.window)
    calm = build_windows([Series("c", base.map_mmhg, base.infusion_ml_min, None, None)], TINY.window)
    idx = torch.arange(40, 100)
    torch.manual_seed(0)
    uvae = UVAESSM(window=TINY.window, latent_dim=3, hidden=12)
    loss = uvae_rollout_loss(uvae, bled, idx, TINY, 10, None)
    loss.backward()
    assert uvae.log_process_var.grad is not None and float(uvae.log_process_var.grad) != 0.0
    assert float(loss) != pytest.approx(float(uvae_rollout_loss(uvae, calm, idx, TINY, 10, None)))
    bnssm = BNSSM(window=TINY.window, latent_dim=3, hidden=12)
    weight = bnssm_kl_weight(TINY, len(bled), 10)
    assert weight == pytest.approx(TINY.w_o / (len(bled) * 10))
    loss = bnssm_rollout_loss(bnssm, bled, idx, TINY, 10, None, weight)
    loss.backward()
    assert bnssm.log_obs_std.grad is not None and float(bnssm.log_obs_std.grad) != 0.0
    assert float(loss) != pytest.approx(float(bnssm_rollout_loss(bnssm, calm, idx, TINY, 10, None, weight)))
