"""Checkpoint round trip, hash and configuration checks, and the shipped weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from models.ssm.bnssm import BNSSM
from models.ssm.checkpoints import CheckpointError, load_bnssm, load_uvae_ssm, save_model
from models.ssm.uvae_ssm import UVAESSM

torch.set_num_threads(1)  # tiny networks: threads only add contention on the shared 2-core machine


def _small_models() -> tuple[UVAESSM, BNSSM]:
    torch.manual_seed(0)
    uvae = UVAESSM(window=5, latent_dim=3, hidden=8)
    uvae.set_normalisation(71.0, 9.0)
    bnssm = BNSSM(window=5, latent_dim=3, hidden=8)
    bnssm.set_normalisation(72.0, 8.0)
    return uvae, bnssm


def test_round_trip_restores_weights_buffers_and_card(tmp_path: Path) -> None:
    uvae, bnssm = _small_models()
    card = save_model(
        uvae, tmp_path, cohort={"generator_version": "test", "seed": 1}, hyperparameters={"lr": 1e-3}
    )
    save_model(bnssm, tmp_path)
    loaded, loaded_card = load_uvae_ssm(tmp_path)
    loaded_b, _ = load_bnssm(tmp_path / "bnssm.pt")
    for a, b in ((uvae, loaded), (bnssm, loaded_b)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys()
        for key in sa:
            assert torch.equal(sa[key], sb[key]), key
    assert loaded_card.sha256 == card.sha256 and loaded_card.version.startswith("uvae-ssm-2.0.0+")
    assert loaded_card.version.endswith(card.sha256[:12])
    assert loaded_card.cohort == {"generator_version": "test", "seed": 1}
    assert (tmp_path / "model_card.md").read_text().count("sha256") == 2
    mean_a, _ = uvae.predict(np.full(5, 60.0), np.zeros(5), np.full(4, 50.0))
    mean_b, _ = loaded.predict(np.full(5, 60.0), np.zeros(5), np.full(4, 50.0))
    np.testing.assert_array_equal(mean_a, mean_b)


def test_a_changed_weight_file_fails_the_hash_check(tmp_path: Path) -> None:
    uvae, _ = _small_models()
    save_model(uvae, tmp_path)
    other = UVAESSM(window=5, latent_dim=3, hidden=8)  # same architecture, different weights
    torch.save(
        {
            "format": "rdss-checkpoint-1",
            "kind": "uvae_ssm",
            "config": other.config,
            "state_dict": other.state_dict(),
        },
        tmp_path / "uvae_ssm.pt",
    )
    with pytest.raises(CheckpointError, match="sha256 mismatch"):
        load_uvae_ssm(tmp_path)


def test_a_card_describing_another_architecture_fails_the_config_check(tmp_path: Path) -> None:
    uvae, _ = _small_models()
    save_model(uvae, tmp_path)
    card_path = tmp_path / "model_card.json"
    card = json.loads(card_path.read_text())
    card["models"]["uvae_ssm"]["config"]["hidden"] = 64
    card_path.write_text(json.dumps(card))
    with pytest.raises(CheckpointError, match=r"configuration mismatch.*hidden"):
        load_uvae_ssm(tmp_path)


def test_missing_files_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no uvae_ssm checkpoint"):
        load_uvae_ssm(tmp_path)
    uvae, _ = _small_models()
    save_model(uvae, tmp_path)
    with pytest.raises(CheckpointError, match="no bnssm checkpoint"):
        load_bnssm(tmp_path)
    (tmp_path / "model_card.json").unlink()
    with pytest.raises(CheckpointError, match="no model card"):
        load_uvae_ssm(tmp_path)


def test_shipped_checkpoints_load_and_are_small() -> None:
    uvae, card = load_uvae_ssm()
    bnssm, bnssm_card = load_bnssm()
    assert bnssm_card.cohort == card.cohort and bnssm_card.split == card.split
    assert card.cohort.get("generator_version") and "seed" in card.cohort
    assert len(card.split.get("train", [])) == 14 and not set(card.split["train"]) & set(
        card.split["held_out"]
    )
    assert float(uvae.y_std) > 0 and float(bnssm.y_std) > 0
    folder = Path(__file__).resolve().parents[1] / "models" / "checkpoints"
    for name in ("uvae_ssm.pt", "bnssm.pt"):
        assert (folder / name).stat().st_size < 5_000_000


def test_cli_reports_a_bad_checkpoint_folder_without_a_traceback(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from models.cli import app

    result = CliRunner().invoke(app, ["evaluate", "--json", "--checkpoints", str(tmp_path)])
    assert result.exit_code == 2
    assert "no uvae_ssm checkpoint" in result.output and "Traceback" not in result.output
    result = CliRunner().invoke(app, ["train", "--seed", "-1", "--out", str(tmp_path)])
    assert result.exit_code == 2 and "--seed" in result.output


def test_shipped_checkpoints_reproduce_the_figures_in_their_model_card() -> None:
    """Issue 10 item 7: a small part of `evaluate --record`, recomputed from the shipped weights."""
    from models.evaluation.predictions import score, uvae_ahead, vpg_ahead
    from models.physiology.cohort import DEFAULT_SEED, make_sheep_cohort, report_names
    from models.physiology.noise_floor import noise_floor_scores
    from models.ssm.checkpoints import DEFAULT_DIR, read_cards

    cards = read_cards(DEFAULT_DIR)
    uvae, _ = load_uvae_ssm()
    bnssm, _ = load_bnssm()
    sheep = make_sheep_cohort(DEFAULT_SEED)
    record = sheep.subject(report_names(sheep)["Subject1"])
    card_uvae = cards["uvae_ssm"].metrics["animal"]["Subject1"]
    ours = score(record, uvae_ahead(uvae, record))
    for key in ("rmse", "mae", "mdape", "coverage_2sigma"):
        assert ours[key] == pytest.approx(card_uvae[key], abs=0.01), key
    floor = noise_floor_scores(record, uvae_ahead(uvae, record).index)
    assert floor["rmse"] == pytest.approx(cards["uvae_ssm"].metrics["noise_floor"]["animal"]["Subject1"]["rmse"], abs=0.01)
    card_vpg = cards["bnssm"].metrics["animal"]["Subject1"]
    vpg = score(record, vpg_ahead(bnssm, record))
    assert vpg["rmse"] == pytest.approx(card_vpg["rmse"], abs=0.01)
    # the per-step sigma calibration shipped in the weights is the one the card describes
    calibration = cards["uvae_ssm"].training["sigma_calibration"]["scale_steps_1_10_20_50_100"]
    shipped = uvae.sigma_scale.numpy()[[0, 9, 19, 49, 99]]
    np.testing.assert_allclose(shipped, calibration, atol=1e-3)
