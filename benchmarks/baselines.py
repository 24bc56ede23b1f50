"""Reference implementations of the closed loop in plain NumPy / SciPy (no JAX).

They integrate the same equations as ``spacejax.simulate`` but are written independently,
from the model rather than from the package's code:

* the inertia matrix comes from the kinetic energy in absolute link angles,
  T = 1/2 phid^T M(theta) phid with M_jk = G_jk cos(phi_j - phi_k) and phid = L qd
  (L lower-triangular ones), so D = L^T M L;
* the Coriolis/centrifugal vector is H(q, qd) qd = Ddot qd - 1/2 [qd^T dD/dq_i qd]_i
  (the Christoffel form), with dD/dtheta_k from the derivative of M -- no closed-form H;
* Dbar = D_rr - D_r0 D_00^-1 D_0r (eq. 12) and Hbar qd_r is the Christoffel vector of Dbar
  (eq. 13), with dDbar/dtheta_k by the quotient rule;
* SMFTC (eqs. 16-20) and CTC (eq. 37) as printed, Lambda(t) tau reaching the joints (14).

Discretisation of :func:`rollout_vectorised` and :func:`rollout_loop` is the package's:
the controller samples every dt (zero-order hold), its memory (v, lam_hat) advances by
forward Euler, the plant takes one classical RK4 step with Lambda at the stage times; the
metrics are accumulated exactly as ``spacejax.rollout`` documents them (left-point sums).
:func:`solve_ivp_scenario` instead evaluates the control law continuously inside the
right-hand side of an adaptive integrator (no sampling), the textbook way to simulate the
paper's continuous-time closed loop.

Inputs are plain NumPy: a scenario batch is a dict (see :func:`scenario_arrays`) and a
controller a dict (see :func:`controller_dict`); converting from spacejax objects is the
caller's job (``benchmarks.run``), so this module never imports JAX.
"""

from __future__ import annotations

import math
import time

import numpy as np

ROBOT_FIELDS = ("m0", "m1", "m2", "J0", "J1", "J2", "l0", "l1", "l2", "a1", "a2")
METRIC_FIELDS = ("rms_error", "rms_error_post", "rms_error_last", "max_error", "max_error_post",
                 "itae", "itae_post", "max_tau", "control_effort", "chattering",
                 "lam_error_last", "lam_settling_time", "max_momentum", "status", "t_fail")
OK, NONFINITE, BOUND = 0, 1, 2


# --------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------

def scenario_arrays(robot, fault, reference, q0, qd0) -> dict:
    """Plain-NumPy scenario batch. robot: mapping of ROBOT_FIELDS to (B,) arrays (plant);
    fault: (t_fault, lam, ramp) each (B, 2); reference: (amplitude, omega, phase, offset)
    each (B, 2); q0, qd0: (B, 3)."""
    f = lambda a: np.asarray(a, dtype=np.float64)
    out = {"robot": {k: f(robot[k]) for k in ROBOT_FIELDS}}
    out["t_fault"], out["lam"], out["ramp"] = (f(a) for a in fault)
    out["amplitude"], out["omega"], out["phase"], out["offset"] = (f(a) for a in reference)
    out["q0"], out["qd0"] = f(q0), f(qd0)
    n = out["q0"].shape[0]
    for k, v in out["robot"].items():
        out["robot"][k] = np.broadcast_to(v, (n,)).copy()
    return out


def take(scen: dict, idx) -> dict:
    """Sub-batch of a scenario dict."""
    idx = np.atleast_1d(np.asarray(idx))
    out = {k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in scen.items() if k != "robot"}
    out["robot"] = {k: v[idx] for k, v in scen["robot"].items()}
    return out


def controller_dict(kind: str, **p) -> dict:
    """kind "smftc": k11, k12, k21, k22, alpha, Gamma, eps, v0 (2,), lam_hat0 (2,),
    lam_bounds (lo, hi) or None, sign ("hard", "tanh", "sat"), sign_width.
    kind "ctc": kp, kv."""
    if kind not in ("smftc", "ctc"):
        raise ValueError(f"kind = {kind!r} is invalid: must be 'smftc' or 'ctc'")
    return {"kind": kind, **p}


# --------------------------------------------------------------------------------------
# model (elementwise: works on floats and on (B,) arrays alike)
# --------------------------------------------------------------------------------------

