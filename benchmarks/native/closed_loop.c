/*
 * Native (C99) reference of the spacejax closed loop: a free-floating base with two
 * actuated joints, under the SMFTC of eqs. (16)-(20) or the CTC of eq. (37), with the
 * actuator fault Lambda(t) of eq. (14).
 *
 * It is a port of the independent NumPy reference benchmarks/baselines.py
 * (rollout_vectorised, plant_acc, smftc_vec, ctc_vec, _Metrics, fault_gains, reference),
 * written from the model and NOT from spacejax's JAX code:
 *
 *   - inertia from the kinetic energy in absolute link angles, D = L^T M L with
 *     M_jk = G_jk cos(phi_j - phi_k) (link_gram / mass below);
 *   - H(q, qd) qd in Christoffel form, computed in absolute rates (coriolis);
 *   - Dbar = D_rr - D_r0 D_00^-1 D_0r (eq. 12) and the Christoffel vector of Dbar with
 *     dDbar/dtheta_k by the quotient rule (dbar, dbar_partial) for SMFTC;
 *   - libm sin / cos / tanh / sqrt.
 *
 * Discretisation (identical to baselines.rollout_vectorised and to spacejax.simulate):
 * the controller samples every dt at t_k = k dt (zero-order hold over the step), its
 * memory (v, lam_hat) advances by forward Euler (lam_hat projected onto [lo, hi] when
 * bounds are given), the plant takes one classical RK4 step per dt with Lambda evaluated
 * at the stage times t, t + dt/2, t + dt, and the metrics are the left-point sums of
 * baselines._Metrics with freeze-on-divergence. The arithmetic is transcribed in the
 * same operation order as the NumPy code; compile WITHOUT -ffast-math and with
 * -ffp-contract=off (benchmarks/native.py does) so that the float64 results agree with
 * NumPy to a few ulps per step (the only other difference is libm's vs NumPy's sin/cos).
 *
 * Precision: REAL is double by default; compile with -DCL_FLOAT for a float variant
 * (everything in float, libm's sinf/cosf/...). The exported names carry the suffix
 * _f64 or _f32.
 *
 * Exported functions
 * ------------------
 *   int rollout_f64(const double *scen, int n, const double *ctrl, const double *model,
 *                   double t_final, double dt, int n_steps, const double *opts,
 *                   int n_threads, double *metrics_out);
 *   int cl_layout_f64(int *out);       out[0..4] = CL_NS, CL_NC, CL_NM, CL_NO, sizeof(REAL)
 * (and the same with _f32 and float for -DCL_FLOAT).
 *
 * rollout returns 0 on success, -1 on a bad argument (NULL pointer, n < 0, n_steps < 1,
 * dt <= 0, unknown controller kind / sign); n_threads < 1 is taken as 1 and
 * n_threads > n as n. The caller checks that t_final == n_steps * dt.
 *
 * Flat layouts (all row-major, REAL)
 * ----------------------------------
 * scen: (n, CL_NS = 31), one row per scenario:
 *     [ 0..10] plant robot  m0 m1 m2 J0 J1 J2 l0 l1 l2 a1 a2   (baselines.ROBOT_FIELDS)
 *     [11,12] t_fault (joint 1, 2)   [13,14] lam     [15,16] ramp   (ramp <= 0: step)
 *     [17,18] amplitude   [19,20] omega   [21,22] phase   [23,24] offset  (reference)
 *     [25..27] q0 (base, joint 1, joint 2)   [28..30] qd0
 * ctrl: (CL_NC = 19,)
 *     [0] kind: 0 = SMFTC, 1 = CTC
 *     SMFTC: [1] k11 [2] k12 [3] k21 [4] k22 [5] alpha [6] Gamma [7] eps
 *            [8,9] v0  [10,11] lam_hat0  [12] has_bounds (0/1) [13] lo [14] hi
 *            [15] sign: 0 = hard (also spacejax's "ste" forward), 1 = tanh, 2 = sat
 *            [16] sign_width
 *     CTC:   [17] kp [18] kv
 *     (unused entries are ignored)
 * model: (11,) the controller's robot model, same order as scen[0..10].
 * opts: (CL_NO = 5,) [0] window (metrics' last window, baselines: min(5, t_final))
 *     [1] lam_band  [2] e_max [rad]  [3] qd_max [rad/s]  [4] tau_max [N m]
 * metrics_out: (n, CL_NM = 27), one row per scenario, in baselines.METRIC_FIELDS order;
 *     per-joint metrics take two columns (joint 1, joint 2):
 *     [ 0, 1] rms_error        [ 2, 3] rms_error_post   [ 4, 5] rms_error_last
 *     [ 6, 7] max_error        [ 8, 9] max_error_post   [10,11] itae
 *     [12,13] itae_post        [14,15] max_tau          [16,17] control_effort
 *     [18,19] chattering       [20,21] lam_error_last   [22,23] lam_settling_time
 *     [24] max_momentum  [25] status (0 ok, 1 non-finite, 2 out of bounds)  [26] t_fail
 *
 * Parallelism: scenarios are independent; n_threads POSIX threads (the caller's thread
 * is one of them) take scenarios one at a time from a shared counter. Each scenario is
 * integrated by one thread in a fixed order, so the results do not depend on n_threads.
 * Without pthreads (-DCL_NO_THREADS, or _WIN32) the loop runs serially.
 */

