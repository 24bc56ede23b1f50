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

#include <math.h>
#include <stddef.h>

#if defined(_WIN32) && !defined(CL_NO_THREADS)
#define CL_NO_THREADS 1
#endif
#ifndef CL_NO_THREADS
#include <pthread.h>
#endif

#ifdef CL_FLOAT
typedef float REAL;
#define SIN sinf
#define COS cosf
#define SQRT sqrtf
#define TANH_LIBM tanhf
#define FABS fabsf
#define CL_NAME(x) x##_f32
#else
typedef double REAL;
#define SIN sin
#define COS cos
#define SQRT sqrt
#define TANH_LIBM tanh
#define FABS fabs
#define CL_NAME(x) x##_f64
#endif

#define R(x) ((REAL)(x))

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

#if defined(__GNUC__)
#define CL_EXPORT __attribute__((visibility("default")))
#elif defined(_WIN32)
#define CL_EXPORT __declspec(dllexport)
#else
#define CL_EXPORT
#endif

enum { CL_NS = 31, CL_NC = 19, CL_NM = 27, CL_NO = 5 };
enum { S_ROBOT = 0, S_TFAULT = 11, S_LAM = 13, S_RAMP = 15, S_AMP = 17, S_OMEGA = 19,
       S_PHASE = 21, S_OFFSET = 23, S_Q0 = 25, S_QD0 = 28 };
enum { C_KIND = 0, C_K11, C_K12, C_K21, C_K22, C_ALPHA, C_GAMMA, C_EPS, C_V0, C_V0b,
       C_LH0, C_LH0b, C_HASB, C_LO, C_HI, C_SIGN, C_SIGNW, C_KP, C_KV };
enum { O_WINDOW = 0, O_LAMBAND, O_EMAX, O_QDMAX, O_TAUMAX };
enum { M_RMS = 0, M_RMS_POST = 2, M_RMS_LAST = 4, M_MAXE = 6, M_MAXE_POST = 8, M_ITAE = 10,
       M_ITAE_POST = 12, M_MAXTAU = 14, M_EFFORT = 16, M_CHAT = 18, M_LAMERR = 20,
       M_SETTLE = 22, M_MAXMOM = 24, M_STATUS = 25, M_TFAIL = 26 };
enum { ST_OK = 0, ST_NONFINITE = 1, ST_BOUND = 2 };

/* NumPy's np.maximum: NaN if either argument is NaN. */
static REAL nmax(REAL a, REAL b) {
    if (a != a) return a;
    if (b != b) return b;
    return a > b ? a : b;
}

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

/* G_jk = sum_i m_i c_ij c_ik + J_j delta_jk (eq. 3 with zero linear momentum);
 * G = (G00, G11, G22, G01, G02, G12). p: m0 m1 m2 J0 J1 J2 l0 l1 l2 a1 a2. */
static void link_gram(const REAL *p, REAL G[6]) {
    const REAL m0 = p[0], m1 = p[1], m2 = p[2], J0 = p[3], J1 = p[4], J2 = p[5];
    const REAL l0 = p[6], l1 = p[7], a1 = p[9], a2 = p[10];
    const REAL M = m0 + m1 + m2;
    const REAL n0 = -(m1 + m2) * l0 / M;
    const REAL n1 = -(m1 * a1 + m2 * l1) / M;
    const REAL n2 = -m2 * a2 / M;
    const REAL c[3][3] = {{n0, n1, n2}, {n0 + l0, n1 + a1, n2}, {n0 + l0, n1 + l1, n2 + a2}};
    const REAL m[3] = {m0, m1, m2};
#define CL_G(j, k) (m[0] * c[0][j] * c[0][k] + m[1] * c[1][j] * c[1][k] + m[2] * c[2][j] * c[2][k])
    G[0] = CL_G(0, 0) + J0;
    G[1] = CL_G(1, 1) + J1;
    G[2] = CL_G(2, 2) + J2;
    G[3] = CL_G(0, 1);
    G[4] = CL_G(0, 2);
    G[5] = CL_G(1, 2);
#undef CL_G
}

typedef struct { REAL c1, s1, c2, s2, c12, s12; } Trig;

