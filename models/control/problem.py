"""The finite-horizon problem the three controllers share (paper eq. 16) and its exact derivatives.

Decision variables ``w`` map linearly to the rates: ``u = M w`` with ``M`` the Gaussian RBF basis
(sRBF-MPC, ``Nh x Nb``) or the identity (sQ-MPC, Q-MPC).  The state trajectory is not a decision
variable: it is obtained by exact shooting through the transition network (docs/control.md says why).

Cost, normalised by ``Q * Nh`` so that SLSQP's tolerances mean the same thing at any target:

    J = [Q sum a_j (mean_j - target)^2 + Q_T a_Nh (mean_Nh - target)^2 + R sum (u_j - u_ref)^2
         + S sum (u_j - u_{j-1})^2] / (Q Nh) + rho * s

with ``a_j = above_target_weight`` where the predicted mean is above the target and 1 below (1 in
``paper`` mode): piecewise quadratic with a continuous gradient, so SLSQP's smoothness holds.

``paper`` mode is the paper's eq. 16 (``u_ref = 0``, ``Q_T = 0``): R pulls the rate towards zero, so
MAP settles below target. ``tracking`` mode sets ``u_ref`` to the steady-state rate that holds the
target under the current disturbance estimate (a steady-state target calculation) and adds a terminal
weight, which makes the optimum offset-free (docs/control.md).

with ``u_{-1}`` the rate running now and ``s >= 0`` one slack (mmHg) shared by the chance constraints

    mean_j - z sigma_j - floor + s >= 0,   j = 1..Nh,

so that an unreachable floor still yields the best-effort plan instead of an infeasible solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.control.config import ControllerConfig


def rbf_basis(horizon: int, n_basis: int, epsilon: float) -> np.ndarray:
    """``Phi[k, i] = exp(-epsilon^2 (k - c_i)^2)``, centres evenly spaced over ``k = 0..Nh-1``."""
    steps = np.arange(horizon, dtype=float)[:, None]
    centres = np.linspace(0.0, horizon - 1.0, n_basis)[None, :]
    return np.exp(-(epsilon**2) * (steps - centres) ** 2)


def difference_matrix(horizon: int) -> np.ndarray:
    """``D u - e_0 u_prev`` gives ``(u_0 - u_prev, u_1 - u_0, ...)``."""
    return np.eye(horizon) - np.eye(horizon, k=-1)


@dataclass
class Linearisation:
    """The uncertainty terms frozen to first order around the reference plan ``u_ref``.

    ``mean(u) = centre(u) + offset_ref + d_offset (u - u_ref)`` and
    ``sigma(u) = sigma_ref + d_sigma (u - u_ref)``: exact in value and slope at ``u_ref``, while
    ``centre(u)`` (the posterior-mean trajectory) is evaluated exactly at every iterate.
    """

    u_ref: np.ndarray
    offset_ref: np.ndarray
    d_offset: np.ndarray
    sigma_ref: np.ndarray
    d_sigma: np.ndarray


def reference_path(config: ControllerConfig, current_mmhg: float) -> np.ndarray | None:
    """The per-step target ``r_j = T - (T - y0) exp(-(j+1) dt / tau)``, ``y0 = max(current, floor)``.

    ``None`` (the constant target) when ``reference_tau_min`` is 0 or the reading is not finite.  The
    path asks the plan to close the gap at the pace of a first-order response instead of within the
    horizon: fluid still in transit when MAP reaches the target cannot be taken back, so a step target
    invites overshoot wherever the model's response is faster than the patient's.
    """
    tau = config.reference_tau_min
    if tau <= 0.0 or not np.isfinite(current_mmhg):
        return None
    start = max(float(current_mmhg), config.floor_mmhg)
    decay = np.exp(-config.dt_min * np.arange(1, config.horizon + 1) / tau)
    return config.target_mmhg - (config.target_mmhg - start) * decay


@dataclass(frozen=True)
class CostTerms:
    """The cost's mode-dependent weights for one solve."""

    r: float
    u_ref_ml_min: float
    s: float
    q_terminal: float
    target_path: np.ndarray | None = None  # per-step target (reference trajectory); None: the constant target
    above: float = 1.0  # weight multiple on errors above the target (1: symmetric)

    @classmethod
    def of(
        cls,
        config: ControllerConfig,
        steady_state_rate_ml_min: float | None,
        current_mmhg: float = float("nan"),
    ) -> CostTerms:
        if config.cost_mode == "paper" or steady_state_rate_ml_min is None:
            return cls(config.r, 0.0, config.s, 0.0)
        return cls(
            config.tracking_r,
            float(steady_state_rate_ml_min),
            config.tracking_s,
            config.terminal_q,
            reference_path(config, current_mmhg),
            config.above_target_weight,
        )

    def error(self, config: ControllerConfig, centre: np.ndarray) -> np.ndarray:
        """The predicted MAP's distance from the target (or from the reference path)."""
        return centre - (config.target_mmhg if self.target_path is None else self.target_path)

    def error_weights(self, error: np.ndarray) -> np.ndarray | None:
        """``a_j`` per step, or None when the cost is symmetric (the plain sums, bit for bit as before)."""
        if self.above == 1.0:
            return None
        return np.where(error > 0.0, self.above, 1.0)