#include "closed_loop_common.h" /* REAL, layouts, model, gains, metrics, threads */

#ifdef CL_FLOAT
#define SIN sinf
#define COS cosf
#define TANH_LIBM tanhf
#else
#define SIN sin
#define COS cos
#define TANH_LIBM tanh
#endif

/* glibc's tanh (unlike its sin/cos) has no VEX-encoded variant: called from code built
 * with -march=native (AVX / AVX-512) it ran 2-3x slower than the whole rest of an SMFTC
 * step (SSE/AVX transition penalty; measured on a Xeon with AVX-512, glibc 2.36, gcc 12).
 * Clearing the upper register halves before the call removes the penalty; it does not
 * change the result. Define CL_NO_VZEROUPPER to call libm directly. */
#if defined(__AVX__) && (defined(__x86_64__) || defined(__i386__)) && !defined(CL_NO_VZEROUPPER)
#include <immintrin.h>
static REAL tanh_clean(REAL x) {
    _mm256_zeroupper();
    return TANH_LIBM(x);
}
#define TANH tanh_clean
#else
#define TANH TANH_LIBM
#endif

/* np.clip(x, lo, hi) with NaN passed through. */
static REAL clip(REAL x, REAL lo, REAL hi) {
    return x < lo ? lo : (x > hi ? hi : x);
}

/* np.sign: -1, 0, 1, NaN for NaN. */
static REAL sgn(REAL x) {
    if (x > 0) return R(1.0);
    if (x < 0) return R(-1.0);
    return x == 0 ? R(0.0) : x;
}

