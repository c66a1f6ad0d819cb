"""The straightforward sRBF-MPC the speed-up is measured against: SLSQP, finite differences, torch.

Same problem as ``MPCController("srbf")`` in ``paper`` cost mode (cost, RBF basis, bounds, soft
chance constraint, process noise and calibrated sigma, warm start), but written the direct way, as in the paper's regime: every function evaluation is a torch
forward pass of all sigma points through the horizon (the uncertainty is propagated *inside* every
evaluation, not linearised), and SLSQP approximates every gradient and constraint Jacobian by forward
differences.  The model is evaluated in float64 so that SLSQP's default difference step (~1.5e-8) is
meaningful.  Evaluations are cached by point, so the objective and the constraints share the
difference quotients instead of repeating the roll-outs.  It is a benchmark reference, not a
controller for patients.
"""

from __future__ import annotations

import copy
import time
import warnings
from collections import OrderedDict

import numpy as np
import torch
from scipy.optimize import minimize

from models.control.config import ControllerConfig, ControlResult
from models.control.problem import CostTerms, rbf_basis, tracking_cost
from models.control.uncertainty import SIGMA_POINT_KAPPA
from models.ssm.uvae_ssm import UVAESSM

CACHE_SIZE = 64
PAPER_TERMS = CostTerms.of(ControllerConfig(cost_mode="paper"), None)


class FiniteDifferenceSRBF:
    """sRBF-MPC with torch forward passes and finite-difference derivatives (one per process/session)."""

    name = "sRBF-MPC (finite-difference baseline)"

    def __init__(self, model: UVAESSM, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig(cost_mode="paper")
        if self.config.cost_mode != "paper" or self.config.uses_disturbance:
            raise ValueError("the finite-difference baseline solves the paper's problem (cost_mode='paper')")
        self.model = copy.deepcopy(model).double().eval()
        h = self.config.horizon
        self._process_var = torch.as_tensor(model.process_var_mmhg2(h), dtype=torch.float64)
        self._scale = model.get_buffer("sigma_scale").detach().double()[:h]
        self.basis = rbf_basis(self.config.horizon, self.config.n_basis, self.config.epsilon)
        self._basis_pinv = np.linalg.pinv(self.basis)
        self._warm_u: np.ndarray | None = None

    def reset(self) -> None:
        self._warm_u = None

    @torch.no_grad()
    def _moments(
        self, x_points: torch.Tensor, weights: torch.Tensor, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centre trajectory (the cost's mu_y), predictive mean and std along ``u``."""
        future = torch.as_tensor(u, dtype=torch.float64).expand(x_points.shape[0], -1)
        mu, sigma = self.model.rollout(x_points, future)
        mean = weights @ mu
        var = weights @ (mu - mean) ** 2 + weights @ sigma**2 + self._process_var
        return mu[0].numpy(), mean.numpy(), (self._scale * torch.sqrt(var)).numpy()

    def solve(
        self, map_window: np.ndarray, infusion_window: np.ndarray, previous_rate_ml_min: float
    ) -> ControlResult:
        cfg = self.config
        started = time.perf_counter()
        # the paper's problem has no disturbance estimate: only the encoder's window is used
        map_window = np.asarray(map_window, dtype=np.float64)[-self.model.window :]
        infusion_window = np.asarray(infusion_window, dtype=np.float64)[-self.model.window :]
        prev = float(np.clip(previous_rate_ml_min, 0.0, cfg.u_max_ml_min))
        with torch.no_grad():
            mu_x, std_x = self.model.encode(
                torch.as_tensor(map_window, dtype=torch.float64)[None],
                torch.as_tensor(infusion_window, dtype=torch.float64)[None],
            )
        n = mu_x.shape[1]
        spread = float(np.sqrt(n + SIGMA_POINT_KAPPA)) * std_x[0]
        offsets = torch.cat((torch.zeros(1, n, dtype=torch.float64), torch.diag(spread), -torch.diag(spread)))
        x_points = mu_x + offsets
        weights = torch.full((2 * n + 1,), 1.0 / (2.0 * (n + SIGMA_POINT_KAPPA)), dtype=torch.float64)
        weights[0] = SIGMA_POINT_KAPPA / (n + SIGMA_POINT_KAPPA)

        shifted = (
            np.full(cfg.horizon, prev)
            if self._warm_u is None
            else np.append(self._warm_u[1:], self._warm_u[-1])
        )
        w0 = self._basis_pinv @ np.clip(shifted, 0.0, cfg.u_max_ml_min) / cfg.u_max_ml_min
        cache: OrderedDict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = OrderedDict()
        n_w = self.basis.shape[1]

        def at(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            key = v[:n_w].tobytes()
            if key not in cache:
                u = self.basis @ (v[:n_w] * cfg.u_max_ml_min)
                cache[key] = (u, *self._moments(x_points, weights, u))
                if len(cache) > CACHE_SIZE:
                    cache.popitem(last=False)
            return cache[key]

        def fun(v: np.ndarray) -> float:
            u, centre, _, _ = at(v)
            return tracking_cost(cfg, u, centre, prev, PAPER_TERMS) + cfg.slack_penalty * float(v[n_w])

        def margin(v: np.ndarray) -> np.ndarray:
            _, _, mean, sigma = at(v)
            return mean - cfg.z * sigma - cfg.floor_mmhg + v[n_w]

        constraints = [
            {"type": "ineq", "fun": lambda v: at(v)[0]},
            {"type": "ineq", "fun": lambda v: cfg.u_max_ml_min - at(v)[0]},
            {"type": "ineq", "fun": margin},
        ]
        v0 = np.append(w0, 0.0)
        v0[n_w] = max(0.0, -float(np.min(margin(v0))))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = minimize(
                fun,
                v0,
                method="SLSQP",
                bounds=[(None, None)] * n_w + [(0.0, None)],
                constraints=constraints,
                options={"maxiter": cfg.max_iter, "ftol": cfg.ftol},
            )
        u = np.clip(self.basis @ (np.asarray(res.x[:n_w]) * cfg.u_max_ml_min), 0.0, cfg.u_max_ml_min)
        _, mean, sigma = self._moments(x_points, weights, u)
        self._warm_u = u.copy()
        lower = mean - cfg.z * sigma
        margin_mmhg = lower - cfg.floor_mmhg
        min_margin = float(np.min(margin_mmhg))
        return ControlResult(
            controller=self.name,
            rate_ml_min=float(u[0]),
            planned_ml_min=u,
            mean_mmhg=mean,
            sigma_mmhg=sigma,
            lower_mmhg=lower,
            margin_mmhg=margin_mmhg,
            min_margin_mmhg=min_margin,
            constraint_enforced=True,
            constraint_satisfied=min_margin >= -1e-3,
            solver_status={0: "optimal", 9: "iteration_limit"}.get(int(res.status), "solver_error"),
            solver_message=str(res.message),
            iterations=int(res.nit),
            solve_ms=(time.perf_counter() - started) * 1e3,
            bound=[],
        )