def link_gram(p: dict):
    """G_jk = sum_i m_i c_ij c_ik + J_j delta_jk, the kinetic-energy weights of the unit
    vectors' derivatives (eq. 3 with zero linear momentum). Returns (G00, G11, G22, G01,
    G02, G12)."""
    m0, m1, m2 = p["m0"], p["m1"], p["m2"]
    M = m0 + m1 + m2
    n0 = -(m1 + m2) * p["l0"] / M
    n1 = -(m1 * p["a1"] + m2 * p["l1"]) / M
    n2 = -m2 * p["a2"] / M
    # coefficient of e0', e1', e2' in the velocity of each mass centre (eq. 3)
    c = ((n0, n1, n2), (n0 + p["l0"], n1 + p["a1"], n2), (n0 + p["l0"], n1 + p["l1"], n2 + p["a2"]))
    m = (m0, m1, m2)
    g = lambda j, k: sum(m[i] * c[i][j] * c[i][k] for i in range(3))
    return (g(0, 0) + p["J0"], g(1, 1) + p["J1"], g(2, 2) + p["J2"], g(0, 1), g(0, 2), g(1, 2))


def _mass(G, c1, c2, c12):
    """Upper triangle of D = L^T M L, D_ab = sum_{j >= a, k >= b} M_jk."""
    g00, g11, g22, g01, g02, g12 = G
    m01, m02, m12 = g01 * c1, g02 * c12, g12 * c2
    d22 = g22
    d12 = m12 + g22
    d11 = g11 + 2 * m12 + g22
    d02 = m02 + m12 + g22
    d01 = m01 + m02 + g11 + 2 * m12 + g22
    d00 = g00 + g11 + g22 + 2 * (m01 + m02 + m12)
    return d00, d01, d02, d11, d12, d22


def _mass_partials(G, s1, s2, s12):
    """dD/dtheta1 and dD/dtheta2 (upper triangles, same order as _mass)."""
    _, _, _, g01, g02, g12 = G
    a01, a02 = -g01 * s1, -g02 * s12  # dM01/dth1, dM02/dth1 (= dM02/dth2)
    b12 = -g12 * s2  # dM12/dth2
    z = 0.0 * s1
    d1 = (2 * (a01 + a02), a01 + a02, a02, z, z, z)
    d2 = (2 * (a02 + b12), a02 + 2 * b12, a02 + b12, 2 * b12, b12, z)
    return d1, d2


def _coriolis(G, s1, s2, s12, qd):
    """H(q, qd) qd = Ddot qd - 1/2 [qd^T dD/dq_i qd]_i, computed in absolute rates."""
    _, _, _, g01, g02, g12 = G
    w0, w1, w2 = qd
    p0, p1, p2 = w0, w0 + w1, w0 + w1 + w2  # phid = L qd
    md01 = -g01 * s1 * w1
    md02 = -g02 * s12 * (w1 + w2)
    md12 = -g12 * s2 * w2
    y0 = md01 * p1 + md02 * p2  # Mdot phid
    y1 = md01 * p0 + md12 * p2
    y2 = md02 * p0 + md12 * p1
    quad1 = -2 * (g01 * s1 * p0 * p1 + g02 * s12 * p0 * p2)  # phid^T dM/dth1 phid
    quad2 = -2 * (g12 * s2 * p1 * p2 + g02 * s12 * p0 * p2)
    return y0 + y1 + y2, y1 + y2 - 0.5 * quad1, y2 - 0.5 * quad2  # L^T (Mdot phid) - ...


def _dbar(D):
    d00, d01, d02, d11, d12, d22 = D
    return d11 - d01 * d01 / d00, d12 - d01 * d02 / d00, d22 - d02 * d02 / d00


def _dbar_partial(D, dD):
    d00, d01, d02 = D[0], D[1], D[2]
    e00, e01, e02, e11, e12, e22 = dD
    q = lambda di, dj, ei, ej: (ei * dj + di * ej) / d00 - di * dj * e00 / (d00 * d00)
    return e11 - q(d01, d01, e01, e01), e12 - q(d01, d02, e01, e02), e22 - q(d02, d02, e02, e02)


def _trig(q1, q2, sin, cos):
    s1, c1, s2, c2 = sin(q1), cos(q1), sin(q2), cos(q2)
    return c1, s1, c2, s2, cos(q1 + q2), sin(q1 + q2)


