"""sRBF-MPC, sQ-MPC and Q-MPC: one receding-horizon SLSQP solver over the shared problem.

Per solve (docs/control.md has the reasoning):

0. estimate the unmeasured disturbance from the recent history (``disturbance.py``) and, in tracking
   mode, the steady-state rate that holds the target under it;
1. encode the window -> posterior ``(mu_x, std_x)`` of the latent state now;
2. reference plan = the previous plan shifted by one step (warm start), else the running rate;
3. sigma-point propagation with exact derivatives at the reference -> the uncertainty terms,
   linearised (``problem.Linearisation``);
4. SLSQP on the Gauss-Newton-rescaled variables; each iterate shoots the posterior-mean trajectory
   through the transition network with exact forward-mode derivatives (``network.py``);
5. the full sigma-point propagation at the new plan verifies the chance constraint; if the
   linearisation was off by more than ``LINEARISATION_TOL_MMHG`` the terms are re-linearised there and
   the solve repeats (at most ``max_outer`` times);
6. the first rate is returned, clipped to ``[0, u_max]``; any failure falls back to the best of a few
   safe plans and says so.
"""

from __future__ import annotations

import threading
import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from models.control.config import CONTROLLER_NAMES, ControllerConfig, ControlResult
from models.control.disturbance import (
    CONTROL_DISTURBANCE,
    DisturbanceConfig,
    DisturbanceEstimate,
    DisturbanceTracker,
)
from models.control.network import NumpyUVAESSM
from models.control.problem import (
    CostTerms,
    Evaluation,
    Linearisation,
    evaluate,
    gauss_newton_scaling,
    rbf_basis,
    tracking_cost,
)
from models.control.uncertainty import PredictiveMoments, unscented_moments
from models.ssm.uvae_ssm import UVAESSM

LINEARISATION_TOL_MMHG = 0.1  # re-linearise when the frozen uncertainty terms are off by more than this
SLACK_CURVATURE = 100.0  # per-step slacks only: normalised cost per mmHg^2, beside the linear penalty
EXPECT_ACTIVE_MMHG = 1.0  # a last margin below this starts the next solve with the constraint linearised
ACTIVE_TOL_MMHG = 0.1  # a margin this close to zero counts as binding
SATISFIED_TOL_MMHG = 0.01  # "margin >= 0" up to SLSQP's constraint tolerance (MAP is read to 1 mmHg)
BOUND_TOL_ML_MIN = 1e-3
SLSQP_STATUS = {0: "optimal", 9: "iteration_limit"}
SLSQP_LINE_SEARCH_STALLED = 8  # "Positive directional derivative for linesearch"

_blas_limited = False
_blas_lock = threading.Lock()


def limit_blas_threads() -> None:
    """Run OpenBLAS single-threaded in this process (done once, at the first controller).

    SLSQP's subproblem makes many tiny BLAS calls; with OpenBLAS waking its threads for each on a
    shared 2-core machine one solve took 100-450 ms instead of ~5 ms.  A per-solve context manager
    costs ~5 ms itself, so the limit is process-wide (the models' tensors run in torch, not here).
    """
    global _blas_limited
    with _blas_lock:
        if not _blas_limited:
            threadpool_limits(limits=1, user_api="blas")
            _blas_limited = True


@dataclass
class _Context:
    """What one solve knows besides the plan: the state, the disturbance and the cost's weights."""

    mu_x: np.ndarray
    std_x: np.ndarray
    disturbance: float
    terms: CostTerms


@dataclass
class _Plan:
    """A candidate answer: rates and the verified predictive moments along them."""

    u: np.ndarray
    moments: PredictiveMoments


