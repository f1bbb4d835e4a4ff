"""Independent plain-numpy references for the transport PDE with recirculation (docs/transport-adaptive.md).

    u_t = u_x + beta(x) u(0, t),   x in [0, 1],   u(1, t) = U(t)

Kernel k(x) = -beta(x) + int_0^x beta(x - y) k(y) dy, transform w = u - int_0^x k(x - y) u(y) dy,
control U = int_0^1 k(1 - y) u(y) dy, and the adaptive Lyapunov update law of the adaptive paper.
Nothing here shares code with a Taichi kernel (a second copy on purpose, to check them by); everything is batched over a leading axis of plants.

Grid: N nodes x_j = j dx, dx = 1 / (N - 1), both ends included; node N - 1 holds the control value.

Quadratures ("rule"), all in units of dx:

* ``first_order`` (the public codes' left Riemann sums): int_a^b f ~ dx sum of f over the nodes
  in [a, b), so int_0^{x_i} k(x_i - y) u(y) dy ~ dx sum_{j=0}^{i-1} k_{i-j} u_j, int_{x_i}^1 g ~
  dx sum_{m=i}^{N-2} g_m and int_0^1 g ~ dx sum_{j=0}^{N-2} g_j.  Its kernel leaves out both end
  terms of the convolution: k_i = -beta_i + dx sum_{j=1}^{i-1} beta_j k_{i-j} (this one reproduces the
  12.4 % error at N = 51, beta = 3, of SPEC-transport).
* ``trapezoid``: the same sums with weight 1/2 on both end nodes of each interval (an interval of
  one node has weight 0); the kernel solves its own end term implicitly:
  k_i = (-beta_i + dx (beta_i k_0 / 2 + sum_{j=1}^{i-1} beta_j k_{i-j})) / (1 - dx beta_0 / 2).
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["transport_kernel_numpy", "transport_transform_numpy", "transport_loop_numpy", "RECOMMENDED_DT", "closed_form_kernel", "VARIANTS"]

RULES = ("first_order", "trapezoid")
SOURCES = ("open", "exact", "frozen", "fd")

#: Discretisations of the same continuous adaptive loop (docs/transport-adaptive.md, sections 4-5).
#: ``control_kernel``: "old" sets U^{n+1} with k_hat^n (the step order of the brief), "new" with the
#: kernel of beta_hat^{n+1}, so that the discrete transform gives w_hat_{N-1}^{n+1} = 0 exactly.
#: ``control`` "gym": PDEControlGym's step, U^{n+1} from u^n over all N nodes.  "recommended" also
#: fills in rule, gain and beta_bar where the call leaves them None (docs/transport-adaptive.md, section 5).
VARIANTS = {
    "standard": {"control_kernel": "old"},
    "consistent": {"control_kernel": "new"},
    "gym": {"control_kernel": "old", "control": "gym"},
    "recommended": {"control_kernel": "new", "rule": "trapezoid", "gain": 2.5, "beta_bar": 2.5},
}


#: The time step the recommended variant was measured at (dx = 0.01; dt / dx = 0.05).
RECOMMENDED_DT = 5e-4


def _check_rule(rule: str) -> None:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, not {rule!r}")


@functools.lru_cache(maxsize=8)
def _kernel_weights(n: int, rule: str) -> np.ndarray:
    """C[i, m]: the weight of beta_{i-m} k_m in the kernel's convolution sum at node i."""
    i, m = np.arange(n)[:, None], np.arange(n)[None, :]
    c = ((m >= 1) & (m <= i - 1)).astype(float)
    if rule == "trapezoid":
        c[(m == 0) & (i >= 1)] = 0.5
        c[(m == i) & (i >= 1)] = 0.5
    return c


@functools.lru_cache(maxsize=8)
def _lag(n: int) -> np.ndarray:
    """L[i, j] = max(i - j, 0): the index of a lower-triangular Toeplitz matrix's entries."""
    i, j = np.arange(n)[:, None], np.arange(n)[None, :]
    return np.maximum(i - j, 0)