def plant_acc(G, q, qd, u, sin=np.sin, cos=np.cos):
    """qdd of D qdd + H qd = [0, u] (u: torque reaching the joints), by eliminating the
    unactuated base row: Dbar qdd_r = u - c_r + D_r0 c_0 / D_00."""
    c1, s1, c2, s2, c12, s12 = _trig(q[1], q[2], sin, cos)
    D = _mass(G, c1, c2, c12)
    d00, d01, d02 = D[0], D[1], D[2]
    h0, h1, h2 = _coriolis(G, s1, s2, s12, qd)
    b11, b12, b22 = _dbar(D)
    r1 = u[0] - h1 + d01 * h0 / d00
    r2 = u[1] - h2 + d02 * h0 / d00
    det = b11 * b22 - b12 * b12
    a1 = (b22 * r1 - b12 * r2) / det
    a2 = (b11 * r2 - b12 * r1) / det
    a0 = -(h0 + d01 * a1 + d02 * a2) / d00
    return a0, a1, a2


def momentum(G, q, qd, cos=np.cos):
    """Angular momentum D[0, :] qd."""
    D = _mass(G, cos(q[1]), cos(q[2]), cos(q[1] + q[2]))
    return D[0] * qd[0] + D[1] * qd[1] + D[2] * qd[2]


def fault_gains(sc: dict, t):
    """Lambda(t) diagonal, (..., 2): a step (ramp 0) or a linear ramp from 1 to lam."""
    tf, lam, ramp = sc["t_fault"], sc["lam"], sc["ramp"]
    abrupt = ramp <= 0
    frac = np.where(abrupt, (t >= tf).astype(np.float64),
                    np.clip((t - tf) / np.where(abrupt, 1.0, ramp), 0.0, 1.0))
    return 1.0 - (1.0 - lam) * frac


def reference(sc: dict, t):
    A, w, ph, off = sc["amplitude"], sc["omega"], sc["phase"], sc["offset"]
    arg = w * t + ph
    s, c = np.sin(arg), np.cos(arg)
    return off + A * s, A * w * c, -A * w * w * s


def _sign(S, kind, width):
    if kind in ("hard", "ste"):  # "ste": the true sign forward (its surrogate is only a slope)
        return np.sign(S)
    if kind == "tanh":
        return np.tanh(S / width)
    if kind == "sat":
        return np.clip(S / width, -1.0, 1.0)
    raise ValueError(f"sign = {kind!r} is invalid: must be hard, ste, tanh or sat")


# --------------------------------------------------------------------------------------
# control laws (vectorised over the batch; joint quantities are pairs of (B,) arrays)
# --------------------------------------------------------------------------------------

def smftc_vec(ctrl, Gm, q, qd, rq, rqd, rqdd, v, lam_hat, dt):
    """Eqs. (16)-(20) sampled: returns tau, v_next, lam_hat_next (each a pair)."""
    c1, s1, c2, s2, c12, s12 = _trig(q[1], q[2], np.sin, np.cos)
    D = _mass(Gm, c1, c2, c12)
    b11, b12, b22 = _dbar(D)
    dD1, dD2 = _mass_partials(Gm, s1, s2, s12)
    B1, B2 = _dbar_partial(D, dD1), _dbar_partial(D, dD2)
    w1, w2 = qd[1], qd[2]
    # Christoffel vector of Dbar: Bdot w - 1/2 [w^T dB/dth_i w]
    bd11 = B1[0] * w1 + B2[0] * w2
    bd12 = B1[1] * w1 + B2[1] * w2
    bd22 = B1[2] * w1 + B2[2] * w2
    quad = lambda B: B[0] * w1 * w1 + 2 * B[1] * w1 * w2 + B[2] * w2 * w2
    hq1 = bd11 * w1 + bd12 * w2 - 0.5 * quad(B1)
    hq2 = bd12 * w1 + bd22 * w2 - 0.5 * quad(B2)
    eps = ctrl["eps"]
    e = (q[1] - rq[0], q[2] - rq[1])
    ed = (w1 - rqd[0], w2 - rqd[1])
    S = (ed[0] + eps * e[0], ed[1] + eps * e[1])
    sg = tuple(_sign(s, ctrl["sign"], ctrl.get("sign_width", 1.0)) for s in S)
    k1, k2 = (ctrl["k11"], ctrl["k12"]), (ctrl["k21"], ctrl["k22"])
    # eq. (18): tau = Lam_hat^-1 Dbar (-k1 sqrt|S| sgn S + v + Dbar^-1 Hbar qd_r + qdd_d - eps ed)
    a = [-k1[i] * np.sqrt(np.abs(S[i])) * sg[i] + v[i] + rqdd[i] - eps * ed[i] for i in range(2)]
    tau = ((b11 * a[0] + b12 * a[1] + hq1) / lam_hat[0], (b12 * a[0] + b22 * a[1] + hq2) / lam_hat[1])
    v_next = tuple(v[i] - 0.5 * dt * k2[i] * sg[i] for i in range(2))  # eq. (19)
    det = b11 * b22 - b12 * b12
    r = ((b22 * sg[0] - b12 * sg[1]) / det, (b11 * sg[1] - b12 * sg[0]) / det)  # Dbar^-T sgn S
    gain = ctrl["alpha"] * ctrl["Gamma"]
    lam_next = [lam_hat[i] + dt * gain * r[i] * tau[i] for i in range(2)]  # eq. (20), diagonal
    if ctrl.get("lam_bounds") is not None:
        lo, hi = ctrl["lam_bounds"]
        lam_next = [np.clip(x, lo, hi) for x in lam_next]
    return tau, v_next, tuple(lam_next), S