class MPCController:
    """One controller instance per patient session; ``solve`` may run on a worker thread."""

    def __init__(
        self,
        kind: str,
        model: UVAESSM,
        config: ControllerConfig | None = None,
        disturbance: DisturbanceConfig | None = None,
    ) -> None:
        if kind not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {kind!r}; choose one of {sorted(CONTROLLER_NAMES)}")
        self.kind = kind
        self.name = CONTROLLER_NAMES[kind]
        self.config = config or ControllerConfig()
        self.enforce_chance = kind in ("srbf", "sq")
        h = self.config.horizon
        self.basis = rbf_basis(h, self.config.n_basis, self.config.epsilon) if kind == "srbf" else np.eye(h)
        self._basis_pinv = np.linalg.pinv(self.basis)
        self._lock = threading.Lock()
        self._model = NumpyUVAESSM(model)
        self._tracker = DisturbanceTracker(disturbance or CONTROL_DISTURBANCE)
        self._warm_u: np.ndarray | None = None
        self._expect_active = False  # did the chance constraint (nearly) bind at the last solve?
        self._steady_rate: float | None = None  # the last steady-state rate: the next search's start
        self._steady_age = 0  # solves since the steady-state rate was computed
        self._at_unreachable_floor = False  # the last answer: u_max, and the floor still out of reach
        limit_blas_threads()

    @property
    def disturbance_config(self) -> DisturbanceConfig:
        return self._tracker.config

    @disturbance_config.setter
    def disturbance_config(self, config: DisturbanceConfig) -> None:
        with self._lock:
            self._tracker = DisturbanceTracker(config)

    @property
    def history_length(self) -> int:
        """Readings a solve wants (encoder window + disturbance fit); fewer still solve, with d = 0."""
        return self._model.window + (self.disturbance_config.fit_steps if self.config.uses_disturbance else 0)

    # --- public API ---------------------------------------------------------------------------------
    def update_model(self, model: UVAESSM) -> None:
        """Swap in a fine-tuned model; the warm start is kept (the plan is still a good first guess)."""
        numpy_model = NumpyUVAESSM(model)
        with self._lock:
            self._model = numpy_model

    def reset(self) -> None:
        """Forget the previous plan (next solve starts cold)."""
        with self._lock:
            self._warm_u = None
            self._expect_active = False
            self._tracker.reset()
            self._steady_rate = None
            self._steady_age = 0
            self._at_unreachable_floor = False

    def solve(
        self, map_window: np.ndarray, infusion_window: np.ndarray, previous_rate_ml_min: float
    ) -> ControlResult:
        """The recommended rate for the interval starting now (see CONTRACTS.md for the window layout).

        The windows may be longer than the encoder's (``history_length`` readings: ``y[k-T+1..k]`` and
        ``u[k-T..k-1]``); the encoder reads the newest ``window`` and the disturbance estimate the rest.
        """
        y_hist = np.asarray(map_window, dtype=np.float64).reshape(-1)
        u_hist = np.asarray(infusion_window, dtype=np.float64).reshape(-1)
        with self._lock:
            model = self._model
            if y_hist.shape[0] < model.window or u_hist.shape[0] != y_hist.shape[0]:
                raise ValueError(
                    f"windows must hold at least {model.window} values each and as many rates as readings, "
                    f"got {y_hist.shape[0]} and {u_hist.shape[0]}"
                )
            y_win, u_win = y_hist[-model.window :], u_hist[-model.window :]
            started = time.perf_counter()
            estimate = self._estimate(model, y_hist, u_hist)
            try:
                result = self._solve(model, y_win, u_win, previous_rate_ml_min, started, estimate)
            except Exception as exc:  # never no answer: a safe plan, and the reason
                result = self._fallback(
                    model,
                    y_win,
                    u_win,
                    previous_rate_ml_min,
                    started,
                    f"{type(exc).__name__}: {exc}",
                    estimate,
                )
            self._warm_u = result.planned_ml_min.copy() if result.solver_status != "fallback" else None
            self._expect_active = self.enforce_chance and not (result.min_margin_mmhg > EXPECT_ACTIVE_MMHG)
            if np.isfinite(result.steady_state_rate_ml_min):
                self._steady_rate = result.steady_state_rate_ml_min
            self._at_unreachable_floor = (
                self.enforce_chance
                and result.rate_ml_min >= self.config.u_max_ml_min - BOUND_TOL_ML_MIN
                and result.min_margin_mmhg < 0.0
            )
            return result

    # --- the solve ----------------------------------------------------------------------------------
    def _estimate(self, model: NumpyUVAESSM, y_hist: np.ndarray, u_hist: np.ndarray) -> DisturbanceEstimate:
        """The disturbance estimate (the prior if switched off, too little history or a failure)."""
        if not self.config.uses_disturbance:
            return DisturbanceEstimate(0.0, 0.0, float("nan"), False)
        try:
            return self._tracker.update(model, y_hist, u_hist)
        except Exception:  # an estimate is an improvement, never a reason to give no answer
            return DisturbanceEstimate(self._tracker.value_ml_min, float("nan"), float("nan"), False)

    def _steady_state_rate(
        self, model: NumpyUVAESSM, mu_x: np.ndarray, disturbance: float, prev: float
    ) -> float:
        """The constant rate whose predicted MAP after ``steady_state_steps`` is the target (secant, clipped).

        It moves slowly, so it is recomputed every ``steady_state_every`` solves (one secant step from
        the last value) and reused in between.
        """
        cfg = self.config
        steps = cfg.steady_state_steps
        if self._steady_rate is not None and self._steady_age < cfg.steady_state_every - 1:
            self._steady_age += 1
            return self._steady_rate
        self._steady_age = 0

        def miss(rate: float) -> float:
            plan = np.full(steps, rate)
            roll = model.rollout(mu_x, plan, with_jacobian=False, disturbance_ml_min=disturbance)
            return float(roll.mu_mmhg[0, -1]) - cfg.target_mmhg

        a = float(
            np.clip(self._steady_rate if self._steady_rate is not None else prev, 0.0, cfg.u_max_ml_min)
        )
        b = min(a + 10.0, cfg.u_max_ml_min) if a < cfg.u_max_ml_min - 10.0 else a - 10.0
        fa, fb = miss(a), miss(b)
        for _ in range(2 if self._steady_rate is None else 1):
            if not (np.isfinite(fa) and np.isfinite(fb)) or abs(fb - fa) < 1e-9:
                break
            c = float(np.clip(b - fb * (b - a) / (fb - fa), 0.0, cfg.u_max_ml_min))
            a, fa = b, fb
            b, fb = c, miss(c)
            if abs(fb) < 0.05 or abs(b - a) < 0.05:
                break
        return float(np.clip(b, 0.0, cfg.u_max_ml_min)) if np.isfinite(fb) else prev

    def _solve(
        self,
        model: NumpyUVAESSM,
        y_win: np.ndarray,
        u_win: np.ndarray,
        previous_rate: float,
        started: float,
        estimate: DisturbanceEstimate,
    ) -> ControlResult:
        cfg = self.config
        if not (np.all(np.isfinite(y_win)) and np.all(np.isfinite(u_win))):
            raise ValueError("the MAP or infusion window holds non-finite values")
        prev = float(np.clip(previous_rate, 0.0, cfg.u_max_ml_min)) if np.isfinite(previous_rate) else 0.0
        mu_x, std_x = model.encode(y_win, u_win)
        if not (np.all(np.isfinite(mu_x)) and np.all(np.isfinite(std_x))):
            raise FloatingPointError("the encoder returned a non-finite latent state")
        d = estimate.value_ml_min
        steady = self._steady_state_rate(model, mu_x, d, prev) if cfg.cost_mode == "tracking" else None
        ctx = _Context(mu_x, std_x, d, CostTerms.of(cfg, steady, float(y_win[-1])))
        if self.enforce_chance and (
            self._at_unreachable_floor or (self._warm_u is None and float(y_win[-1]) < cfg.floor_mmhg)
        ):
            top = self._max_rate_if_optimal(model, ctx, prev)
            if top is not None:
                message = "the floor is out of reach: the maximum rate is optimal (KKT at the u_max bound)"
                return self._result(top, prev, "optimal", message, 0, started, estimate, steady)
        w_ref = self._warm_weights(prev)
        lin: Linearisation | None = None
        if self.enforce_chance and self._expect_active:
            lin = _linearise(
                self.basis @ w_ref,
                unscented_moments(
                    model, mu_x, std_x, self.basis @ w_ref, with_jacobian=True, disturbance_ml_min=d
                ),
            )
        iterations, linearisations = 0, 0
        while True:
            w_new, res_status, message, nit = self._slsqp(model, ctx, w_ref, prev, lin)
            iterations += nit
            status = SLSQP_STATUS.get(res_status, "solver_error")
            u_new = np.clip(self.basis @ w_new, 0.0, cfg.u_max_ml_min)
            verified = unscented_moments(model, mu_x, std_x, u_new, with_jacobian=False, disturbance_ml_min=d)
            if not (np.all(np.isfinite(verified.mean_mmhg)) and np.all(np.isfinite(verified.sigma_mmhg))):
                raise FloatingPointError("the model's prediction along the plan is non-finite")
            if not self.enforce_chance or linearisations >= cfg.max_outer:
                break
            if lin is None:
                # Solved without the chance constraint: if it holds at that optimum it is inactive there,
                # and the same point is optimal for the constrained problem.  Otherwise linearise here.
                if float(np.min(_margin(cfg, verified))) >= 0.0:
                    break
            else:
                believed_mean, believed_sigma = _predicted_by_linearisation(verified.centre_mmhg, u_new, lin)
                lin_error = max(
                    float(np.max(np.abs(believed_mean - verified.mean_mmhg))),
                    cfg.z * float(np.max(np.abs(believed_sigma - verified.sigma_mmhg))),
                )
                moved = float(np.max(np.abs(u_new - lin.u_ref)))
                if lin_error <= LINEARISATION_TOL_MMHG or moved <= cfg.outer_tol_ml_min:
                    break
                # floor unreachable and the applied first move already at u_max: a re-linearisation
                # would only reshape the unapplied tail of the plan
                if (
                    u_new[0] >= cfg.u_max_ml_min - BOUND_TOL_ML_MIN
                    and float(np.min(_margin(cfg, verified))) < 0.0
                ):
                    break
            w_ref = w_new
            lin = _linearise(
                self.basis @ w_ref,
                unscented_moments(
                    model, mu_x, std_x, self.basis @ w_ref, with_jacobian=True, disturbance_ml_min=d
                ),
            )
            linearisations += 1
        plan = _Plan(u_new, verified)
        if status == "solver_error":
            # SLSQP stopped abnormally: keep its (projected) iterate only if it beats the safe plans
            safe = self._best_safe_plan(model, ctx, prev)
            if res_status == SLSQP_LINE_SEARCH_STALLED and self._merit(plan, prev, ctx.terms) <= self._merit(
                safe, prev, ctx.terms
            ):
                # no descent direction from the iterate (typically u_max bound and an unreachable floor
                # together): it is the best plan found and no worse than any safe plan
                status = "optimal"
                message = f"{message} (line search stalled at the best plan found)"
            elif self._merit(safe, prev, ctx.terms) < self._merit(plan, prev, ctx.terms):
                # a candidate plan of the same problem (hold, stop, u_max, the shifted plan) beats the
                # stalled iterate: it is the best plan found, not a failure. Typical case: MAP far below
                # an unreachable floor, where the constant u_max plan is the constrained optimum.
                status = "optimal"
                message = f"SLSQP: {message}; a candidate plan (hold / stop / u_max / shifted) is better and is used"
                return self._result(safe, prev, status, message, iterations, started, estimate, steady)
        return self._result(plan, prev, status, message, iterations, started, estimate, steady)

    def _max_rate_if_optimal(self, model: NumpyUVAESSM, ctx: _Context, prev: float) -> _Plan | None:
        """The constant ``u_max`` plan, if the floor is out of its reach and it is a KKT point of the
        solver's problem; else None (solve as usual).

        Where MAP is far below the floor (the sickest patient) the optimum is the corner where every
        planned rate sits on its upper bound: more active bounds than variables, a degenerate vertex at
        which SLSQP's line search stalls (``Positive directional derivative``), after which the solve
        fell back to the same plan among its candidates, at ~4x the CPU of a normal solve. The check is
        exact: if lowering any planned rate would raise the cost plus the slack penalty (the gradient
        in ``u`` is <= 0 everywhere), the corner satisfies the KKT conditions with the bounds'
        multipliers equal to minus that gradient (also in the RBF weights, since ``u = M w``).
        """
        cfg = self.config
        u_top = np.full(cfg.horizon, cfg.u_max_ml_min)
        moments = unscented_moments(
            model, ctx.mu_x, ctx.std_x, u_top, with_jacobian=True, disturbance_ml_min=ctx.disturbance
        )
        margin = _margin(cfg, moments)
        if not np.all(np.isfinite(margin)) or float(np.min(margin)) >= 0.0:
            return None  # the floor is reachable: the constraint, not the bound, decides
        assert (
            moments.dcentre_du is not None and moments.dmean_du is not None and moments.dsigma_du is not None
        )
        identity = np.eye(cfg.horizon)
        gradient = evaluate(
            cfg, identity, u_top, prev, moments.centre_mmhg, moments.dcentre_du, None, ctx.terms
        ).grad_w  # d cost / d u
        dmargin = moments.dmean_du - cfg.z * moments.dsigma_du
        shortfall = -margin
        if cfg.per_step_slack:  # penalty rho v + kappa v^2 / 2 per step's shortfall v (see _slsqp)
            weight = np.where(shortfall > 0.0, cfg.slack_penalty + SLACK_CURVATURE * shortfall, 0.0)
            gradient = gradient - dmargin.T @ weight
        else:  # one shared slack: rho times the worst step's shortfall
            gradient = gradient - cfg.slack_penalty * dmargin[int(np.argmax(shortfall))]
        if not (np.all(np.isfinite(gradient)) and np.all(gradient <= 0.0)):
            return None
        return _Plan(u_top, moments)

    def _slsqp(
        self, model: NumpyUVAESSM, ctx: _Context, w_ref: np.ndarray, prev: float, lin: Linearisation | None
    ) -> tuple[np.ndarray, int, str, int]:
        """One SLSQP solve from ``w_ref``; the chance constraint (soft, one slack) only if ``lin`` is given."""
        cfg = self.config
        basis = self.basis
        n_w = basis.shape[1]
        cache: dict[bytes, Evaluation] = {}
        mu_x, d, terms = ctx.mu_x, ctx.disturbance, ctx.terms

        def evaluate_w(w: np.ndarray) -> Evaluation:
            centre, dcentre = _centre(model, mu_x, basis @ w, d)
            return evaluate(cfg, basis, w, prev, centre, dcentre, lin, terms)

        centre_ref, dcentre_ref = _centre(model, mu_x, basis @ w_ref, d)
        first = evaluate(cfg, basis, w_ref, prev, centre_ref, dcentre_ref, lin, terms)
        # the Gauss-Newton Hessian at the start point defines the variables y: w = w_ref + T y
        scaling = gauss_newton_scaling(cfg, basis, dcentre_ref, terms, centre_ref)
        cache[np.zeros(n_w).tobytes()] = first

        def at(v: np.ndarray) -> Evaluation:
            key = v[:n_w].tobytes()
            ev = cache.get(key)
            if ev is None:
                cache.clear()  # SLSQP only revisits the latest point
                ev = cache[key] = evaluate_w(w_ref + scaling @ v[:n_w])
            return ev

        enforce = lin is not None
        # per-step slacks (the default): a step the plan cannot rescue does not relax the others
        n_s = (cfg.horizon if cfg.per_step_slack else 1) if enforce else 0
        slack_map = np.eye(cfg.horizon) if cfg.per_step_slack else np.ones((cfg.horizon, 1))
        n_v = n_w + n_s
        rho = cfg.slack_penalty
        # per-step slacks are variables t = sqrt(kappa) s with an added 0.5 t^2: the curvature keeps
        # SLSQP's line search working (a purely linear penalty on 20 slacks made it fail); the shared
        # slack is plain s with the exact linear penalty only
        root_kappa = float(np.sqrt(SLACK_CURVATURE)) if cfg.per_step_slack else 1.0
        quadratic = 1.0 if cfg.per_step_slack else 0.0

        def fun(v: np.ndarray) -> float:
            t = v[n_w:]
            return at(v).cost + (rho / root_kappa) * float(np.sum(t)) + 0.5 * quadratic * float(t @ t)

        def jac(v: np.ndarray) -> np.ndarray:
            g = np.zeros(n_v)
            g[:n_w] = scaling.T @ at(v).grad_w
            g[n_w:] = rho / root_kappa + quadratic * v[n_w:]
            return g

        k_u = np.hstack((basis @ scaling, np.zeros((cfg.horizon, n_v - n_w))))  # du/dv, constant
        constraints: list[dict[str, object]] = [
            {"type": "ineq", "fun": lambda v: at(v).u, "jac": lambda v: k_u},
            {"type": "ineq", "fun": lambda v: cfg.u_max_ml_min - at(v).u, "jac": lambda v: -k_u},
        ]
        v0 = np.zeros(n_v)
        if enforce:

            def margin(v: np.ndarray) -> np.ndarray:
                m = at(v).margin
                assert m is not None
                return m + slack_map @ v[n_w:] / root_kappa

            def margin_jac(v: np.ndarray) -> np.ndarray:
                d = at(v).dmargin_dw
                assert d is not None
                return np.hstack((d @ scaling, slack_map / root_kappa))

            constraints.append({"type": "ineq", "fun": margin, "jac": margin_jac})
            assert first.margin is not None
            shortfall = np.maximum(0.0, -first.margin)
            v0[n_w:] = root_kappa * (shortfall if cfg.per_step_slack else float(np.max(shortfall)))
        bounds = [(None, None)] * n_w + [(0.0, None)] * n_s
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = minimize(
                fun,
                v0,
                jac=jac,
                method="SLSQP",
                bounds=bounds,
                constraints=constraints,
                options={"maxiter": cfg.max_iter, "ftol": cfg.ftol},
            )
        v = np.asarray(res.x, dtype=float)
        if not np.all(np.isfinite(v)):
            raise FloatingPointError(f"SLSQP returned a non-finite iterate ({res.message})")
        return w_ref + scaling @ v[:n_w], int(res.status), str(res.message), int(res.nit)

    # --- warm start, fallback, result -----------------------------------------------------------------
    def _warm_weights(self, prev: float) -> np.ndarray:
        h = self.config.horizon
        if self._warm_u is not None and self._warm_u.shape == (h,) and np.all(np.isfinite(self._warm_u)):
            shifted = np.append(self._warm_u[1:], self._warm_u[-1])
        else:
            shifted = np.full(h, prev)
        shifted = np.clip(shifted, 0.0, self.config.u_max_ml_min)
        return self._basis_pinv @ shifted

    def _merit(self, plan: _Plan, prev: float, terms: CostTerms) -> float:
        cost = tracking_cost(self.config, plan.u, plan.moments.centre_mmhg, prev, terms)
        if self.enforce_chance:
            margin = _margin(self.config, plan.moments)
            cost += self.config.slack_penalty * max(0.0, -float(np.min(margin)))
        return cost if np.isfinite(cost) else float("inf")

    def _best_safe_plan(self, model: NumpyUVAESSM, ctx: _Context, prev: float) -> _Plan:
        cfg = self.config
        candidates = [
            np.full(cfg.horizon, prev),
            np.zeros(cfg.horizon),
            np.full(cfg.horizon, cfg.u_max_ml_min),
        ]
        if self._warm_u is not None and np.all(np.isfinite(self._warm_u)):
            candidates.insert(
                0, np.clip(np.append(self._warm_u[1:], self._warm_u[-1]), 0.0, cfg.u_max_ml_min)
            )
        plans = [
            _Plan(
                u,
                unscented_moments(
                    model, ctx.mu_x, ctx.std_x, u, with_jacobian=False, disturbance_ml_min=ctx.disturbance
                ),
            )
            for u in candidates
        ]
        return min(plans, key=lambda plan: self._merit(plan, prev, ctx.terms))

    def _fallback(
        self,
        model: NumpyUVAESSM,
        y_win: np.ndarray,
        u_win: np.ndarray,
        previous_rate: float,
        started: float,
        reason: str,
        estimate: DisturbanceEstimate,
    ) -> ControlResult:
        cfg = self.config
        prev = float(np.clip(previous_rate, 0.0, cfg.u_max_ml_min)) if np.isfinite(previous_rate) else 0.0
        try:
            mu_x, std_x = model.encode(y_win, u_win)
            terms = CostTerms.of(cfg, None)
            plan = self._best_safe_plan(model, _Context(mu_x, std_x, estimate.value_ml_min, terms), prev)
            if not np.isfinite(self._merit(plan, prev, terms)):
                raise FloatingPointError("no safe plan has a finite prediction")
            return self._result(
                plan, prev, "fallback", f"{reason}; used the best safe plan", 0, started, estimate, None
            )
        except Exception as exc:  # the model itself cannot predict: hold the running rate
            nan = np.full(cfg.horizon, np.nan)
            moments = PredictiveMoments(nan, nan.copy(), nan.copy(), None, None, None)
            plan = _Plan(np.full(cfg.horizon, prev), moments)
            message = f"{reason}; no prediction possible ({type(exc).__name__}), holding the running rate"
            return self._result(plan, prev, "fallback", message, 0, started, estimate, None)

    def _result(
        self,
        plan: _Plan,
        prev: float,
        status: str,
        message: str,
        iterations: int,
        started: float,
        estimate: DisturbanceEstimate,
        steady: float | None,
    ) -> ControlResult:
        cfg = self.config
        u = np.clip(np.nan_to_num(plan.u, nan=prev), 0.0, cfg.u_max_ml_min)
        mean, sigma = plan.moments.mean_mmhg, plan.moments.sigma_mmhg
        lower = mean - cfg.z * sigma
        margin = lower - cfg.floor_mmhg
        min_margin = float(np.min(margin)) if np.all(np.isfinite(margin)) else float("nan")
        satisfied = bool(np.isfinite(min_margin) and min_margin >= -SATISFIED_TOL_MMHG)
        if self.enforce_chance and not satisfied and status == "optimal":
            status = "constraint_unmet"
            message = (
                f"{message}; the {cfg.confidence:.0%} floor cannot be met (min margin {min_margin:.2f} mmHg)"
            )
        rate = float(u[0])
        bound: list[str] = []
        if rate >= cfg.u_max_ml_min - BOUND_TOL_ML_MIN:
            bound.append("u_max")
        if rate <= BOUND_TOL_ML_MIN:
            bound.append("u_min")
        if self.enforce_chance and np.isfinite(min_margin) and min_margin <= ACTIVE_TOL_MMHG:
            bound.append("chance_constraint")
        return ControlResult(
            controller=self.name,
            rate_ml_min=rate,
            planned_ml_min=u,
            mean_mmhg=mean,
            sigma_mmhg=sigma,
            lower_mmhg=lower,
            margin_mmhg=margin,
            min_margin_mmhg=min_margin,
            constraint_enforced=self.enforce_chance,
            constraint_satisfied=satisfied,
            solver_status=status,
            solver_message=message,
            iterations=iterations,
            solve_ms=(time.perf_counter() - started) * 1e3,
            bound=bound,
            cost_mode=cfg.cost_mode,
            disturbance_ml_min=float(estimate.value_ml_min),
            disturbance_fitted=bool(estimate.fitted),
            disturbance_change_detected=bool(estimate.change_detected),
            steady_state_rate_ml_min=float(steady) if steady is not None else float("nan"),
        )


