"""A tiny synthetic hemodynamic system for fast, seeded modeling tests (not a cohort)."""

from __future__ import annotations

import numpy as np

from models.ssm.windows import Series


def toy_series(n_subjects: int = 3, n_samples: int = 240, seed: int = 0) -> list[Series]:
    """Volume-like first-order dynamics driven by a piecewise-constant infusion; MAP = 55 + 35 tanh(v)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_subjects):
        gain = 0.02 * (1.0 + 0.2 * rng.standard_normal())
        leak = 0.03 * (1.0 + 0.2 * rng.standard_normal())
        u = np.repeat(rng.choice([0.0, 30.0, 60.0, 100.0], size=n_samples // 30 + 1), 30)[:n_samples]
        v = np.empty(n_samples)
        v[0] = rng.uniform(-0.5, 0.5)
        for k in range(n_samples - 1):
            v[k + 1] = v[k] + gain * u[k] / 10.0 - leak * v[k]
        y = 55.0 + 35.0 * np.tanh(v) + rng.normal(0.0, 0.5, n_samples)
        out.append(Series(f"toy-{i}", y, u, None))
    return out