def ctc_vec(ctrl, Gm, q, qd, rq, rqd, rqdd):
    """Eq. (37): tau = Dbar (qdd_d - kv ed - kp e) + Cbar, on the controller's model."""
    c1, s1, c2, s2, c12, s12 = _trig(q[1], q[2], np.sin, np.cos)
    D = _mass(Gm, c1, c2, c12)
    b11, b12, b22 = _dbar(D)
    h0, h1, h2 = _coriolis(Gm, s1, s2, s12, qd)
    cb1 = h1 - D[1] * h0 / D[0]  # eq. (12)
    cb2 = h2 - D[2] * h0 / D[0]
    a = [rqdd[i] - ctrl["kv"] * (qd[i + 1] - rqd[i]) - ctrl["kp"] * (q[i + 1] - rq[i])
         for i in range(2)]
    return (b11 * a[0] + b12 * a[1] + cb1, b12 * a[0] + b22 * a[1] + cb2)


# --------------------------------------------------------------------------------------
# metrics (shared by the fixed-step baselines; any batch shape (..., 2))
# --------------------------------------------------------------------------------------

class _Metrics:
    """Left-point accumulators of spacejax.rollout's Metrics, with freeze-on-divergence."""

    def __init__(self, sc, shape, t_final, dt, window, lam_band, bounds):
        lam = sc["lam"]
        faulty = lam < 1
        self.t_post = np.where(faulty.any(-1), np.where(faulty, sc["t_fault"], np.inf).min(-1), 0.0)
        self.t_onset, self.faulty = sc["t_fault"], faulty
        self.t_final, self.dt, self.t_last = t_final, dt, t_final - window
        self.lam_band, self.bounds = lam_band, bounds
        z = lambda: np.zeros(shape + (2,))
        self.sse, self.sse_post, self.sse_last = z(), z(), z()
        self.max_e, self.max_e_post, self.itae, self.itae_post = z(), z(), z(), z()
        self.max_tau, self.effort, self.tv, self.tau_prev, self.lam_err = z(), z(), z(), z(), z()
        self.last_out = np.full(shape + (2,), -np.inf)
        self.max_mom = np.zeros(shape)
        self.status = np.zeros(shape, np.int64)
        self.t_fail = np.full(shape, np.inf)

    def update(self, k, t, e, tau, lam, lam_hat_used, mom, new_state):
        """One sample; e, tau, lam, lam_hat_used: (..., 2); mom: (...); new_state: arrays
        whose finiteness and bounds decide divergence (q_new, qd_new, tau, memory).
        Returns the boolean "keep" mask (advance the state)."""
        dt = self.dt
        e_max, qd_max, tau_max = self.bounds
        q_new, qd_new, mem = new_state
        alive = self.status == OK
        finite = (np.isfinite(q_new).all(-1) & np.isfinite(qd_new).all(-1)
                  & np.isfinite(tau).all(-1) & np.isfinite(mem).all(-1))
        with np.errstate(invalid="ignore"):
            in_b = ((np.abs(e).max(-1) <= e_max) & (np.abs(qd_new).max(-1) <= qd_max)
                    & (np.abs(tau).max(-1) <= tau_max))
        fail = alive & ~(finite & in_b)
        self.status = np.where(fail, np.where(finite, BOUND, NONFINITE), self.status)
        self.t_fail = np.where(fail, t, self.t_fail)
        keep = alive & ~fail
        a2 = alive[..., None]
        w = np.where(a2, dt, 0.0)
        tau_m = np.where(a2, tau, 0.0)
        e_m = np.where(a2, e, 0.0)
        ae = np.abs(e_m)
        post = t >= self.t_post[..., None]
        last = t >= self.t_last
        self.sse += w * e_m**2
        self.sse_post += np.where(post, w, 0.0) * e_m**2
        if last:
            self.sse_last += w * e_m**2
        np.maximum(self.max_e, ae, out=self.max_e)
        np.maximum(self.max_e_post, np.where(post, ae, 0.0), out=self.max_e_post)
        self.itae += w * t * ae
        self.itae_post += np.where(post, w * (t - self.t_post[..., None]), 0.0) * ae
        np.maximum(self.max_tau, np.abs(tau_m), out=self.max_tau)
        self.effort += w * tau_m**2
        if k > 0:
            self.tv += np.where(a2, np.abs(tau_m - self.tau_prev), 0.0)
        self.tau_prev = tau_m
        lam_err = np.abs(lam_hat_used - lam)
        if last:
            self.lam_err += np.where(a2, dt, 0.0) * lam_err
        out = (lam_err > self.lam_band) & (t >= self.t_onset) & self.faulty
        self.last_out = np.where(out & a2, t, self.last_out)
        self.max_mom = np.maximum(self.max_mom, np.where(alive, np.abs(mom), 0.0))
        return keep

    def finish(self) -> dict:
        T, dt = self.t_final, self.dt
        bad = (self.status != OK)[..., None]
        inf = lambda v: np.where(bad, np.inf, v)
        span = lambda a: np.maximum(a, dt)
        never = self.last_out >= T - 1.5 * dt
        # NaN for a joint that never fails (not applicable), inf if it never settles
        settle = np.where(self.faulty, np.maximum(self.last_out + dt - self.t_onset, 0.0), np.nan)
        settle = np.where(self.faulty & never, np.inf, settle)
        # -inf for a fault whose onset is past the last step (it never acted)
        settle = np.where(self.faulty & (self.t_onset > T - 0.5 * dt), -np.inf, settle)
        return {
            "rms_error": inf(np.sqrt(self.sse / T)),
            "rms_error_post": inf(np.sqrt(self.sse_post / span(T - self.t_post)[..., None])),
            "rms_error_last": inf(np.sqrt(self.sse_last / span(T - self.t_last))),
            "max_error": inf(self.max_e), "max_error_post": inf(self.max_e_post),
            "itae": inf(self.itae), "itae_post": inf(self.itae_post),
            "max_tau": self.max_tau, "control_effort": self.effort, "chattering": self.tv / T,
            "lam_error_last": inf(self.lam_err / span(T - self.t_last)),
            "lam_settling_time": inf(settle), "max_momentum": self.max_mom,
            "status": self.status, "t_fail": self.t_fail,
        }


