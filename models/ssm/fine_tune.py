"""Online personalisation: fine-tune the UVAE-SSM's transition network on recent data, behind a gate.

The paper fine-tunes the transition every 30 min on the latest 30 min (12 epochs, Adam, lr 2e-4). Its
only acceptance test, "the held-back prediction error did not get worse", passed updates that ruined
the controller: in closed loop the infusion and the MAP move together with an unmeasured bleed, and a
model fitted to such a window learns that fluid barely raises MAP (closed-loop identification bias);
the predicted 10-min response to +20 ml/min fell from 10.9 to 1.2 mmHg over four accepted updates.
So the gate here is control-relevant (docs/models.md):

1. enough valid held-back readings to judge the update at all;
2. enough input excitation in the window (a flat infusion identifies no gain);
3. no disturbance change inside the window: the range of the controller's disturbance estimates (when
   given) after a 5-min moving average. The per-reading estimate carries the measurement noise (its
   raw range over a steady 30-min window was 22-63 ml/min in closed loop, so the raw test refused every
   update); a bleed that starts or stops inside the window moves the smoothed estimate as much as the
   raw one;
4. the training loss is anchored to the reference (shipped) weights by an L2 term;
5. the model's step-response gain (10-min MAP response to +20 ml/min) stays within a factor of the
   reference model's gain at the same state;
6. the held-back 20-step RMSE does not get worse.

Every result records the gains before and after and each check's verdict. Pure: ``model`` and
``reference`` are never mutated and no global RNG is touched (safe beside inference threads).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from models.ssm.losses import uvae_rollout_loss
from models.ssm.nets import mlp_apply
from models.ssm.train_config import StopFn, TrainConfig
from models.ssm.uvae_ssm import U_SCALE, UVAESSM
from models.ssm.windows import Series, WindowSet, build_windows

FINE_TUNE_HORIZON = 20  # steps: the controller's 2-min prediction horizon
GAIN_STEP_ML_MIN = 20.0
GAIN_HORIZON_STEPS = 100  # 10 min
MIN_REFERENCE_GAIN_MMHG = 0.05  # below this the reference "has no gain": the check is absolute instead


@dataclass(frozen=True)
class FineTuneGate:
    """The thresholds of the control-relevant gate (module docstring)."""

    min_valid_holdback: int = 30  # valid held-back readings needed to judge an update (or half the slice)
    min_infusion_range_ml_min: float = 10.0  # max - min of the infusion over the window
    max_disturbance_range_ml_min: float = 20.0  # spread of the smoothed disturbance estimate over the window
    disturbance_smoothing_readings: int = 50  # moving-average length (5 min at 6 s) before the spread
    max_gain_ratio: float = 2.0  # tuned / reference step-response gain within [1/r, r]
    anchor_weight: float = 1.0  # L2 pull towards the reference weights, per parameter (mean), in loss units


@dataclass
class FineTuneResult:
    accepted: bool  # every check passed; ``model`` is then the fine-tuned copy
    model: UVAESSM  # the fine-tuned copy if accepted, else an unchanged copy of the input
    rmse_before_mmhg: float
    rmse_after_mmhg: float
    n_windows: int
    epochs_run: int
    reason: str
    cancelled: bool
    gain_before_mmhg: float = math.nan  # the current model's 10-min response to +20 ml/min
    gain_after_mmhg: float = math.nan  # ... the fine-tuned copy's
    gain_reference_mmhg: float = math.nan  # ... the reference (shipped) model's
    checks: dict[str, Any] = field(default_factory=dict)  # each check: value, threshold, passed


def step_response_gain_mmhg(
    model: UVAESSM,
    map_window: torch.Tensor,
    infusion_window: torch.Tensor,
    rate_ml_min: float,
    disturbance_ml_min: float = 0.0,
) -> float:
    """Predicted MAP 10 min after raising the infusion by 20 ml/min, minus holding it (mean latent)."""
    with torch.no_grad():
        x0, _ = model.encode(map_window[None], infusion_window[None])
        x = x0.expand(2, -1)
        rates = torch.tensor([[rate_ml_min], [rate_ml_min + GAIN_STEP_ML_MIN]]).expand(2, GAIN_HORIZON_STEPS)
        dist = torch.full((2, GAIN_HORIZON_STEPS), float(disturbance_ml_min))
        # model.rollout(x0, rates, dist)[0][:, -1], without decoding the 99 states before the last and
        # with the rates scaled once (the same operations on the same values: the same result)
        u_in, d_in = rates.to(x.dtype) / U_SCALE, dist.to(x.dtype) / U_SCALE
        net = model.transition_net.weights()
        for j in range(GAIN_HORIZON_STEPS):
            x = x + mlp_apply(net, torch.cat((x, u_in[:, j : j + 1], d_in[:, j : j + 1]), dim=-1))
        mu, _ = model.decode(x)
    return float(mu[1] - mu[0])


def _holdback_rmse(
    model: UVAESSM, data: WindowSet, starts: np.ndarray, horizon: int, disturbance: torch.Tensor
) -> float:
    """RMSE (mmHg) of the mean-latent ``horizon``-step predictions from ``starts`` over valid targets."""
    with torch.no_grad():
        idx = torch.as_tensor(starts)
        x, _ = model.encode(data.map_win[idx], data.inf_win[idx])
        sq, n = 0.0, 0.0
        for j in range(1, horizon + 1):
            x = model.transition(x, data.u_now[idx + j - 1], disturbance[idx + j - 1])
            mu_y, _ = model.decode(x)
            w = data.valid[idx + j].float()
            sq += float((((mu_y - data.y_now[idx + j]) ** 2) * w).sum())
            n += float(w.sum())
    return math.sqrt(sq / n) if n > 0 else math.nan


def _same_weights(a: UVAESSM, b: UVAESSM) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _refused(original: UVAESSM, reason: str, **kwargs: Any) -> FineTuneResult:
    values: dict[str, Any] = {
        "rmse_before_mmhg": math.nan,
        "rmse_after_mmhg": math.nan,
        "n_windows": 0,
        "epochs_run": 0,
        "cancelled": False,
    }
    values.update(kwargs)
    return FineTuneResult(accepted=False, model=original, reason=reason, **values)


def moving_average(values: np.ndarray, length: int) -> np.ndarray:
    """Means of every ``length`` consecutive values (all of them if fewer); ``length`` < 2: unchanged."""
    n = min(max(int(length), 1), values.size)
    if n < 2:
        return values
    sums = np.cumsum(np.concatenate(([0.0], values)))
    return (sums[n:] - sums[:-n]) / n


def fine_tune_transition(
    model: UVAESSM,
    map_mmhg: np.ndarray,
    infusion_ml_min: np.ndarray,
    *,
    epochs: int = 12,
    lr: float = 2e-4,
    holdback_fraction: float = 0.2,
    seed: int = 0,
    should_stop: StopFn | None = None,
    artefact_mask: np.ndarray | None = None,
    batch_size: int = 32,
    reference: UVAESSM | None = None,
    disturbance_ml_min: np.ndarray | None = None,
    gate: FineTuneGate | None = None,
) -> FineTuneResult:
    """Fine-tune a copy of ``model``'s transition network on recent data; keep it only if every check passes.

    ``map_mmhg[i]`` and ``infusion_ml_min[i]`` follow the cohort convention (the rate runs over the
    interval after reading i), typically the latest 30 minutes (300 samples). ``disturbance_ml_min[i]``
    is the controller's disturbance estimate at reading i (None: taken as 0 and the disturbance check is
    skipped). The last ``holdback_fraction`` of the readings are never trained on. ``reference`` is the
    shipped model the gain and the weight anchor refer to (default: ``model``).
    """
    gate = gate or FineTuneGate()
    if epochs < 0:
        raise ValueError(f"epochs must be non-negative, got {epochs}")
    if not 0.0 < holdback_fraction < 1.0:
        raise ValueError(f"holdback_fraction must be in (0, 1), got {holdback_fraction}")
    y = np.asarray(map_mmhg, dtype=np.float64)
    u = np.asarray(infusion_ml_min, dtype=np.float64)
    if y.shape != u.shape or y.ndim != 1:
        raise ValueError("map_mmhg and infusion_ml_min must be 1-D arrays of equal length")
    d = np.zeros_like(u) if disturbance_ml_min is None else np.asarray(disturbance_ml_min, dtype=np.float64)
    if d.shape != u.shape or not np.all(np.isfinite(d)):
        raise ValueError("disturbance_ml_min must be finite and as long as map_mmhg")
    original = copy.deepcopy(model).eval()
    anchor = copy.deepcopy(reference if reference is not None else model).eval()
    window = original.window
    n_hold = round(holdback_fraction * y.size)
    horizon = min(FINE_TUNE_HORIZON, max(1, n_hold // 2))
    data_points = y.size - window  # windows k = N .. n-1
    if n_hold < 2 or data_points - n_hold < horizon + 1:
        return _refused(original, f"too little data: {y.size} samples", n_windows=max(data_points, 0))
    mask = np.zeros(y.size, dtype=bool) if artefact_mask is None else np.asarray(artefact_mask, dtype=bool)
    first_hold = y.size - n_hold  # sample index of the first held-back reading
    valid_hold = int(np.sum(~mask[first_hold:] & np.isfinite(y[first_hold:])))
    needed = min(gate.min_valid_holdback, math.ceil(0.5 * n_hold))  # short test windows: half the slice
    checks: dict[str, Any] = {
        "valid_holdback": {"value": valid_hold, "min": needed},
    }
    if valid_hold < needed:
        checks["valid_holdback"]["passed"] = False
        return _refused(
            original,
            f"rejected: too few valid held-back readings ({valid_hold} < {needed})",
            n_windows=data_points,
            checks=checks,
        )
    checks["valid_holdback"]["passed"] = True
    infusion_range = float(np.max(u[:first_hold]) - np.min(u[:first_hold]))
    checks["excitation"] = {
        "infusion_range_ml_min": round(infusion_range, 3),
        "min": gate.min_infusion_range_ml_min,
        "passed": infusion_range >= gate.min_infusion_range_ml_min,
    }
    if disturbance_ml_min is not None:
        smoothed = moving_average(d, gate.disturbance_smoothing_readings)
        spread = float(np.max(smoothed) - np.min(smoothed))
        checks["disturbance"] = {
            "range_ml_min": round(spread, 3),
            "raw_range_ml_min": round(float(np.max(d) - np.min(d)), 3),
            "smoothing_readings": min(gate.disturbance_smoothing_readings, d.size),
            "max": gate.max_disturbance_range_ml_min,
            "passed": spread <= gate.max_disturbance_range_ml_min,
        }
    else:
        checks["disturbance"] = {"passed": True, "note": "no disturbance estimates given: not checked"}

    data = build_windows([Series("recent", y, u, artefact_mask)], window)
    dist = torch.tensor(d, dtype=torch.float32)[window:]  # per window i: the estimate at reading k = i + N
    k = np.arange(len(data)) + window
    train_starts = np.flatnonzero(k + horizon < first_hold)
    hold_starts = np.flatnonzero((k >= first_hold - 1) & (data.left.numpy() >= horizon))
    if hold_starts.size == 0:
        hold_starts = np.flatnonzero((k + horizon >= first_hold) & (data.left.numpy() >= horizon))
    rmse_before = _holdback_rmse(original, data, hold_starts, horizon, dist)
    # gains at the newest state, under the newest rate and disturbance estimate
    last_map, last_inf = data.map_win[-1], data.inf_win[-1]
    rate_now, d_now = float(u[-1]), float(d[-1])
    gain_reference = step_response_gain_mmhg(anchor, last_map, last_inf, rate_now, d_now)
    # a session not fine-tuned yet runs the reference weights: the same computation, done once
    same_as_reference = _same_weights(original, anchor)
    gain_before = (
        gain_reference
        if same_as_reference
        else step_response_gain_mmhg(original, last_map, last_inf, rate_now, d_now)
    )
    common = {"n_windows": len(data), "gain_before_mmhg": gain_before, "gain_reference_mmhg": gain_reference}
    unmet = [name for name in ("excitation", "disturbance") if not checks[name]["passed"]]
    if unmet:
        detail = "; ".join(f"{name} {checks[name]}" for name in unmet)
        return _refused(
            original, f"rejected: {' and '.join(unmet)} check failed ({detail})", rmse_before_mmhg=rmse_before,
            checks=checks, **common,
        )  # fmt: skip

    tuned = copy.deepcopy(model).eval()
    with torch.no_grad():  # the encoder is frozen: its targets are fixed
        posterior = tuned.encode(data.map_win, data.inf_win)
        targets = posterior[0]
    cfg = TrainConfig()
    params = list(tuned.transition_net.parameters())
    anchors = [p.detach().clone() for p in anchor.transition_net.parameters()]
    n_params = sum(p.numel() for p in params)
    for p in (*tuned.encoder.parameters(), *tuned.decoder.parameters(), tuned.log_process_var):
        p.requires_grad_(False)
    optimiser = torch.optim.Adam(params, lr=lr, foreach=True)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    epochs_run, cancelled = 0, False
    tuned.train()
    for _ in range(epochs):
        if should_stop is not None and should_stop():
            cancelled = True
            break
        order = rng.permutation(train_starts)
        for start in range(0, order.size, batch_size):
            if should_stop is not None and should_stop():
                cancelled = True
                break
            idx = torch.as_tensor(order[start : start + batch_size])
            loss = uvae_rollout_loss(tuned, data, idx, cfg, horizon, gen, targets, dist, posterior)
            pull = sum(((p - a) ** 2).sum() for p, a in zip(params, anchors, strict=True))
            loss = loss + gate.anchor_weight * pull / n_params
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.grad_clip, foreach=True)
            optimiser.step()
        if cancelled:
            break
        epochs_run += 1
    tuned.eval()
    for p in tuned.parameters():
        p.requires_grad_(True)
    if cancelled:
        return _refused(
            original, "cancelled", rmse_before_mmhg=rmse_before, epochs_run=epochs_run, cancelled=True,
            checks=checks, **common,
        )  # fmt: skip
    rmse_after = _holdback_rmse(tuned, data, hold_starts, horizon, dist)
    gain_after = step_response_gain_mmhg(tuned, last_map, last_inf, rate_now, d_now)
    ratio = gain_after / gain_reference if gain_reference > MIN_REFERENCE_GAIN_MMHG else math.nan
    if math.isfinite(ratio):
        gain_ok = bool(1.0 / gate.max_gain_ratio <= ratio <= gate.max_gain_ratio)
    else:  # a reference with (almost) no response: the update may not invent one either
        gain_ok = bool(
            math.isfinite(gain_after) and abs(gain_after - gain_reference) <= MIN_REFERENCE_GAIN_MMHG * 10
        )
    checks["gain"] = {"ratio_to_reference": round(ratio, 4) if math.isfinite(ratio) else None,
                      "max_ratio": gate.max_gain_ratio, "passed": gain_ok}  # fmt: skip
    rmse_ok = bool(math.isfinite(rmse_after) and math.isfinite(rmse_before) and rmse_after <= rmse_before)
    checks["holdback_rmse"] = {"before_mmhg": round(rmse_before, 4), "after_mmhg": round(rmse_after, 4),
                               "passed": rmse_ok}  # fmt: skip
    result: dict[str, Any] = {"rmse_before_mmhg": rmse_before, "rmse_after_mmhg": rmse_after, "epochs_run": epochs_run,
              "checks": checks, "gain_after_mmhg": gain_after, **common}  # fmt: skip
    if not gain_ok:
        return _refused(
            original,
            f"rejected: step-response gain {gain_after:.2f} mmHg is outside x{gate.max_gain_ratio:g} of the "
            f"reference {gain_reference:.2f} mmHg",
            **result,
        )
    if not rmse_ok:
        return _refused(
            original,
            f"rejected: held-back RMSE {rmse_after:.3f} mmHg is worse than {rmse_before:.3f} mmHg",
            **result,
        )
    reason = (
        f"accepted: held-back RMSE {rmse_before:.3f} -> {rmse_after:.3f} mmHg, gain {gain_before:.2f} -> "
        f"{gain_after:.2f} mmHg (reference {gain_reference:.2f})"
    )
    return FineTuneResult(accepted=True, model=tuned, reason=reason, cancelled=False, **result)