static Trig trig(REAL q1, REAL q2) {
    Trig t;
    t.s1 = SIN(q1); t.c1 = COS(q1); t.s2 = SIN(q2); t.c2 = COS(q2);
    t.c12 = COS(q1 + q2); t.s12 = SIN(q1 + q2);
    return t;
}

/* Upper triangle of D = L^T M L: (D00, D01, D02, D11, D12, D22). */
static void mass(const REAL G[6], REAL c1, REAL c2, REAL c12, REAL D[6]) {
    const REAL g00 = G[0], g11 = G[1], g22 = G[2];
    const REAL m01 = G[3] * c1, m02 = G[4] * c12, m12 = G[5] * c2;
    D[5] = g22;
    D[4] = m12 + g22;
    D[3] = g11 + 2 * m12 + g22;
    D[2] = m02 + m12 + g22;
    D[1] = m01 + m02 + g11 + 2 * m12 + g22;
    D[0] = g00 + g11 + g22 + 2 * (m01 + m02 + m12);
}

/* dD/dtheta1, dD/dtheta2 (same order as mass). */
static void mass_partials(const REAL G[6], REAL s1, REAL s2, REAL s12, REAL d1[6], REAL d2[6]) {
    const REAL a01 = -G[3] * s1, a02 = -G[4] * s12, b12 = -G[5] * s2;
    const REAL z = R(0.0) * s1;
    d1[0] = 2 * (a01 + a02); d1[1] = a01 + a02; d1[2] = a02; d1[3] = z; d1[4] = z; d1[5] = z;
    d2[0] = 2 * (a02 + b12); d2[1] = a02 + 2 * b12; d2[2] = a02 + b12; d2[3] = 2 * b12;
    d2[4] = b12; d2[5] = z;
}

