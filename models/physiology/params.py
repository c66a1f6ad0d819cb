"""Per-subject physiological parameters: the documented distributions of each species and their draw."""

from __future__ import annotations

import math

import numpy as np

# Parameter distributions [D] (documented in docs/cohort.md).  Each entry: (kind, centre, spread, low, high)
# "normal": centre = mean, spread = SD; "lognormal": centre = median, spread = SD of log.
# Draws are clipped to [low, high].  Correlations act on the underlying standard normals.

ParamSpec = tuple[str, float, float, float, float]

SHEEP_DISTRIBUTIONS: dict[str, ParamSpec] = {
    "weight_kg": ("normal", 40.0, 2.5, 35.0, 45.0),
    "blood_volume_ml_kg": ("normal", 62.0, 3.5, 55.0, 70.0),
    "plasma_fraction": ("normal", 0.70, 0.03, 0.62, 0.78),
    "alpha_u": ("lognormal", 3.5, 0.2, 2.0, 6.0),
    "k_u_per_min": ("lognormal", 0.06, 0.25, 0.03, 0.12),
    "alpha_h": ("lognormal", 0.75, 0.12, 0.5, 1.2),
    "k_h_per_min": ("lognormal", 0.025, 0.15, 0.015, 0.035),
    "clearance_ml_min": ("lognormal", 35.0, 0.2, 20.0, 50.0),
    "urine_b50": ("normal", 0.97, 0.01, 0.94, 1.0),
    "map_distribution_coupling": ("normal", 0.75, 0.05, 0.6, 0.9),
    "map_baseline_mmhg": ("normal", 100.0, 4.0, 94.0, 108.0),
    "loss_half": ("normal", 0.235, 0.015, 0.20, 0.27),
    "loss_width": ("normal", 0.10, 0.008, 0.08, 0.12),
    "map_depth_mmhg": ("normal", 80.0, 4.0, 70.0, 90.0),
    "overload_gain_mmhg": ("normal", 30.0, 5.0, 15.0, 45.0),
    "lag_min": ("lognormal", 1.2, 0.35, 0.5, 3.0),
    "ar_sd_mmhg": ("normal", 1.0, 0.25, 0.5, 1.5),
    "ar_tau_min": ("lognormal", 2.5, 0.35, 1.0, 5.0),
    "white_sd_mmhg": ("normal", 0.55, 0.12, 0.3, 0.8),
}

HUMAN_DISTRIBUTIONS: dict[str, ParamSpec] = {
    "weight_kg": ("normal", 72.0, 9.0, 55.0, 95.0),
    "blood_volume_ml_kg": ("normal", 70.0, 4.0, 62.0, 78.0),
    "plasma_fraction": ("normal", 0.58, 0.03, 0.52, 0.65),
    "alpha_u": ("lognormal", 2.2, 0.2, 1.4, 3.5),
    "k_u_per_min": ("lognormal", 0.06, 0.25, 0.03, 0.12),
    "alpha_h": ("lognormal", 0.75, 0.12, 0.5, 1.2),
    "k_h_per_min": ("lognormal", 0.025, 0.15, 0.015, 0.035),
    "clearance_ml_min": ("lognormal", 130.0, 0.2, 80.0, 200.0),
    "urine_b50": ("normal", 0.925, 0.008, 0.905, 0.945),
    "map_distribution_coupling": ("normal", 0.75, 0.05, 0.6, 0.9),
    "map_baseline_mmhg": ("normal", 90.0, 5.0, 80.0, 102.0),
    "loss_half": ("normal", 0.30, 0.015, 0.26, 0.34),
    "loss_width": ("normal", 0.10, 0.008, 0.08, 0.12),
    "map_depth_mmhg": ("normal", 60.0, 4.0, 50.0, 70.0),
    "overload_gain_mmhg": ("normal", 25.0, 5.0, 10.0, 40.0),
    "lag_min": ("lognormal", 1.2, 0.35, 0.5, 3.0),
    "ar_sd_mmhg": ("normal", 0.8, 0.2, 0.5, 1.2),
    "ar_tau_min": ("lognormal", 2.5, 0.35, 1.0, 5.0),
    "white_sd_mmhg": ("normal", 0.35, 0.08, 0.2, 0.5),
}

# Urine suppression remembers hypovolemia (hormonal response, slow to resolve): the suppression follows
# b_memory, which drops with b at once and recovers towards b with this time constant.  Fixed per species [D]: humans after withdrawal
# keep a low elimination (Drobin & Hahn: 133 / 100 / 34 ml/min); 0 means no memory (sheep).
URINE_MEMORY_MIN = {"sheep": 0.0, "human": 150.0}
URINE_WIDTH = {"sheep": 0.015, "human": 0.03}  # width of the suppression logistic in relative volume

# Mild correlations between underlying standard normals (same for both species).
PARAM_CORRELATIONS: tuple[tuple[str, str, float], ...] = (
    ("alpha_u", "k_u_per_min", 0.3),  # leakier capillaries: more and faster distribution
    ("alpha_h", "k_h_per_min", 0.3),  # stronger refill: larger and faster
    ("blood_volume_ml_kg", "loss_half", 0.3),  # larger blood volume tolerates a larger loss fraction
    ("map_baseline_mmhg", "map_depth_mmhg", 0.3),  # higher baseline: deeper decompensation
)


def _distributions(species: str) -> dict[str, ParamSpec]:
    if species == "sheep":
        return SHEEP_DISTRIBUTIONS
    if species == "human":
        return HUMAN_DISTRIBUTIONS
    raise ValueError(f"unknown species {species!r}; expected 'sheep' or 'human'")


def _correlation_matrix(names: list[str]) -> np.ndarray:
    index = {name: i for i, name in enumerate(names)}
    corr = np.eye(len(names))
    for a, b, rho in PARAM_CORRELATIONS:
        corr[index[a], index[b]] = corr[index[b], index[a]] = rho
    return corr


def draw_subject_params(rng: np.random.Generator, species: str) -> dict[str, float]:
    """Draw one subject's parameters from the documented distributions of ``species``.

    Returns plain floats, including the derived ``blood_volume_ml`` (weight times ml/kg).
    """
    specs = _distributions(species)
    names = list(specs)
    z = rng.multivariate_normal(np.zeros(len(names)), _correlation_matrix(names))
    params: dict[str, float] = {}
    for zi, name in zip(z, names, strict=True):
        kind, centre, spread, low, high = specs[name]
        value = centre + spread * zi if kind == "normal" else centre * math.exp(spread * zi)
        params[name] = float(min(max(value, low), high))
    params["blood_volume_ml"] = params["weight_kg"] * params["blood_volume_ml_kg"]
    params["urine_memory_min"] = URINE_MEMORY_MIN[species]
    params["urine_width"] = URINE_WIDTH[species]
    return params