def _check_grid(t_final, dt):
    n = int(round(t_final / dt))
    if n < 1 or abs(n * dt - t_final) > 1e-9 * max(1.0, t_final):
        raise ValueError(f"t_final = {t_final!r} must be a whole multiple of dt = {dt!r}")
    return n


# --------------------------------------------------------------------------------------
# (a) vectorised NumPy over the batch
# --------------------------------------------------------------------------------------

def rollout_vectorised(sc: dict, ctrl: dict, model: dict, *, t_final=30.0, dt=1e-3,
                       window=None, lam_band=0.1, bounds=(math.pi, 100.0, 1e6)) -> dict:
    """Fixed-step closed loop of the whole batch at once; returns Metrics-like arrays."""
    n_steps = _check_grid(t_final, dt)
    window = min(5.0, float(t_final)) if window is None else window
    B = sc["q0"].shape[0]
    Gp = link_gram(sc["robot"])
    Gm = link_gram(model)
    q = [sc["q0"][:, i].copy() for i in range(3)]
    qd = [sc["qd0"][:, i].copy() for i in range(3)]
    smftc = ctrl["kind"] == "smftc"
    if smftc:
        v = tuple(np.full(B, float(ctrl["v0"][i])) for i in range(2))
        lam_hat = tuple(np.full(B, float(ctrl["lam_hat0"][i])) for i in range(2))
    acc = _Metrics(sc, (B,), t_final, dt, window, lam_band, bounds)
    ref_sc = {k: sc[k].T for k in ("amplitude", "omega", "phase", "offset")}  # (2, B)
    flt = {k: sc[k].T for k in ("t_fault", "lam", "ramp")}
    for k in range(n_steps):
        t = k * dt
        rq, rqd, rqdd = reference(ref_sc, t)
        if smftc:
            tau, v_new, lam_new, _ = smftc_vec(ctrl, Gm, q, qd, rq, rqd, rqdd, v, lam_hat, dt)
            lam_used = np.stack(lam_hat, -1)
        else:
            tau = ctc_vec(ctrl, Gm, q, qd, rq, rqd, rqdd)
        lam_t = [fault_gains(flt, t + h) for h in (0.0, 0.5 * dt, dt)]  # (2, B) each

        def f(x, w, L):
            return w, plant_acc(Gp, x, w, (L[0] * tau[0], L[1] * tau[1]))

        ax = lambda y, a, kk: [yi + a * ki for yi, ki in zip(y, kk)]
        k1q, k1w = f(q, qd, lam_t[0])
        k2q, k2w = f(ax(q, 0.5 * dt, k1q), ax(qd, 0.5 * dt, k1w), lam_t[1])
        k3q, k3w = f(ax(q, 0.5 * dt, k2q), ax(qd, 0.5 * dt, k2w), lam_t[1])
        k4q, k4w = f(ax(q, dt, k3q), ax(qd, dt, k3w), lam_t[2])
        comb = lambda y, a, b, c, d: [y[i] + dt / 6 * (a[i] + 2 * b[i] + 2 * c[i] + d[i]) for i in range(3)]
        q_new, qd_new = comb(q, k1q, k2q, k3q, k4q), comb(qd, k1w, k2w, k3w, k4w)
        tau_a = np.stack(tau, -1)
        mem = np.stack(v_new + lam_new, -1) if smftc else np.zeros((B, 1))
        e = np.stack([q[1] - rq[0], q[2] - rq[1]], -1)
        keep = acc.update(k, t, e, tau_a, lam_t[0].T, lam_used if smftc else np.ones((B, 2)),
                          momentum(Gp, q, qd), (np.stack(q_new, -1), np.stack(qd_new, -1), mem))
        q = [np.where(keep, a, b) for a, b in zip(q_new, q)]
        qd = [np.where(keep, a, b) for a, b in zip(qd_new, qd)]
        if smftc:
            v = tuple(np.where(keep, a, b) for a, b in zip(v_new, v))
            lam_hat = tuple(np.where(keep, a, b) for a, b in zip(lam_new, lam_hat))
    return acc.finish()