/* H(q, qd) qd = Ddot qd - 1/2 [qd^T dD/dq_i qd]_i, in absolute rates phid = L qd. */
static void coriolis(const REAL G[6], REAL s1, REAL s2, REAL s12, const REAL qd[3], REAL h[3]) {
    const REAL g01 = G[3], g02 = G[4], g12 = G[5];
    const REAL w1 = qd[1], w2 = qd[2];
    const REAL p0 = qd[0], p1 = qd[0] + w1, p2 = qd[0] + w1 + w2;
    const REAL md01 = -g01 * s1 * w1;
    const REAL md02 = -g02 * s12 * (w1 + w2);
    const REAL md12 = -g12 * s2 * w2;
    const REAL y0 = md01 * p1 + md02 * p2;
    const REAL y1 = md01 * p0 + md12 * p2;
    const REAL y2 = md02 * p0 + md12 * p1;
    const REAL quad1 = -2 * (g01 * s1 * p0 * p1 + g02 * s12 * p0 * p2);
    const REAL quad2 = -2 * (g12 * s2 * p1 * p2 + g02 * s12 * p0 * p2);
    h[0] = y0 + y1 + y2;
    h[1] = y1 + y2 - R(0.5) * quad1;
    h[2] = y2 - R(0.5) * quad2;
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
    REAL k1[2], k2[2], gain, eps, v0[2], lh0[2], lo, hi, width, kp, kv;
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
    /* Christoffel vector of Dbar: Bdot w - 1/2 [w^T dB/dth_i w] */
    const REAL bd11 = B1[0] * w1 + B2[0] * w2;
    const REAL bd12 = B1[1] * w1 + B2[1] * w2;
    const REAL bd22 = B1[2] * w1 + B2[2] * w2;
    const REAL quadB1 = B1[0] * w1 * w1 + 2 * B1[1] * w1 * w2 + B1[2] * w2 * w2;
    const REAL quadB2 = B2[0] * w1 * w1 + 2 * B2[1] * w1 * w2 + B2[2] * w2 * w2;
    const REAL hq1 = bd11 * w1 + bd12 * w2 - R(0.5) * quadB1;
    const REAL hq2 = bd12 * w1 + bd22 * w2 - R(0.5) * quadB2;
    const REAL eps = c->eps;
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
        a[i] = -c->k1[i] * SQRT(FABS(S[i])) * sg[i] + v[i] + rqdd[i] - eps * ed[i];
    tau[0] = (b[0] * a[0] + b[1] * a[1] + hq1) / lh[0];
    tau[1] = (b[1] * a[0] + b[2] * a[1] + hq2) / lh[1];
    for (int i = 0; i < 2; i++)
        vn[i] = v[i] - R(0.5) * dt * c->k2[i] * sg[i]; /* eq. (19) */
    const REAL det = b[0] * b[2] - b[1] * b[1];
    const REAL r0 = (b[2] * sg[0] - b[1] * sg[1]) / det; /* Dbar^-T sgn S */
    const REAL r1 = (b[0] * sg[1] - b[1] * sg[0]) / det;
    ln[0] = lh[0] + dt * c->gain * r0 * tau[0]; /* eq. (20), diagonal */
    ln[1] = lh[1] + dt * c->gain * r1 * tau[1];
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
        a[i] = rqdd[i] - c->kv * (qd[i + 1] - rqd[i]) - c->kp * (q[i + 1] - rq[i]);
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
    int n, n_steps;
    REAL *out;
#ifndef CL_NO_THREADS
    pthread_mutex_t lock;
#endif
    int next;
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

    int faulty[2];
    REAL t_post = R(INFINITY);
    for (int i = 0; i < 2; i++) {
        faulty[i] = lam[i] < 1;
        if (faulty[i]) t_post = t_post < tf[i] ? t_post : tf[i];
    }
    if (!faulty[0] && !faulty[1]) t_post = R(0.0);

    REAL sse[2] = {0, 0}, sse_post[2] = {0, 0}, sse_last[2] = {0, 0};
    REAL max_e[2] = {0, 0}, max_e_post[2] = {0, 0}, itae[2] = {0, 0}, itae_post[2] = {0, 0};
    REAL max_tau[2] = {0, 0}, effort[2] = {0, 0}, tv[2] = {0, 0}, tau_prev[2] = {0, 0};
    REAL lam_err_acc[2] = {0, 0};
    REAL last_out[2] = {R(-INFINITY), R(-INFINITY)};
    REAL max_mom = 0, t_fail = R(INFINITY);
    int status = ST_OK;

    REAL q[3], qd[3], v[2] = {0, 0}, lh[2] = {1, 1};
    for (int i = 0; i < 3; i++) { q[i] = s[S_Q0 + i]; qd[i] = s[S_QD0 + i]; }
    if (smftc)
        for (int i = 0; i < 2; i++) { v[i] = c->v0[i]; lh[i] = c->lh0[i]; }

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
            status = finite ? ST_BOUND : ST_NONFINITE;
            t_fail = t;
        }
        const int post = t >= t_post, last = t >= t_last;
        const REAL lam_used[2] = {smftc ? lh[0] : R(1.0), smftc ? lh[1] : R(1.0)};
        for (int i = 0; i < 2; i++) {
            const REAL e2 = e[i] * e[i], ae = FABS(e[i]);
            sse[i] += dt * e2;
            sse_post[i] += (post ? dt : R(0.0)) * e2;
            if (last) sse_last[i] += dt * e2;
            max_e[i] = nmax(max_e[i], ae);
            max_e_post[i] = nmax(max_e_post[i], post ? ae : R(0.0));
            itae[i] += dt * t * ae;
            itae_post[i] += (post ? dt * (t - t_post) : R(0.0)) * ae;
            max_tau[i] = nmax(max_tau[i], FABS(tau[i]));
            effort[i] += dt * (tau[i] * tau[i]);
            if (k > 0) tv[i] += FABS(tau[i] - tau_prev[i]);
            tau_prev[i] = tau[i];
            const REAL lerr = FABS(lam_used[i] - L[0][i]);
            if (last) lam_err_acc[i] += dt * lerr;
            if (lerr > lam_band && t >= tf[i] && faulty[i]) last_out[i] = t;
        }
        max_mom = nmax(max_mom, FABS(momentum(Gp, q, qd)));
        /* after a failure nothing accumulates any more (the state is frozen): stop */
        if (fail) break;
        for (int i = 0; i < 3; i++) { q[i] = q_new[i]; qd[i] = qd_new[i]; }
        if (smftc)
            for (int i = 0; i < 2; i++) { v[i] = vn[i]; lh[i] = ln[i]; }
    }

    /* finish */
    const int bad = status != ST_OK;
    const REAL inf = R(INFINITY);
    const REAL span_post = nmax(T - t_post, dt), span_last = nmax(T - t_last, dt);
    const REAL never_t = T - R(1.5) * dt;
    for (int i = 0; i < 2; i++) {
        out[M_RMS + i] = bad ? inf : SQRT(sse[i] / T);
        out[M_RMS_POST + i] = bad ? inf : SQRT(sse_post[i] / span_post);
        out[M_RMS_LAST + i] = bad ? inf : SQRT(sse_last[i] / span_last);
        out[M_MAXE + i] = bad ? inf : max_e[i];
        out[M_MAXE_POST + i] = bad ? inf : max_e_post[i];
        out[M_ITAE + i] = bad ? inf : itae[i];
        out[M_ITAE_POST + i] = bad ? inf : itae_post[i];
        out[M_MAXTAU + i] = max_tau[i];
        out[M_EFFORT + i] = effort[i];
        out[M_CHAT + i] = tv[i] / T;
        out[M_LAMERR + i] = bad ? inf : lam_err_acc[i] / span_last;
        REAL settle = R(NAN);
        if (faulty[i]) {
            settle = nmax(last_out[i] + dt - tf[i], R(0.0));
            if (last_out[i] >= never_t) settle = inf;
        }
        out[M_SETTLE + i] = bad ? inf : settle;
    }
    out[M_MAXMOM] = max_mom;
    out[M_STATUS] = (REAL)status;
    out[M_TFAIL] = t_fail;
}