def _centre(
    model: NumpyUVAESSM, mu_x: np.ndarray, u: np.ndarray, disturbance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Decoder mean along the posterior-mean trajectory, and its exact Jacobian in ``u``."""
    roll = model.rollout(mu_x, u, with_jacobian=True, disturbance_ml_min=disturbance)
    assert roll.dmu_du is not None
    return roll.mu_mmhg[0], roll.dmu_du[0]


def _linearise(u_ref: np.ndarray, ref: PredictiveMoments) -> Linearisation:
    assert ref.dmean_du is not None and ref.dsigma_du is not None and ref.dcentre_du is not None
    return Linearisation(
        u_ref=u_ref.copy(),
        offset_ref=ref.mean_mmhg - ref.centre_mmhg,
        d_offset=ref.dmean_du - ref.dcentre_du,
        sigma_ref=ref.sigma_mmhg,
        d_sigma=ref.dsigma_du,
    )


def _predicted_by_linearisation(
    centre: np.ndarray, u: np.ndarray, lin: Linearisation
) -> tuple[np.ndarray, np.ndarray]:
    """What the solver believed the mean and sigma along ``u`` were (to check the linearisation)."""
    delta = u - lin.u_ref
    return centre + lin.offset_ref + lin.d_offset @ delta, lin.sigma_ref + lin.d_sigma @ delta


def _margin(config: ControllerConfig, moments: PredictiveMoments) -> np.ndarray:
    return moments.mean_mmhg - config.z * moments.sigma_mmhg - config.floor_mmhg


def make_controller(
    kind: str,
    model: UVAESSM,
    config: ControllerConfig | None = None,
    disturbance: DisturbanceConfig | None = None,
) -> MPCController:
    """``kind`` in ``{"srbf", "sq", "q"}`` (sRBF-MPC, sQ-MPC, Q-MPC)."""
    return MPCController(kind, model, config, disturbance)