# --------------------------------------------------------------------------------------
# (b) per-scenario loop, textbook matrix form with small NumPy arrays
# --------------------------------------------------------------------------------------

_L = np.tril(np.ones((3, 3)))


class _Model:
    """Matrix form of the model for one scenario: D = L^T M L, H qd by Christoffel symbols."""

    def __init__(self, p: dict):
        g00, g11, g22, g01, g02, g12 = (float(x) for x in link_gram(p))
        self.G = np.array([[g00, g01, g02], [g01, g11, g12], [g02, g12, g22]])

    def matrices(self, q):
        """D (3, 3) and [dD/dq0, dD/dq1, dD/dq2] (each (3, 3))."""
        th1, th2 = q[1], q[2]
        C = np.array([[1.0, np.cos(th1), np.cos(th1 + th2)],
                      [np.cos(th1), 1.0, np.cos(th2)],
                      [np.cos(th1 + th2), np.cos(th2), 1.0]])
        s1, s2, s12 = np.sin(th1), np.sin(th2), np.sin(th1 + th2)
        dC1 = np.array([[0.0, -s1, -s12], [-s1, 0.0, 0.0], [-s12, 0.0, 0.0]])
        dC2 = np.array([[0.0, 0.0, -s12], [0.0, 0.0, -s2], [-s12, -s2, 0.0]])
        D = _L.T @ (self.G * C) @ _L
        dD = [np.zeros((3, 3)), _L.T @ (self.G * dC1) @ _L, _L.T @ (self.G * dC2) @ _L]
        return D, dD

    def coriolis(self, q, qd, mats=None):
        D, dD = self.matrices(q) if mats is None else mats
        Ddot = sum(dD[k] * qd[k] for k in range(3))
        return Ddot @ qd - 0.5 * np.array([qd @ dD[i] @ qd for i in range(3)])

    def acc(self, q, qd, u):
        D, dD = mats = self.matrices(q)
        return np.linalg.solve(D, np.concatenate([[0.0], u]) - self.coriolis(q, qd, mats))

    def joint(self, q, qd):
        """Dbar (2, 2), Hbar (2, 2) of eqs. (12)-(13), Cbar (2,) of eq. (12)."""
        D, dD = mats = self.matrices(q)
        r0 = D[1:, 0]
        Dbar = D[1:, 1:] - np.outer(r0, r0) / D[0, 0]
        dB = []
        for k in (1, 2):
            d = dD[k]
            dB.append(d[1:, 1:] - (np.outer(d[1:, 0], r0) + np.outer(r0, d[1:, 0])) / D[0, 0]
                      + np.outer(r0, r0) * d[0, 0] / D[0, 0] ** 2)
        w = qd[1:]
        Hbar = np.zeros((2, 2))
        for i in range(2):
            for j in range(2):
                Hbar[i, j] = sum(0.5 * (dB[k][i, j] + dB[j][i, k] - dB[i][j, k]) * w[k] for k in range(2))
        hqd = self.coriolis(q, qd, mats)
        Cbar = hqd[1:] - r0 * hqd[0] / D[0, 0]
        return Dbar, Hbar, Cbar

    def momentum(self, q, qd):
        return self.matrices(q)[0][0] @ qd


