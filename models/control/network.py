"""The UVAE-SSM as plain arrays: encoder, horizon roll-outs and their exact derivatives, without torch.

The controller evaluates tiny networks thousands of times per second; torch's per-call overhead
dominates at these sizes, so the weights are exported once (``models.ssm.nets.export_layers``) and the
roll-out runs in a numba kernel that carries exact derivatives through the ``tanh`` layers:

* per step, the transition Jacobian ``[dx_next/dx, dx_next/du]`` by forward mode (``L + 1`` directions;
  the disturbance input ``d`` is held at its estimate over the horizon, so it needs no tangent);
* the decoder gradients ``d o0/dx``, ``d o1/dx`` by reverse mode (two outputs);
* the trajectory sensitivity ``S_k = dx_k / du_{0..Nh-1}`` by ``S_{k+1} = A_k S_k + B_k e_k^T``.

Everything the model defines (``U_SCALE``, ``SIGMA_FLOOR``, the log-std clamp, the MAP normalisation)
is read from the model object, never copied.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from models.ssm.nets import MLP, export_layers, mlp_forward_numpy
from models.ssm.uvae_ssm import MAX_SIGMA_STEPS, UVAESSM


@dataclass(frozen=True)
class PackedMLP:
    """A uniform-width ``tanh`` MLP as contiguous arrays the numba kernel can take."""

    w_in: np.ndarray  # (n_in, H): transposed, so the kernel's inner loops are contiguous
    b_in: np.ndarray  # (H,)
    w_hidden: np.ndarray  # (n_hidden_layers - 1, H, H), each transposed
    b_hidden: np.ndarray  # (n_hidden_layers - 1, H)
    w_out: np.ndarray  # (H, n_out), transposed
    b_out: np.ndarray  # (n_out,)

    @classmethod
    def from_mlp(cls, mlp: MLP) -> PackedMLP:
        layers = export_layers(mlp)
        if len(layers) < 2:
            raise ValueError("the controller needs MLPs with at least one hidden layer")
        (w_in, b_in), *hidden, (w_out, b_out) = layers
        width = w_in.shape[0]
        if any(w.shape != (width, width) for w, _ in hidden):
            raise ValueError("the controller needs MLPs whose hidden layers all have the same width")
        w_hidden = np.stack([w.T for w, _ in hidden]) if hidden else np.zeros((0, width, width))
        b_hidden = np.stack([b for _, b in hidden]) if hidden else np.zeros((0, width))
        return cls(
            np.ascontiguousarray(w_in.T),
            np.ascontiguousarray(b_in),
            np.ascontiguousarray(w_hidden),
            np.ascontiguousarray(b_hidden),
            np.ascontiguousarray(w_out.T),
            np.ascontiguousarray(b_out),
        )

    @property
    def width(self) -> int:
        return int(self.w_in.shape[1])


@numba.njit(cache=True, inline="always")
def _softplus(v: float) -> float:
    return max(v, 0.0) + np.log1p(np.exp(-abs(v)))


@numba.njit(cache=True, inline="always")
def _sigmoid(v: float) -> float:
    if v >= 0.0:
        return 1.0 / (1.0 + np.exp(-v))
    e = np.exp(v)
    return e / (1.0 + e)


# fdlibm's expm1 as glibc builds it for x86-64 with FMA (the libm call the kernel made before), for x <= 0:
# the thresholds on |x| (high words 0x3fd62e42 / 0x3ff0a2b2 / 0x4043687a / 0x3c900000), the Cody-Waite
# split of ln 2 and the polynomial in Estrin form.  In plain arithmetic, so that a layer's tanh loop
# vectorises.  Here it is bit-identical to np.expm1 (compared on 650 000 arguments, the thresholds
# included), which keeps the solver's answers unchanged to the bit; tests/test_control_gradients.py holds
# it to an ulp of any libm.
EXPM1_HALF_LN2 = 0.3465735912322998
EXPM1_1P5_LN2 = 1.0397205352783203
EXPM1_56_LN2 = 38.81622314453125
EXPM1_TINY = 5.551115123125783e-17  # 2^-54
LN2_HI = 6.93147180369123816490e-01
LN2_LO = 1.90821492927058770002e-10
INV_LN2 = 1.44269504088896338700e00
EXPM1_POW2 = np.array([2.0**-i for i in range(64)])  # 2^k for k = 0, -1, ..., -63, exact
EXPM1_Q = (
    -3.33333333333331316428e-02,
    1.58730158725481460165e-03,
    -7.93650757867487942473e-05,
    4.00821782732936239552e-06,
    -2.01099218183624371326e-07,
)


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy", inline="always")
def _expm1_nonpositive(x: float) -> float:
    """``expm1(x)`` for ``x <= 0``, every branch computed and the result selected (no jumps to vectorise)."""
    q1, q2, q3, q4, q5 = EXPM1_Q
    y = -x
    k = 0.0 if y < EXPM1_HALF_LN2 else (-1.0 if y < EXPM1_1P5_LN2 else np.trunc(INV_LN2 * x - 0.5))
    hi = x - k * LN2_HI  # k = 0 and k = -1 reduce exactly as fdlibm's special cases do
    lo = k * LN2_LO
    r = hi - lo
    c = (hi - r) - lo
    hfx = 0.5 * r
    hxs = r * hfx
    r1 = (1.0 + hxs * q1) + (hxs * hxs) * (q2 + hxs * q3) + ((hxs * hxs) * (hxs * hxs)) * (q4 + hxs * q5)
    t = 3.0 - r1 * hfx
    e = hxs * ((r1 - t) / (6.0 - r * t))
    small = r - (r * e - hxs)  # k = 0
    e = (r * (e - c) - c) - hxs
    near = 0.5 * (r - e) - 0.5  # k = -1
    # k <= -2: (1 - (e - r)) 2^k - 1; 2^k from a table (a gather vectorises), the index kept in it for NaN
    m = -k if -k < 63.0 else 63.0
    scale = EXPM1_POW2[int(m)]
    far = (1.0 - (e - r)) * scale - 1.0
    out = small if k == 0.0 else (near if k == -1.0 else far)
    out = x if y < EXPM1_TINY else out
    return -1.0 if y >= EXPM1_56_LN2 else out


@numba.njit(cache=True, fastmath={"contract"}, error_model="numpy")
def _tanh_inplace(z: np.ndarray) -> None:
    """``z = tanh(z)`` as ``-expm1(-2|v|) / (2 + expm1(-2|v|))`` with the sign restored: exact to rounding
    and, vectorised, several times faster than a libm call per value (libm's tanh, then expm1, dominated
    the kernel's time).  Own function: the kernel's fast-math must not reorder the expm1 arithmetic."""
    for r in range(z.shape[0]):
        for i in range(z.shape[1]):
            v = z[r, i]
            e = _expm1_nonpositive(-2.0 * abs(v))
            t = -e / (2.0 + e)
            z[r, i] = t if v >= 0.0 else -t


@numba.njit(cache=True, fastmath={"contract"})
def _gemv_rows(h: np.ndarray, w_t: np.ndarray, out: np.ndarray) -> None:
    """``out = h @ w_t`` row by row, summed in the order of OpenBLAS's dgemv_n kernel, which single-row
    products went through before: four inputs per fused group, the outputs past a multiple of four
    (all of them for two) by a running fused dot product.  The same bits without the BLAS call, whose
    overhead was most of a small layer's cost; ``_gemv_shape_ok`` says which shapes this covers."""
    n_in, n_out = w_t.shape
    main = n_out - n_out % 4 if n_out != 2 else 0
    for row in range(h.shape[0]):
        for i in range(main):
            out[row, i] = 0.0
        c = 0
        while c + 4 <= n_in:
            for i in range(main):
                t = h[row, c] * w_t[c, i]
                t = h[row, c + 1] * w_t[c + 1, i] + t
                t = h[row, c + 2] * w_t[c + 2, i] + t
                t = h[row, c + 3] * w_t[c + 3, i] + t
                out[row, i] += t
            c += 4
        if c + 2 <= n_in:
            for i in range(main):
                t = h[row, c] * w_t[c, i]
                t = h[row, c + 1] * w_t[c + 1, i] + t
                out[row, i] += t
        if n_out == 2:  # OpenBLAS's two-output case: pairs of products per step, per output
            t0 = 0.0
            t1 = 0.0
            c = 0
            while c + 4 <= n_in:
                t0 += h[row, c] * w_t[c, 0] + h[row, c + 1] * w_t[c + 1, 0]
                t1 += h[row, c] * w_t[c, 1] + h[row, c + 1] * w_t[c + 1, 1]
                t0 += h[row, c + 2] * w_t[c + 2, 0] + h[row, c + 3] * w_t[c + 3, 0]
                t1 += h[row, c + 2] * w_t[c + 2, 1] + h[row, c + 3] * w_t[c + 3, 1]
                c += 4
            while c < n_in:
                t0 += h[row, c] * w_t[c, 0]
                t1 += h[row, c] * w_t[c, 1]
                c += 1
            out[row, 0] = t0
            out[row, 1] = t1
        else:
            for i in range(main, n_out):
                acc = 0.0
                for j in range(n_in):
                    acc += w_t[j, i] * h[row, j]
                out[row, i] = acc


@numba.njit(cache=True, inline="always")
def _gemv_shape_ok(w_t: np.ndarray) -> bool:
    """Shapes ``_gemv_rows`` reproduces (checked bit for bit against the BLAS): an even input count, and
    two outputs or at least four, not 3 past a multiple of four.  The networks' layers all qualify;
    anything else goes to BLAS."""
    n_in, n_out = w_t.shape
    return n_in % 2 == 0 and (n_out == 2 or (n_out >= 4 and n_out % 4 != 3))


@numba.njit(cache=True, fastmath=True, inline="always")
def _dense(h: np.ndarray, w_t: np.ndarray, b: np.ndarray, squash: bool, out: np.ndarray) -> None:
    """``out = tanh(h @ w_t + b)`` (or without ``tanh``) for a batch of rows; ``w_t`` is the transposed weight.

    ``out`` is preallocated: allocating each layer's result cost as much as its arithmetic.
    """
    if h.shape[0] == 1 and _gemv_shape_ok(w_t):
        _gemv_rows(h, w_t, out)
    else:
        np.dot(h, w_t, out)
    n_rows, n_out = out.shape
    for r in range(n_rows):
        for i in range(n_out):
            out[r, i] += b[i]
    if squash:
        _tanh_inplace(out)


@numba.njit(cache=True, fastmath=True, nogil=True)  # nogil: sessions on worker threads solve in parallel
def _rollout_kernel(
    x0: np.ndarray,  # (P, L)
    u: np.ndarray,  # (Nh,) ml/min
    d: np.ndarray,  # (Nh,) ml/min: the disturbance input (estimated, not a decision variable)
    tw_in: np.ndarray,  # transition weights, transposed: (in, out)
    tb_in: np.ndarray,
    tw_hid: np.ndarray,
    tb_hid: np.ndarray,
    tw_out: np.ndarray,
    tb_out: np.ndarray,
    dw_in: np.ndarray,  # decoder weights, transposed
    db_in: np.ndarray,
    dw_hid: np.ndarray,
    db_hid: np.ndarray,
    dw_out: np.ndarray,
    db_out: np.ndarray,
    y_mean: float,
    y_std: float,
    u_scale: float,
    sigma_floor: float,
    with_jacobian: bool,
    mu: np.ndarray,  # out (P, Nh)
    sigma: np.ndarray,  # out (P, Nh)
    dmu: np.ndarray,  # out (P, Nh, Nh): d mu[p, k] / d u[j]
    dsigma: np.ndarray,  # out (P, Nh, Nh)
) -> None:
    # All P start states advance together, so each layer is one small matrix product (BLAS); every
    # buffer is allocated once, before the time loop.
    n_points, n_latent = x0.shape
    horizon = u.shape[0]
    width = tw_in.shape[1]
    n_mid = tw_hid.shape[0]
    n_mid_d = dw_hid.shape[0]
    n_in = n_latent + 1  # tangent directions: the latent state and u (d is not differentiated)
    x = x0.copy()
    inp = np.empty((n_points, n_latent + 2))
    sens = np.zeros((n_points, horizon, n_latent))  # sens[p, j, i] = d x_i / d u_j
    sens_new = np.empty(n_latent)
    acts = np.empty((max(n_mid, n_mid_d) + 1, n_points, width))
    dx = np.empty((n_points, n_latent))
    out = np.empty((n_points, 2))
    tan = np.empty((n_points * n_in, width))  # row p * n_in + c: tangent of input c for point p
    tan_next = np.empty((n_points * n_in, width))
    jout = np.empty((n_points * n_in, n_latent))  # row p * n_in + c, column i: d dx_i / d input_c
    grad = np.empty((n_points * 2, width))  # row p * 2 + r: d out_r / d activation
    grad_next = np.empty((n_points * 2, width))
    gx = np.empty((n_points * 2, n_latent))
    dw_hid_T = np.empty_like(dw_hid)
    for m in range(n_mid_d):
        dw_hid_T[m] = dw_hid[m].T.copy()
    dw_in_T = dw_in.T.copy()
    if with_jacobian:
        dmu[:, :, :] = 0.0
        dsigma[:, :, :] = 0.0
    for k in range(horizon):
        # ---- transition forward, keeping the activations for the derivatives
        for p in range(n_points):
            for i in range(n_latent):
                inp[p, i] = x[p, i]
            inp[p, n_latent] = u[k] / u_scale
            inp[p, n_latent + 1] = d[k] / u_scale
        _dense(inp, tw_in, tb_in, True, acts[0])
        for m in range(n_mid):
            _dense(acts[m], tw_hid[m], tb_hid[m], True, acts[m + 1])
        _dense(acts[n_mid], tw_out, tb_out, False, dx)
        if with_jacobian:
            # ---- forward mode through the transition MLP: one tangent per input (L + 1) and point
            for p in range(n_points):
                for c in range(n_in):
                    for i in range(width):
                        tan[p * n_in + c, i] = (1.0 - acts[0, p, i] ** 2) * tw_in[c, i]
            for m in range(n_mid):
                np.dot(tan, tw_hid[m], tan_next)
                tan, tan_next = tan_next, tan
                for p in range(n_points):
                    for c in range(n_in):
                        for i in range(width):
                            tan[p * n_in + c, i] *= 1.0 - acts[m + 1, p, i] ** 2
            np.dot(tan, tw_out, jout)
            # ---- S_{k+1} = (I + J_x) S_k, plus the direct effect of u_k
            for p in range(n_points):
                base = p * n_in
                for j in range(k):
                    for i in range(n_latent):
                        sens_new[i] = sens[p, j, i]
                    for c in range(n_latent):
                        sc = sens[p, j, c]
                        for i in range(n_latent):
                            sens_new[i] += jout[base + c, i] * sc
                    for i in range(n_latent):
                        sens[p, j, i] = sens_new[i]
                for i in range(n_latent):
                    sens[p, k, i] = jout[base + n_latent, i] / u_scale
        x += dx
        # ---- decoder forward
        _dense(x, dw_in, db_in, True, acts[0])
        for m in range(n_mid_d):
            _dense(acts[m], dw_hid[m], db_hid[m], True, acts[m + 1])
        _dense(acts[n_mid_d], dw_out, db_out, False, out)
        for p in range(n_points):
            mu[p, k] = y_mean + y_std * out[p, 0]
            sigma[p, k] = y_std * (_softplus(out[p, 1]) + sigma_floor)
        if with_jacobian:
            # ---- reverse mode: gradients of both decoder outputs w.r.t. the latent state
            for p in range(n_points):
                for r in range(2):
                    for i in range(width):
                        grad[p * 2 + r, i] = dw_out[i, r] * (1.0 - acts[n_mid_d, p, i] ** 2)
            for m in range(n_mid_d - 1, -1, -1):
                np.dot(grad, dw_hid_T[m], grad_next)
                grad, grad_next = grad_next, grad
                for p in range(n_points):
                    for r in range(2):
                        for i in range(width):
                            grad[p * 2 + r, i] *= 1.0 - acts[m, p, i] ** 2
            np.dot(grad, dw_in_T, gx)
            for p in range(n_points):
                scale_sigma = y_std * _sigmoid(out[p, 1])
                for j in range(k + 1):
                    a0 = 0.0
                    a1 = 0.0
                    for c in range(n_latent):
                        a0 += gx[p * 2, c] * sens[p, j, c]
                        a1 += gx[p * 2 + 1, c] * sens[p, j, c]
                    dmu[p, k, j] = y_std * a0
                    dsigma[p, k, j] = scale_sigma * a1


@dataclass
class Rollout:
    """Decoder outputs along the horizon for ``P`` start states (and optionally their u-derivatives)."""

    mu_mmhg: np.ndarray  # (P, Nh)
    sigma_mmhg: np.ndarray  # (P, Nh)
    dmu_du: np.ndarray | None  # (P, Nh, Nh): d mu[p, k] / d u[j], zero for j > k (causality)
    dsigma_du: np.ndarray | None


class NumpyUVAESSM:
    """Read-only array copy of a ``UVAESSM`` for the controller (safe to share between threads)."""

    def __init__(self, model: UVAESSM) -> None:
        config = model.config
        self.window = int(model.window)
        self.latent_dim = int(model.latent_dim)
        self.u_scale = float(config["u_scale"])
        self.sigma_floor = float(config["sigma_floor"])
        self.log_std_min, self.log_std_max = (float(v) for v in config["log_std_bounds"])
        self.y_mean = float(model.get_buffer("y_mean"))
        self.y_std = float(model.get_buffer("y_std"))
        self.encoder_layers = export_layers(model.encoder)
        self.transition = PackedMLP.from_mlp(model.transition_net)
        self.decoder = PackedMLP.from_mlp(model.decoder)
        if self.decoder.width != self.transition.width:
            raise ValueError("the transition and decoder networks must have the same hidden width")
        if self.transition.w_in.shape[0] != self.latent_dim + 2:
            raise ValueError("the transition network must take (x, u, d): a uvae-ssm-2 model")
        # process noise: j-step predictions carry j * q (mmHg^2); calibration: per-step sigma scales
        self.process_var_mmhg2 = model.process_var_mmhg2(MAX_SIGMA_STEPS)
        self.sigma_scale = model.get_buffer("sigma_scale").detach().double().numpy().copy()

    def encode(
        self, map_window_mmhg: np.ndarray, infusion_window_ml_min: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and std of the latent state at the newest reading (same maths as ``UVAESSM.encode``)."""
        features = np.concatenate(
            ((map_window_mmhg - self.y_mean) / self.y_std, infusion_window_ml_min / self.u_scale)
        )
        out = mlp_forward_numpy(self.encoder_layers, features)
        mu_x = out[: self.latent_dim]
        std_x = np.exp(np.clip(out[self.latent_dim :], self.log_std_min, self.log_std_max))
        return mu_x, std_x

    def rollout(
        self,
        x0: np.ndarray,
        u_ml_min: np.ndarray,
        *,
        with_jacobian: bool,
        disturbance_ml_min: float | np.ndarray = 0.0,
    ) -> Rollout:
        """``mu``/``sigma`` of ``y[k+1..k+Nh]`` from each row of ``x0`` under the rates ``u[k..k+Nh-1]``.

        ``disturbance_ml_min`` (a constant or one value per step) is the disturbance input; ``sigma`` is
        the decoder's aleatoric std (``models.control.uncertainty`` adds process noise and calibration).
        """
        x0 = np.ascontiguousarray(np.atleast_2d(x0), dtype=np.float64)
        u = np.ascontiguousarray(u_ml_min, dtype=np.float64)
        n_points, horizon = x0.shape[0], u.shape[0]
        if np.ndim(disturbance_ml_min) == 0:
            d = np.full(horizon, float(disturbance_ml_min))  # the common case, cheaper than broadcast_to
        else:
            d = np.ascontiguousarray(
                np.broadcast_to(np.asarray(disturbance_ml_min, dtype=np.float64), (horizon,))
            )
        mu = np.empty((n_points, horizon))
        sigma = np.empty((n_points, horizon))
        jac_shape = (n_points, horizon, horizon) if with_jacobian else (1, 1, 1)
        dmu = np.empty(jac_shape)
        dsigma = np.empty(jac_shape)
        t, dec = self.transition, self.decoder
        _rollout_kernel(
            x0, u, d,
            t.w_in, t.b_in, t.w_hidden, t.b_hidden, t.w_out, t.b_out,
            dec.w_in, dec.b_in, dec.w_hidden, dec.b_hidden, dec.w_out, dec.b_out,
            self.y_mean, self.y_std, self.u_scale, self.sigma_floor, with_jacobian,
            mu, sigma, dmu, dsigma,
        )  # fmt: skip
        if not with_jacobian:
            return Rollout(mu, sigma, None, None)
        return Rollout(mu, sigma, dmu, dsigma)


def warm_up() -> None:
    """Load (or, on a fresh install, compile) the numba kernel now rather than in the first solve."""
    layers = 1
    rng = np.random.default_rng(0)
    width, latent = 4, 2

    def packed(n_in: int, n_out: int) -> PackedMLP:
        return PackedMLP(
            rng.standard_normal((n_in, width)),
            np.zeros(width),
            np.zeros((layers, width, width)),
            np.zeros((layers, width)),
            rng.standard_normal((width, n_out)),
            np.zeros(n_out),
        )

    t, d = packed(latent + 2, latent), packed(latent, 2)
    for with_jacobian in (True, False):
        out = [np.empty((1, 3)), np.empty((1, 3)), np.empty((1, 3, 3)), np.empty((1, 3, 3))]
        _rollout_kernel(
            np.zeros((1, latent)), np.zeros(3), np.zeros(3),
            t.w_in, t.b_in, t.w_hidden, t.b_hidden, t.w_out, t.b_out,
            d.w_in, d.b_in, d.w_hidden, d.b_hidden, d.w_out, d.b_out,
            80.0, 15.0, 100.0, 0.01, with_jacobian, *out,
        )  # fmt: skip