static int all_finite(const REAL *x, int n) {
    for (int i = 0; i < n; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

/* ------------------------------------------------------------------------------------
 * model
 * ---------------------------------------------------------------------------------- */

static Trig trig(REAL q1, REAL q2) {
    Trig t;
    t.s1 = SIN(q1); t.c1 = COS(q1); t.s2 = SIN(q2); t.c2 = COS(q2);
    t.c12 = COS(q1 + q2); t.s12 = SIN(q1 + q2);
    return t;
}

/* dD/dtheta1, dD/dtheta2 (same order as mass). */
static void mass_partials(const REAL G[6], REAL s1, REAL s2, REAL s12, REAL d1[6], REAL d2[6]) {
    const REAL a01 = -G[3] * s1, a02 = -G[4] * s12, b12 = -G[5] * s2;
    const REAL z = R(0.0) * s1;
    d1[0] = 2 * (a01 + a02); d1[1] = a01 + a02; d1[2] = a02; d1[3] = z; d1[4] = z; d1[5] = z;
    d2[0] = 2 * (a02 + b12); d2[1] = a02 + 2 * b12; d2[2] = a02 + b12; d2[3] = 2 * b12;
    d2[4] = b12; d2[5] = z;
}

/* Dbar (eq. 12): (B11, B12, B22). */
static void dbar(const REAL D[6], REAL b[3]) {
    b[0] = D[3] - D[1] * D[1] / D[0];
    b[1] = D[4] - D[1] * D[2] / D[0];
    b[2] = D[5] - D[2] * D[2] / D[0];
}

static REAL quot(REAL d00, REAL e00, REAL di, REAL dj, REAL ei, REAL ej) {
    return (ei * dj + di * ej) / d00 - di * dj * e00 / (d00 * d00);
}

/* dDbar/dtheta_k by the quotient rule, from D and dD/dtheta_k. */
static void dbar_partial(const REAL D[6], const REAL e[6], REAL out[3]) {
    const REAL d00 = D[0], d01 = D[1], d02 = D[2];
    out[0] = e[3] - quot(d00, e[0], d01, d01, e[1], e[1]);
    out[1] = e[4] - quot(d00, e[0], d01, d02, e[1], e[2]);
    out[2] = e[5] - quot(d00, e[0], d02, d02, e[2], e[2]);
}

/* qdd of D qdd + H qd = [0, u], eliminating the unactuated base row. */
static void plant_acc(const REAL G[6], const REAL q[3], const REAL qd[3], REAL u0, REAL u1,
                      REAL a[3]) {
    const Trig tr = trig(q[1], q[2]);
    REAL D[6], h[3], b[3];
    mass(G, tr.c1, tr.c2, tr.c12, D);
    coriolis(G, tr.s1, tr.s2, tr.s12, qd, h);
    dbar(D, b);
    const REAL d00 = D[0], d01 = D[1], d02 = D[2];
    const REAL r1 = u0 - h[1] + d01 * h[0] / d00;
    const REAL r2 = u1 - h[2] + d02 * h[0] / d00;
    const REAL det = b[0] * b[2] - b[1] * b[1];
    a[1] = (b[2] * r1 - b[1] * r2) / det;
    a[2] = (b[0] * r2 - b[1] * r1) / det;
    a[0] = -(h[0] + d01 * a[1] + d02 * a[2]) / d00;
}

/* Angular momentum D[0, :] qd. */
static REAL momentum(const REAL G[6], const REAL q[3], const REAL qd[3]) {
    REAL D[6];
    mass(G, COS(q[1]), COS(q[2]), COS(q[1] + q[2]), D);
    return D[0] * qd[0] + D[1] * qd[1] + D[2] * qd[2];
}

/* Lambda(t) of one joint: a step (ramp <= 0) or a linear ramp from 1 to lam. */
static REAL fault_gain(REAL t, REAL tf, REAL lam, REAL ramp) {
    REAL frac;
    if (ramp <= 0)
        frac = t >= tf ? R(1.0) : R(0.0);
    else
        frac = clip((t - tf) / ramp, R(0.0), R(1.0));
    return R(1.0) - (R(1.0) - lam) * frac;
}

/* ------------------------------------------------------------------------------------
 * control laws (on the controller's model G = Gm)
 * ---------------------------------------------------------------------------------- */

typedef struct {
    int kind, sign, has_bounds;
    Gains k;
    REAL lo, hi, width;
} Ctrl;

/* Eqs. (16)-(20) sampled: tau, v_next, lam_hat_next. */
static void smftc_step(const Ctrl *c, const REAL Gm[6], const REAL q[3], const REAL qd[3],
                       const REAL rq[2], const REAL rqd[2], const REAL rqdd[2],
                       const REAL v[2], const REAL lh[2], REAL dt,
                       REAL tau[2], REAL vn[2], REAL ln[2]) {
    const Trig tr = trig(q[1], q[2]);
    REAL D[6], b[3], dD1[6], dD2[6], B1[3], B2[3];
    mass(Gm, tr.c1, tr.c2, tr.c12, D);
    dbar(D, b);
    mass_partials(Gm, tr.s1, tr.s2, tr.s12, dD1, dD2);
    dbar_partial(D, dD1, B1);
    dbar_partial(D, dD2, B2);
    const REAL w1 = qd[1], w2 = qd[2];
    REAL hq[2];
    dbar_christoffel(B1, B2, w1, w2, hq);
    const REAL eps = c->k.eps;
    REAL ed[2], S[2], sg[2], a[2];
    ed[0] = w1 - rqd[0];
    ed[1] = w2 - rqd[1];
    S[0] = ed[0] + eps * (q[1] - rq[0]);
    S[1] = ed[1] + eps * (q[2] - rq[1]);
    for (int i = 0; i < 2; i++) {
        if (c->sign == 0) sg[i] = sgn(S[i]);
        else if (c->sign == 1) sg[i] = TANH(S[i] / c->width);
        else sg[i] = clip(S[i] / c->width, R(-1.0), R(1.0));
    }
    /* eq. (18): tau = Lam_hat^-1 Dbar (-k1 sqrt|S| sgn S + v + Dbar^-1 Hbar qd_r + qdd_d - eps ed) */
    for (int i = 0; i < 2; i++)
        a[i] = -c->k.k1[i] * SQRT(FABS(S[i])) * sg[i] + v[i] + rqdd[i] - eps * ed[i];
    tau[0] = (b[0] * a[0] + b[1] * a[1] + hq[0]) / lh[0];
    tau[1] = (b[1] * a[0] + b[2] * a[1] + hq[1]) / lh[1];
    for (int i = 0; i < 2; i++)
        vn[i] = v[i] - R(0.5) * dt * c->k.k2[i] * sg[i]; /* eq. (19) */
    const REAL det = b[0] * b[2] - b[1] * b[1];
    const REAL r0 = (b[2] * sg[0] - b[1] * sg[1]) / det; /* Dbar^-T sgn S */
    const REAL r1 = (b[0] * sg[1] - b[1] * sg[0]) / det;
    ln[0] = lh[0] + dt * c->k.gain * r0 * tau[0]; /* eq. (20), diagonal */
    ln[1] = lh[1] + dt * c->k.gain * r1 * tau[1];
    if (c->has_bounds) {
        ln[0] = clip(ln[0], c->lo, c->hi);
        ln[1] = clip(ln[1], c->lo, c->hi);
    }
}

/* Eq. (37): tau = Dbar (qdd_d - kv ed - kp e) + Cbar. */
static void ctc_step(const Ctrl *c, const REAL Gm[6], const REAL q[3], const REAL qd[3],
                     const REAL rq[2], const REAL rqd[2], const REAL rqdd[2], REAL tau[2]) {
    const Trig tr = trig(q[1], q[2]);
    REAL D[6], b[3], h[3], a[2];
    mass(Gm, tr.c1, tr.c2, tr.c12, D);
    dbar(D, b);
    coriolis(Gm, tr.s1, tr.s2, tr.s12, qd, h);
    const REAL cb1 = h[1] - D[1] * h[0] / D[0]; /* eq. (12) */
    const REAL cb2 = h[2] - D[2] * h[0] / D[0];
    for (int i = 0; i < 2; i++)
        a[i] = rqdd[i] - c->k.kv * (qd[i + 1] - rqd[i]) - c->k.kp * (q[i + 1] - rq[i]);
    tau[0] = b[0] * a[0] + b[1] * a[1] + cb1;
    tau[1] = b[1] * a[0] + b[2] * a[1] + cb2;
}

/* ------------------------------------------------------------------------------------
 * one scenario: closed loop + metrics (baselines._Metrics, freeze-on-divergence)
 * ---------------------------------------------------------------------------------- */

typedef struct {
    const REAL *scen, *opts;
    const Ctrl *ctrl;
    REAL Gm[6], t_final, dt;
    int n_steps;
    REAL *out;
    Queue q; /* over the scenarios */
} Job;

static void run_one(const Job *job, const REAL *s, REAL *out) {
    const Ctrl *c = job->ctrl;
    const REAL dt = job->dt, T = job->t_final;
    const int n_steps = job->n_steps, smftc = c->kind == 0;
    const REAL e_max = job->opts[O_EMAX], qd_max = job->opts[O_QDMAX];
    const REAL tau_max = job->opts[O_TAUMAX], lam_band = job->opts[O_LAMBAND];
    const REAL t_last = T - job->opts[O_WINDOW];
    const REAL *tf = s + S_TFAULT, *lam = s + S_LAM, *ramp = s + S_RAMP;
    const REAL *A = s + S_AMP, *om = s + S_OMEGA, *ph = s + S_PHASE, *off = s + S_OFFSET;
    REAL Gp[6];
    link_gram(s + S_ROBOT, Gp);

    Acc m = {{0}}; /* the metric accumulators, all zero but: */
    REAL t_post = R(INFINITY);
    for (int i = 0; i < 2; i++) {
        m.faulty[i] = lam[i] < 1;
        m.tf[i] = tf[i];
        m.last_out[i] = R(-INFINITY);
        if (m.faulty[i]) t_post = t_post < tf[i] ? t_post : tf[i];
    }
    if (!m.faulty[0] && !m.faulty[1]) t_post = R(0.0);
    m.t_post = t_post;
    m.t_fail = R(INFINITY);
    m.status = ST_OK;
    REAL tau_prev[2] = {0, 0};

    REAL q[3], qd[3], v[2] = {0, 0}, lh[2] = {1, 1};
    for (int i = 0; i < 3; i++) { q[i] = s[S_Q0 + i]; qd[i] = s[S_QD0 + i]; }
    if (smftc)
        for (int i = 0; i < 2; i++) { v[i] = c->k.v0[i]; lh[i] = c->k.lh0[i]; }

    const REAL half = R(0.5) * dt, sixth = dt / 6;
    for (int k = 0; k < n_steps; k++) {
        const REAL t = (REAL)k * dt;
        REAL rq[2], rqd[2], rqdd[2], tau[2], vn[2] = {0, 0}, ln[2] = {0, 0};
        for (int i = 0; i < 2; i++) {
            const REAL arg = om[i] * t + ph[i];
            const REAL sn = SIN(arg), cs = COS(arg);
            rq[i] = off[i] + A[i] * sn;
            rqd[i] = A[i] * om[i] * cs;
            rqdd[i] = -A[i] * om[i] * om[i] * sn;
        }
        if (smftc)
            smftc_step(c, job->Gm, q, qd, rq, rqd, rqdd, v, lh, dt, tau, vn, ln);
        else
            ctc_step(c, job->Gm, q, qd, rq, rqd, rqdd, tau);
        REAL L[3][2];
        const REAL th[3] = {t + R(0.0), t + half, t + dt};
        for (int j = 0; j < 3; j++)
            for (int i = 0; i < 2; i++) L[j][i] = fault_gain(th[j], tf[i], lam[i], ramp[i]);

        /* classical RK4, tau held, Lambda at the stage times */
        REAL k1w[3], k2w[3], k3w[3], k4w[3], k2q[3], k3q[3], k4q[3], x[3], w[3];
        plant_acc(Gp, q, qd, L[0][0] * tau[0], L[0][1] * tau[1], k1w);
        for (int i = 0; i < 3; i++) { x[i] = q[i] + half * qd[i]; w[i] = qd[i] + half * k1w[i]; }
        for (int i = 0; i < 3; i++) k2q[i] = w[i];
        plant_acc(Gp, x, w, L[1][0] * tau[0], L[1][1] * tau[1], k2w);
        for (int i = 0; i < 3; i++) { x[i] = q[i] + half * k2q[i]; w[i] = qd[i] + half * k2w[i]; }
        for (int i = 0; i < 3; i++) k3q[i] = w[i];
        plant_acc(Gp, x, w, L[1][0] * tau[0], L[1][1] * tau[1], k3w);
        for (int i = 0; i < 3; i++) { x[i] = q[i] + dt * k3q[i]; w[i] = qd[i] + dt * k3w[i]; }
        for (int i = 0; i < 3; i++) k4q[i] = w[i];
        plant_acc(Gp, x, w, L[2][0] * tau[0], L[2][1] * tau[1], k4w);
        REAL q_new[3], qd_new[3];
        for (int i = 0; i < 3; i++) {
            q_new[i] = q[i] + sixth * (qd[i] + 2 * k2q[i] + 2 * k3q[i] + k4q[i]);
            qd_new[i] = qd[i] + sixth * (k1w[i] + 2 * k2w[i] + 2 * k3w[i] + k4w[i]);
        }

        /* metrics at the left point (state q, qd at t; tau held over [t, t + dt)) */
        const REAL e[2] = {q[1] - rq[0], q[2] - rq[1]};
        const REAL mem[4] = {vn[0], vn[1], ln[0], ln[1]};
        const int finite = all_finite(q_new, 3) && all_finite(qd_new, 3) && all_finite(tau, 2)
                           && (!smftc || all_finite(mem, 4));
        int in_b = 1;
        for (int i = 0; i < 2; i++) in_b = in_b && FABS(e[i]) <= e_max;
        for (int i = 0; i < 3; i++) in_b = in_b && FABS(qd_new[i]) <= qd_max;
        for (int i = 0; i < 2; i++) in_b = in_b && FABS(tau[i]) <= tau_max;
        const int fail = !(finite && in_b);
        if (fail) {
            m.status = finite ? ST_BOUND : ST_NONFINITE;
            m.t_fail = t;
        }
        const int post = t >= t_post, last = t >= t_last;
        const REAL lam_used[2] = {smftc ? lh[0] : R(1.0), smftc ? lh[1] : R(1.0)};
        for (int i = 0; i < 2; i++) {
            const REAL e2 = e[i] * e[i], ae = FABS(e[i]);
            m.sse[i] += dt * e2;
            m.sse_post[i] += (post ? dt : R(0.0)) * e2;
            if (last) m.sse_last[i] += dt * e2;
            m.max_e[i] = nmax(m.max_e[i], ae);
            m.max_e_post[i] = nmax(m.max_e_post[i], post ? ae : R(0.0));
            m.itae[i] += dt * t * ae;
            m.itae_post[i] += (post ? dt * (t - t_post) : R(0.0)) * ae;
            m.max_tau[i] = nmax(m.max_tau[i], FABS(tau[i]));
            m.effort[i] += dt * (tau[i] * tau[i]);
            if (k > 0) m.tv[i] += FABS(tau[i] - tau_prev[i]);
            tau_prev[i] = tau[i];
            const REAL lerr = FABS(lam_used[i] - L[0][i]);
            if (last) m.lam_err[i] += dt * lerr;
            if (lerr > lam_band && t >= tf[i] && m.faulty[i]) m.last_out[i] = t;
        }
        m.max_mom = nmax(m.max_mom, FABS(momentum(Gp, q, qd)));
        /* after a failure nothing accumulates any more (the state is frozen): stop */
        if (fail) break;
        for (int i = 0; i < 3; i++) { q[i] = q_new[i]; qd[i] = qd_new[i]; }
        if (smftc)
            for (int i = 0; i < 2; i++) { v[i] = vn[i]; lh[i] = ln[i]; }
    }

    finish_metrics(&m, T, dt, t_last, out);
}

/* ------------------------------------------------------------------------------------
 * batch driver
 * ---------------------------------------------------------------------------------- */

static void *worker(void *arg) {
    Job *job = (Job *)arg;
    for (int i = queue_take(&job->q); i >= 0; i = queue_take(&job->q))
        run_one(job, job->scen + (size_t)i * CL_NS, job->out + (size_t)i * CL_NM);
    return NULL;
}

CL_EXPORT int CL_NAME(cl_layout)(int *out) {
    if (!out) return -1;
    out[0] = CL_NS; out[1] = CL_NC; out[2] = CL_NM; out[3] = CL_NO; out[4] = (int)sizeof(REAL);
    return 0;
}

CL_EXPORT int CL_NAME(rollout)(const REAL *scen, int n, const REAL *ctrl, const REAL *model,
                               REAL t_final, REAL dt, int n_steps, const REAL *opts,
                               int n_threads, REAL *metrics_out) {
    if (n < 0 || n_steps < 1 || !(dt > 0) || !ctrl || !model || !opts) return -1;
    if (n > 0 && (!scen || !metrics_out)) return -1;
    Ctrl c;
    c.kind = (int)ctrl[C_KIND];
    if (c.kind != 0 && c.kind != 1) return -1;
    read_gains(ctrl, &c.k);
    c.has_bounds = ctrl[C_HASB] != 0;
    c.lo = ctrl[C_LO]; c.hi = ctrl[C_HI];
    c.sign = (int)ctrl[C_SIGN];
    if (c.kind == 0 && (c.sign < 0 || c.sign > 2)) return -1;
    c.width = ctrl[C_SIGNW];
    if (n == 0) return 0;

    Job job;
    job.scen = scen; job.opts = opts; job.ctrl = &c;
    link_gram(model, job.Gm);
    job.t_final = t_final; job.dt = dt; job.n_steps = n_steps;
    job.out = metrics_out; job.q.n = n;
    run_threads(worker, &job, &job.q, n_threads);
    return 0;
}