def _ref1(sc1, t):
    arg = sc1["omega"] * t + sc1["phase"]
    A, w = sc1["amplitude"], sc1["omega"]
    return sc1["offset"] + A * np.sin(arg), A * w * np.cos(arg), -A * w * w * np.sin(arg)


def control_law(ctrl, model: _Model, t, q, qd, ref, mem, dt=None):
    """Control law at one state. Returns tau (2,), the memory's time derivative (SMFTC:
    (vdot, lam_hat_dot), (2, 2); CTC: None) and S. ``mem`` = (v, lam_hat) for SMFTC."""
    rq, rqd, rqdd = ref
    e, ed = q[1:] - rq, qd[1:] - rqd
    Dbar, Hbar, Cbar = model.joint(q, qd)
    if ctrl["kind"] == "ctc":
        return Dbar @ (rqdd - ctrl["kv"] * ed - ctrl["kp"] * e) + Cbar, None, ed + 3.0 * e
    v, lam_hat = mem
    S = ed + ctrl["eps"] * e  # eq. (16)
    sg = _sign(S, ctrl["sign"], ctrl.get("sign_width", 1.0))
    k1 = np.array([ctrl["k11"], ctrl["k12"]])
    k2 = np.array([ctrl["k21"], ctrl["k22"]])
    inner = -k1 * np.sqrt(np.abs(S)) * sg + v + np.linalg.solve(Dbar, Hbar @ qd[1:]) + rqdd - ctrl["eps"] * ed
    tau = (Dbar @ inner) / lam_hat  # eq. (18)
    vdot = -0.5 * k2 * sg  # eq. (19)
    lam_dot = ctrl["alpha"] * ctrl["Gamma"] * np.diag(np.outer(np.linalg.solve(Dbar.T, sg), tau))  # (20)
    return tau, np.stack([vdot, lam_dot]), S


def _scenario(sc, i):
    one = {k: (v[i] if isinstance(v, np.ndarray) else v) for k, v in sc.items() if k != "robot"}
    one["robot"] = {k: float(v[i]) for k, v in sc["robot"].items()}
    return one


def rollout_loop(sc: dict, ctrl: dict, model: dict, *, t_final=30.0, dt=1e-3, window=None,
                 lam_band=0.1, bounds=(math.pi, 100.0, 1e6)) -> dict:
    """Per-scenario, per-step Python loop (fixed-step RK4, ZOH, Euler memory)."""
    n_steps = _check_grid(t_final, dt)
    window = min(5.0, float(t_final)) if window is None else window
    mdl = _Model(model)
    out = []
    for i in range(sc["q0"].shape[0]):
        s1 = _scenario(sc, i)
        plant = _Model(s1["robot"])
        q, qd = s1["q0"].copy(), s1["qd0"].copy()
        smftc = ctrl["kind"] == "smftc"
        mem = (np.array(ctrl["v0"], float), np.array(ctrl["lam_hat0"], float)) if smftc else None
        acc = _Metrics(s1, (), t_final, dt, window, lam_band, bounds)
        for k in range(n_steps):
            t = k * dt
            ref = _ref1(s1, t)
            tau, mdot, _ = control_law(ctrl, mdl, t, q, qd, ref, mem)
            lam_t = [fault_gains(s1, t + h) for h in (0.0, 0.5 * dt, dt)]
            f = lambda x, w, L: (w, plant.acc(x, w, L * tau))
            k1q, k1w = f(q, qd, lam_t[0])
            k2q, k2w = f(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1w, lam_t[1])
            k3q, k3w = f(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2w, lam_t[1])
            k4q, k4w = f(q + dt * k3q, qd + dt * k3w, lam_t[2])
            q_new = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            qd_new = qd + dt / 6 * (k1w + 2 * k2w + 2 * k3w + k4w)
            if smftc:
                v_new = mem[0] + dt * mdot[0]
                lam_new = mem[1] + dt * mdot[1]
                if ctrl.get("lam_bounds") is not None:
                    lam_new = np.clip(lam_new, *ctrl["lam_bounds"])
                mem_new = (v_new, lam_new)
                flat = np.concatenate(mem_new)
            else:
                mem_new, flat = None, np.zeros(1)
            keep = acc.update(k, t, q[1:] - ref[0], tau, lam_t[0],
                              mem[1] if smftc else np.ones(2), plant.momentum(q, qd),
                              (q_new, qd_new, flat))
            if keep:
                q, qd, mem = q_new, qd_new, mem_new
        out.append(acc.finish())
    return {k: np.stack([o[k] for o in out]) for k in out[0]}