def _toeplitz(v: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """G[b, i, j] = v[b, i - j] weights[i, j] (weights vanish above the diagonal)."""
    return v[..., _lag(v.shape[-1])] * weights


def transport_kernel_numpy(beta, rule: str = "first_order") -> np.ndarray:
    """The kernel on the grid, for beta of shape (N,) or (B, N), by forward substitution (batched)."""
    _check_rule(rule)
    beta = np.asarray(beta, dtype=np.float64)
    single = beta.ndim == 1
    beta = np.atleast_2d(beta)
    n = beta.shape[-1]
    dx = 1.0 / (n - 1)
    if n <= 64:  # a dense solve is the faster one on small grids
        matrix = np.eye(n) - dx * _toeplitz(beta, _kernel_weights(n, rule))
        k = np.linalg.solve(matrix, -beta[..., None])[..., 0]
        return k[0] if single else k
    # Nodes 1..N-1 form a lower-triangular Toeplitz system T(a) k = rhs: a = (1 - c dx beta_0, -dx beta_1,
    # -dx beta_2, ...) with c = 0 (first_order) or 1/2 (trapezoid), rhs_i = -beta_i (1 + c dx beta_0)
    # (k_0 = -beta_0 enters with weight c).  T(a)^{-1} is the Toeplitz matrix of the power series 1 / a(z).
    c = 0.5 if rule == "trapezoid" else 0.0
    a = -dx * beta[:, :-1].copy()
    a[:, 0] = 1.0 - c * dx * beta[:, 0]
    rhs = -beta[:, 1:] * (1.0 + c * dx * beta[:, :1])
    k = np.concatenate([-beta[:, :1], _convolve(_series_inverse(a), rhs)], axis=-1)
    return k[0] if single else k


def _convolve(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(p * q) truncated to the length of p (both (B, L)), by FFT."""
    length = p.shape[-1]
    size = 1 << (2 * length - 1).bit_length()
    return np.fft.irfft(np.fft.rfft(p, size) * np.fft.rfft(q, size), size)[..., :length]


def _series_inverse(a: np.ndarray) -> np.ndarray:
    """g with a(z) g(z) = 1 mod z^L, by Newton's doubling g <- g (2 - a g)."""
    length = a.shape[-1]
    g = np.zeros_like(a)
    g[:, 0] = 1.0 / a[:, 0]
    m = 1
    while m < length:
        m = min(2 * m, length)
        e = -_convolve(a[:, :m], g[:, :m])
        e[:, 0] += 2.0
        g[:, :m] = _convolve(g[:, :m], e)
    return g


def closed_form_kernel(x, family: str, b: float, c: float = 0.0) -> np.ndarray:
    """The closed forms of SPEC-transport: "constant" (-b e^{bx}), "linear" (-sqrt(b) sinh(sqrt(b) x)),
    "exponential" (beta = b e^{cx}: -b e^{(b + c) x})."""
    x = np.asarray(x, dtype=np.float64)
    if family == "constant":
        return -b * np.exp(b * x)
    if family == "linear":
        return -np.sqrt(b) * np.sinh(np.sqrt(b) * x)
    if family == "exponential":
        return -b * np.exp((b + c) * x)
    raise ValueError(family)


def _quadrature(n: int, rule: str) -> dict:
    """The weight matrices of one rule (units of dx): forward (transform), adjoint, norm."""
    i, j = np.arange(n)[:, None], np.arange(n)[None, :]
    if rule == "first_order":
        forward = (j <= i - 1).astype(float)
        adjoint = ((j >= i) & (j <= n - 2)).astype(float)
        norm = np.r_[np.ones(n - 1), 0.0]
    else:
        forward = (j <= i).astype(float)
        forward[j == i] = 0.5
        forward[:, 0] = np.where(np.arange(n) >= 1, 0.5, 0.0)
        forward[0] = 0.0
        adjoint = (j >= i).astype(float)
        adjoint[j == i] = 0.5
        adjoint[:, -1] = np.where(np.arange(n) <= n - 2, 0.5, 0.0)
        adjoint[-1] = 0.0
        norm = np.r_[0.5, np.ones(n - 2), 0.5]
    return {"forward": forward, "adjoint": adjoint, "norm": norm}


def _transform(k, u, quad, dx):
    """w_hat = u - int_0^x k(x - y) u dy."""
    return u - dx * (_toeplitz(k, quad["forward"]) @ u[..., None])[..., 0]


def transport_transform_numpy(k, u, rule: str = "first_order") -> np.ndarray:
    """w = u - int_0^x k(x - y) u(y) dy with the rule's weights, for (N,) or (B, N) arrays."""
    _check_rule(rule)
    k, u = np.asarray(k, dtype=np.float64), np.asarray(u, dtype=np.float64)
    n = u.shape[-1]
    w = _transform(np.atleast_2d(k), np.atleast_2d(u), _quadrature(n, rule), 1.0 / (n - 1))
    return w[0] if u.ndim == 1 else w


def _adjoint(k, w, ex, quad, dx):
    """A_i = int_{x_i}^1 e^y k(y - x_i) w(y) dy."""
    gt = k[..., _lag(k.shape[-1]).T] * quad["adjoint"]  # k(x_m - x_i) for m >= i
    return dx * (gt @ (ex * w)[..., None])[..., 0]


def _control(k, u, quad, dx):
    """U solving U = int_0^1 k(1 - y) u(y) dy, where u(1) = U itself carries the weight of node N - 1."""
    weights = quad["forward"][-1]
    s = np.sum(weights[:-1] * k[..., :0:-1] * u[..., :-1], axis=-1)
    return dx * s / (1.0 - dx * weights[-1] * k[..., 0])


def _update(beta_hat, u, k, quad, dx, ex, gain, beta_bar, dt):
    """phi of the update law, projected; returns (beta_hat^{n+1}, w_hat, int e^x w_hat^2)."""
    w = _transform(k, u, quad, dx)
    energy = dx * np.sum(quad["norm"] * ex * w**2, axis=-1)
    adj = _adjoint(k, w, ex, quad, dx)
    scale = gain / (1.0 + energy)
    phi = scale[:, None] * (ex * w - adj) * u[:, :1]
    if beta_bar is not None:
        phi = np.where((np.abs(beta_hat) >= beta_bar) & (phi * beta_hat > 0), 0.0, phi)
        new = np.clip(beta_hat + dt * phi, -beta_bar, beta_bar)
    else:
        new = beta_hat + dt * phi
    return new, w, energy


def _plant_step(u, beta, k, quad, dt, dx, control):
    """Explicit Euler, first-order upwind on nodes 0..N-2, then the boundary node N-1 = U^{n+1}."""
    un = u.copy()
    un[:, :-1] += dt * ((u[:, 1:] - u[:, :-1]) / dx + beta[:, :-1] * u[:, :1])
    if control == "open":
        un[:, -1] = 0.0
    elif control == "gym":  # PDEControlGym: U^{n+1} = dx sum_{j=0}^{N-1} k(1 - x_j) u_j^n, all nodes of u^n
        un[:, -1] = dx * np.sum(k[:, ::-1] * u, axis=-1)
    else:
        un[:, -1] = _control(k, un, quad, dx)
    return un


def _norm(f, dx):
    return np.sqrt(dx * np.sum(f**2, axis=-1))


def _settings(source, variant, rule, gain, beta_bar):
    """The variant's options, with its defaults for rule, gain and beta_bar where the call gave None."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, not {source!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {tuple(VARIANTS)}, not {variant!r}")
    opts = VARIANTS[variant]
    rule = rule or opts.get("rule", "first_order")
    _check_rule(rule)
    gain = opts.get("gain") if gain is None and source == "fd" else gain
    if source == "fd" and gain is None:
        raise ValueError("source 'fd' needs a gain")
    return opts, rule, gain, opts.get("beta_bar") if beta_bar is None else beta_bar


def transport_loop_numpy(beta, dt: float, steps: int, *, u0=1.0, source: str = "fd", rule: str | None = None,
                         gain: float | None = None, beta_hat0=None, beta_bar: float | None = None,
                         log_every: int = 100, variant: str = "standard", blowup: float = 1e6) -> dict:
    """The closed loop in plain numpy, batched over plants; returns the log and the final state.

    ``beta``: (N,) or (B, N) on the grid.  ``source``: "open" (U = 0), "exact" (the kernel of the true
    beta, fixed), "frozen" (the kernel of beta_hat0, fixed), "fd" (adaptive: the kernel of beta_hat
    re-solved every step).  One step n -> n + 1 ("standard" variant):

    1. k_hat from beta_hat^n with ``rule``;
    2. w_hat = u^n - int_0^x k_hat(x - y) u^n dy and A_i = int_{x_i}^1 e^y k_hat(y - x_i) w_hat dy;
    3. phi_i = gain / (1 + int e^y w_hat^2) (e^{x_i} w_hat_i - A_i) u_0^n, projected onto |beta_hat| <=
       beta_bar (phi zeroed where |beta_hat_i| >= beta_bar pushes outward, the Euler step clipped);
       beta_hat^{n+1} = beta_hat^n + dt phi;
    4. u_j^{n+1} = u_j^n + dt ((u_{j+1}^n - u_j^n) / dx + beta_j u_0^n), j <= N - 2, then
       U^{n+1} = u_{N-1}^{n+1} = int_0^1 k(1 - y) u^{n+1} dy with the rule's weights, solved for U
       where node N - 1 carries weight (trapezoid: 1/2 with k(0)).  The kernel is k_hat^n in the
       standard variant, the kernel of beta_hat^{n+1} in "consistent" and "recommended" (VARIANTS;
       "recommended" = consistent + trapezoid + gain 2.5 + beta_bar 2.5, measured at dt = 5e-4,
       dx = 0.01; ``rule``, ``gain``, ``beta_bar`` left None take the variant's, else first_order
       and no projection).

    Logged every ``log_every`` steps (and at t = 0): t, u_norm (sqrt(dx sum u^2)), U, beta_err
    (||beta - beta_hat||), w_norm (||w_hat||), lyapunov (1/2 log(1 + int e^x w_hat^2) + ||beta -
    beta_hat||^2 / (2 gain)).  A plant whose ||u|| passes ``blowup`` is stopped; its later logs are inf
    and ``blown_at`` holds the time (inf where it never blew up).
    """
    opts, rule, gain, beta_bar = _settings(source, variant, rule, gain, beta_bar)
    beta = np.asarray(beta, dtype=np.float64)
    single = beta.ndim == 1
    beta = np.atleast_2d(beta)
    batch, n = beta.shape
    dx = 1.0 / (n - 1)
    if dt > dx:
        raise ValueError(f"dt = {dt} exceeds the upwind CFL bound dx = {dx}")
    x = np.linspace(0.0, 1.0, n)
    ex = np.exp(x)
    quad = _quadrature(n, rule)
    u = np.broadcast_to(np.asarray(u0, dtype=np.float64), (batch, n)).copy()
    bh = np.broadcast_to(np.asarray(1.0 if beta_hat0 is None else beta_hat0, dtype=np.float64), (batch, n)).copy()
    gain = None if gain is None else np.broadcast_to(np.asarray(gain, dtype=np.float64), (batch,))
    fixed = {"exact": beta, "frozen": bh}.get(source)
    k = transport_kernel_numpy(fixed if fixed is not None else bh, rule)
    alive = np.ones(batch, dtype=bool)
    blown_at = np.full(batch, np.inf)
    log = {name: [] for name in ("t", "u_norm", "U", "beta_err", "w_norm", "lyapunov")}

    def record(step, w, energy):
        err = _norm(beta - bh, dx)
        lyap = 0.5 * np.log1p(energy) + (err**2 / (2 * gain) if gain is not None else 0.0)
        for name, value in (("u_norm", _norm(u, dx)), ("U", u[:, -1]), ("beta_err", err),
                            ("w_norm", _norm(w, dx)), ("lyapunov", lyap)):
            log[name].append(np.where(alive, value, np.inf))
        log["t"].append(step * dt)

    for step in range(steps + 1):
        if source == "fd":
            if step == 0 or opts["control_kernel"] == "old":
                k = transport_kernel_numpy(bh, rule)
            new, w, energy = _update(bh, u, k, quad, dx, ex, gain, beta_bar, dt)
        if step % log_every == 0:
            if source != "fd":
                w = _transform(k, u, quad, dx)
                energy = dx * np.sum(quad["norm"] * ex * w**2, axis=-1)
            record(step, w, energy)
        if step == steps:
            break
        if source == "fd":
            bh = new
            if opts["control_kernel"] == "new":
                k = transport_kernel_numpy(bh, rule)
        u = _plant_step(u, beta, k, quad, dt, dx, "open" if source == "open" else opts.get("control", "new"))
        if (step + 1) % 20 == 0 or (step + 1) % log_every == 0:  # a stopped plant stays at u = 0, beta_hat = 0
            dead = alive & ~(_norm(u, dx) < blowup)
            blown_at[dead] = (step + 1) * dt
            alive &= ~dead
            u[dead], bh[dead] = 0.0, 0.0
    out = {name: np.array(values) for name, values in log.items()}
    out.update(u=u, beta_hat=bh, k_hat=k, blown_at=blown_at)
    if single:
        out = {name: (v[0] if name in ("u", "beta_hat", "k_hat", "blown_at") else v if name == "t" else v[:, 0])
               for name, v in out.items()}
    return out
