"""The generator reproduces the published facts (docs/cohort.md, PHYSIOLOGY.md)."""

from __future__ import annotations

import numpy as np
import pytest

from models.physiology.calibration import lr_to_hold, validate
from models.physiology.cohort import DEFAULT_SEED, make_sheep_cohort


@pytest.fixture(scope="module")
def facts():
    return validate(DEFAULT_SEED)


def test_every_fact_is_within_its_published_range(facts) -> None:
    outside = [(f.fact, f.value, f.low, f.high) for f in facts if not f.within]
    assert not outside, outside


def test_facts_cover_the_issue_list(facts) -> None:
    names = " | ".join(f.fact for f in facts)
    for needle in ("30 mmHg", "nadir", "hold MAP 90", "hold MAP 65", "1 h", "3 h", "900 ml"):
        assert needle in names
    assert all(np.isfinite(f.value) and f.low < f.high and f.source for f in facts)


def test_holding_a_higher_target_needs_more_fluid() -> None:
    record = make_sheep_cohort(DEFAULT_SEED, noise=False, artefacts=False).subjects[0]
    assert lr_to_hold(record, 90.0) > 2.0 * lr_to_hold(record, 65.0) > 0.0