# --------------------------------------------------------------------------------------
# (c) scipy.integrate.solve_ivp, law evaluated continuously inside the right-hand side
# --------------------------------------------------------------------------------------

class _Timeout(Exception):
    pass


def solve_ivp_scenario(sc: dict, i: int, ctrl: dict, model: dict, *, t_final=30.0,
                       method="RK45", rtol=1e-6, atol=1e-8, time_cap=20.0, dt_metrics=1e-3,
                       max_step=np.inf) -> dict:
    """Continuous-time closed loop of scenario ``i`` with scipy's adaptive ``solve_ivp``.

    State: q, qd and (SMFTC) v, lam_hat; lam_hat's projection onto lam_bounds is applied
    as a clipped state inside the law and a zero derivative pushing outwards. Stops with
    ``capped`` = True when ``time_cap`` [s] of wall time is spent. Returns wall_s, nfev,
    t_reached [s], success, capped, message and rms_error over [0, t_reached] sampled
    every ``dt_metrics`` from the dense output.
    """
    from scipy.integrate import solve_ivp

    s1 = _scenario(sc, i)
    plant, mdl = _Model(s1["robot"]), _Model(model)
    smftc = ctrl["kind"] == "smftc"
    bnds = ctrl.get("lam_bounds") if smftc else None
    state = {"nfev": 0, "t_max": 0.0}
    t_start = time.perf_counter()

    def rhs(t, y):
        state["nfev"] += 1
        state["t_max"] = max(state["t_max"], t)
        if (state["nfev"] & 255) == 0 and time.perf_counter() - t_start > time_cap:
            raise _Timeout
        q, qd = y[0:3], y[3:6]
        mem = None
        if smftc:
            lam_hat = y[8:10] if bnds is None else np.clip(y[8:10], *bnds)
            mem = (y[6:8], lam_hat)
        tau, mdot, _ = control_law(ctrl, mdl, t, q, qd, _ref1(s1, t), mem)
        qdd = plant.acc(q, qd, fault_gains(s1, t) * tau)
        if not smftc:
            return np.concatenate([qd, qdd])
        lam_dot = mdot[1]
        if bnds is not None:
            lam_dot = np.where((y[8:10] >= bnds[1]) & (lam_dot > 0) | (y[8:10] <= bnds[0]) & (lam_dot < 0),
                               0.0, lam_dot)
        return np.concatenate([qd, qdd, mdot[0], lam_dot])

    y0 = [s1["q0"], s1["qd0"]]
    if smftc:
        y0 += [np.asarray(ctrl["v0"], float), np.asarray(ctrl["lam_hat0"], float)]
    y0 = np.concatenate(y0)
    capped, sol, msg = False, None, ""
    try:
        sol = solve_ivp(rhs, (0.0, t_final), y0, method=method, rtol=rtol, atol=atol,
                        dense_output=True, max_step=max_step)
        msg = sol.message
    except _Timeout:
        capped, msg = True, f"stopped at the {time_cap:g} s wall-time cap"
    wall = time.perf_counter() - t_start
    t_reached = float(sol.t[-1]) if sol is not None else state["t_max"]
    rms = np.full(2, np.nan)
    if sol is not None and sol.sol is not None and t_reached > dt_metrics:
        tt = np.arange(0.0, t_reached, dt_metrics)
        y = sol.sol(tt)
        rq = np.stack([_ref1(s1, t)[0] for t in tt], -1)
        rms = np.sqrt(np.mean((y[1:3] - rq) ** 2, axis=1))
    return {"wall_s": wall, "nfev": state["nfev"], "t_reached": t_reached,
            "success": bool(sol is not None and sol.success), "capped": capped,
            "message": str(msg), "rms_error": rms, "method": method}