/* ------------------------------------------------------------------------------------
 * batch driver
 * ---------------------------------------------------------------------------------- */

static int take_next(Job *job) {
    int i;
#ifndef CL_NO_THREADS
    pthread_mutex_lock(&job->lock);
#endif
    i = job->next < job->n ? job->next++ : -1;
#ifndef CL_NO_THREADS
    pthread_mutex_unlock(&job->lock);
#endif
    return i;
}

static void *worker(void *arg) {
    Job *job = (Job *)arg;
    for (int i = take_next(job); i >= 0; i = take_next(job))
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
    c.k1[0] = ctrl[C_K11]; c.k1[1] = ctrl[C_K12];
    c.k2[0] = ctrl[C_K21]; c.k2[1] = ctrl[C_K22];
    c.gain = ctrl[C_ALPHA] * ctrl[C_GAMMA];
    c.eps = ctrl[C_EPS];
    c.v0[0] = ctrl[C_V0]; c.v0[1] = ctrl[C_V0b];
    c.lh0[0] = ctrl[C_LH0]; c.lh0[1] = ctrl[C_LH0b];
    c.has_bounds = ctrl[C_HASB] != 0;
    c.lo = ctrl[C_LO]; c.hi = ctrl[C_HI];
    c.sign = (int)ctrl[C_SIGN];
    if (c.kind == 0 && (c.sign < 0 || c.sign > 2)) return -1;
    c.width = ctrl[C_SIGNW];
    c.kp = ctrl[C_KP]; c.kv = ctrl[C_KV];
    if (n == 0) return 0;

    Job job;
    job.scen = scen; job.opts = opts; job.ctrl = &c;
    link_gram(model, job.Gm);
    job.t_final = t_final; job.dt = dt; job.n = n; job.n_steps = n_steps;
    job.out = metrics_out; job.next = 0;
    if (n_threads < 1) n_threads = 1;
    if (n_threads > n) n_threads = n;
#ifdef CL_NO_THREADS
    (void)n_threads;
    worker(&job);
#else
    pthread_mutex_init(&job.lock, NULL);
    enum { MAX_THREADS = 256 };
    pthread_t th[MAX_THREADS];
    int started = 0;
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;
    for (int i = 0; i < n_threads - 1; i++) {
        if (pthread_create(&th[started], NULL, worker, &job) != 0) break; /* run with fewer */
        started++;
    }
    worker(&job); /* the caller's thread works too */
    for (int i = 0; i < started; i++) pthread_join(th[i], NULL);
    pthread_mutex_destroy(&job.lock);
#endif
    return 0;
}