@dataclass
class Evaluation:
    """Everything SLSQP asks for at one iterate (computed once, shared by cost and constraints)."""

    u: np.ndarray
    centre: np.ndarray  # decoder mean along the posterior-mean trajectory (the cost's mu_y)
    cost: float
    grad_w: np.ndarray  # d cost / d w (without the slack term)
    margin: np.ndarray | None  # mean - z sigma - floor, when a linearisation is given
    dmargin_dw: np.ndarray | None  # (Nh, n_w)


def tracking_cost(
    config: ControllerConfig, u: np.ndarray, centre: np.ndarray, previous_rate: float, terms: CostTerms
) -> float:
    """The normalised cost without the slack (used by the solver and by the fallback's ranking)."""
    du = np.diff(u, prepend=previous_rate)
    error = terms.error(config, centre)
    a = terms.error_weights(error)
    weighted = error if a is None else a * error
    raw = (
        config.q * np.sum(weighted * error)
        + terms.q_terminal * (error[-1] ** 2 if a is None else a[-1] * error[-1] ** 2)
        + terms.r * np.sum((u - terms.u_ref_ml_min) ** 2)
        + terms.s * np.sum(du**2)
    )
    return float(raw / (config.q * config.horizon))


def evaluate(
    config: ControllerConfig,
    basis: np.ndarray,
    w: np.ndarray,
    previous_rate: float,
    centre: np.ndarray,
    dcentre_du: np.ndarray,
    lin: Linearisation | None,
    terms: CostTerms,
) -> Evaluation:
    """Cost (and margins if ``lin``) with exact derivatives in ``w``, given the centre trajectory at ``u = M w``.

    The cost tracks the decoder mean along the state trajectory, as the paper's eq. 16; the chance
    constraint uses the predictive mean and std of the full propagation (``lin``).
    """
    u = basis @ w
    norm = 1.0 / (config.q * config.horizon)
    du = np.diff(u, prepend=previous_rate)
    error = terms.error(config, centre)
    a = terms.error_weights(error)
    weighted = error if a is None else a * error  # d/de of a e^2 / 2, continuous at e = 0
    offset = u - terms.u_ref_ml_min
    cost = norm * (
        config.q * weighted @ error
        + terms.q_terminal * (error[-1] ** 2 if a is None else a[-1] * error[-1] ** 2)
        + terms.r * offset @ offset
        + terms.s * du @ du
    )
    # d/du of sum (D u - e0 u_prev)^2 is 2 D^T du
    d_smooth = du.copy()
    d_smooth[:-1] -= du[1:]
    grad_u = norm * (
        2.0 * config.q * (dcentre_du.T @ weighted)
        + 2.0 * terms.q_terminal * weighted[-1] * dcentre_du[-1]
        + 2.0 * terms.r * offset
        + 2.0 * terms.s * d_smooth
    )
    if lin is None:
        return Evaluation(u, centre, float(cost), basis.T @ grad_u, None, None)
    delta = u - lin.u_ref
    z = config.z
    margin = centre + lin.offset_ref + lin.d_offset @ delta - z * (lin.sigma_ref + lin.d_sigma @ delta)
    dmargin_du = dcentre_du + lin.d_offset - z * lin.d_sigma
    return Evaluation(
        u, centre, float(cost), basis.T @ grad_u, margin - config.floor_mmhg, dmargin_du @ basis
    )


def gauss_newton_scaling(
    config: ControllerConfig,
    basis: np.ndarray,
    dcentre_du: np.ndarray,
    terms: CostTerms,
    centre: np.ndarray | None = None,
) -> np.ndarray:
    """``T`` with ``w = w_ref + T y`` making the cost's Gauss-Newton Hessian the identity in ``y``.

    SLSQP starts its quasi-Newton model from the identity; handing it variables in which the
    Hessian *is* about the identity saves most of the iterations spent learning the curvature.
    """
    norm = 2.0 / (config.q * config.horizon)
    g = dcentre_du @ basis
    dm = difference_matrix(config.horizon) @ basis
    a = None if centre is None else terms.error_weights(terms.error(config, centre))
    ga = g if a is None else a[:, None] * g  # the asymmetric weights at the start point
    g_end = g[-1:]
    hessian = norm * (
        config.q * ga.T @ g
        + terms.q_terminal * ga[-1:].T @ g_end
        + terms.r * basis.T @ basis
        + terms.s * dm.T @ dm
    )
    ridge = 1e-9 * max(float(np.trace(hessian)) / hessian.shape[0], 1e-12)
    try:
        chol = np.linalg.cholesky(hessian + ridge * np.eye(hessian.shape[0]))
        scaling = np.linalg.inv(chol.T)
    except np.linalg.LinAlgError:
        scaling = np.diag(1.0 / np.sqrt(np.maximum(np.diag(hessian), ridge)))
    if not np.all(np.isfinite(scaling)):
        scaling = np.eye(hessian.shape[0])
    return scaling
