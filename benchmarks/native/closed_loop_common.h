/*
 * What the two native kernels share: closed_loop.c (scalar, libm, no FMA) and
 * closed_loop_batch.c (SIMD lanes, polynomial trig, FMA). Precision, the flat layouts of
 * the exported functions, the model functions that both evaluate the same way, the
 * controller gains, the final metrics from their accumulators and the thread pool.
 * Everything is static: each kernel is one translation unit. benchmarks/native.py hashes
 * this header into the build key with the kernel's source, so an edit rebuilds both.
 *
 * A kernel may define CL_FN (the storage class of the small model functions that run
 * inside the step; default `static`) before including it; closed_loop_batch.c makes them
 * always-inline so that its lane loop vectorises.
 */

#ifndef CLOSED_LOOP_COMMON_H
#define CLOSED_LOOP_COMMON_H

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
#define SQRT sqrtf
#define FABS fabsf
#define CL_NAME(x) x##_f32
#else
typedef double REAL;
#define SQRT sqrt
#define FABS fabs
#define CL_NAME(x) x##_f64
#endif

#define R(x) ((REAL)(x))

#if defined(__GNUC__)
#define CL_EXPORT __attribute__((visibility("default")))
#elif defined(_WIN32)
#define CL_EXPORT __declspec(dllexport)
#else
#define CL_EXPORT
#endif

#ifndef CL_FN
#define CL_FN static
#endif

/* flat layouts (documented in closed_loop.c; checked by benchmarks/native.py) */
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

/* NumPy's np.maximum: NaN if either argument is NaN (closed_loop_batch.c has a
 * branch-free twin for its lane loop). */
static REAL nmax(REAL a, REAL b) {
    if (a != a) return a;
    if (b != b) return b;
    return a > b ? a : b;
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

/* Upper triangle of D = L^T M L: (D00, D01, D02, D11, D12, D22). */
CL_FN void mass(const REAL G[6], REAL c1, REAL c2, REAL c12, REAL D[6]) {
    const REAL g00 = G[0], g11 = G[1], g22 = G[2];
    const REAL m01 = G[3] * c1, m02 = G[4] * c12, m12 = G[5] * c2;
    D[5] = g22;
    D[4] = m12 + g22;
    D[3] = g11 + 2 * m12 + g22;
    D[2] = m02 + m12 + g22;
    D[1] = m01 + m02 + g11 + 2 * m12 + g22;
    D[0] = g00 + g11 + g22 + 2 * (m01 + m02 + m12);
}

/* H(q, qd) qd = Ddot qd - 1/2 [qd^T dD/dq_i qd]_i, in absolute rates phid = L qd. */
CL_FN void coriolis(const REAL G[6], REAL s1, REAL s2, REAL s12, const REAL qd[3], REAL h[3]) {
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

/* Hbar-type term of SMFTC's law: the Christoffel vector of Dbar at joint rates (w1, w2),
 * Bdot w - 1/2 [w^T dB/dth_i w], from B1 = dDbar/dtheta1 and B2 = dDbar/dtheta2. */
CL_FN void dbar_christoffel(const REAL B1[3], const REAL B2[3], REAL w1, REAL w2, REAL hq[2]) {
    const REAL bd11 = B1[0] * w1 + B2[0] * w2;
    const REAL bd12 = B1[1] * w1 + B2[1] * w2;
    const REAL bd22 = B1[2] * w1 + B2[2] * w2;
    const REAL quadB1 = B1[0] * w1 * w1 + 2 * B1[1] * w1 * w2 + B1[2] * w2 * w2;
    const REAL quadB2 = B2[0] * w1 * w1 + 2 * B2[1] * w1 * w2 + B2[2] * w2 * w2;
    hq[0] = bd11 * w1 + bd12 * w2 - R(0.5) * quadB1;
    hq[1] = bd12 * w1 + bd22 * w2 - R(0.5) * quadB2;
}

/* ------------------------------------------------------------------------------------
 * controller gains (the ctrl layout): SMFTC's k1, k2, alpha Gamma, eps, initial memory,
 * CTC's kp, kv
 * ---------------------------------------------------------------------------------- */

typedef struct { REAL k1[2], k2[2], gain, eps, v0[2], lh0[2], kp, kv; } Gains;

static void read_gains(const REAL *ctrl, Gains *k) {
    k->k1[0] = ctrl[C_K11]; k->k1[1] = ctrl[C_K12];
    k->k2[0] = ctrl[C_K21]; k->k2[1] = ctrl[C_K22];
    k->gain = ctrl[C_ALPHA] * ctrl[C_GAMMA];
    k->eps = ctrl[C_EPS];
    k->v0[0] = ctrl[C_V0]; k->v0[1] = ctrl[C_V0b];
    k->lh0[0] = ctrl[C_LH0]; k->lh0[1] = ctrl[C_LH0b];
    k->kp = ctrl[C_KP]; k->kv = ctrl[C_KV];
}

/* ------------------------------------------------------------------------------------
 * metrics (baselines._Metrics): the accumulators of one scenario and its final row
 * ---------------------------------------------------------------------------------- */

typedef struct {
    REAL sse[2], sse_post[2], sse_last[2], max_e[2], max_e_post[2], itae[2], itae_post[2];
    REAL max_tau[2], effort[2], tv[2], lam_err[2], last_out[2];
    REAL tf[2], t_post, max_mom, t_fail;
    int faulty[2], status;
} Acc;

/* The metrics row of one scenario (horizon T, step dt, last window from t_last). */
static void finish_metrics(const Acc *a, REAL T, REAL dt, REAL t_last, REAL *out) {
    const int bad = a->status != ST_OK;
    const REAL inf = R(INFINITY);
    const REAL span_post = nmax(T - a->t_post, dt), span_last = nmax(T - t_last, dt);
    const REAL never_t = T - R(1.5) * dt;
    for (int i = 0; i < 2; i++) {
        out[M_RMS + i] = bad ? inf : SQRT(a->sse[i] / T);
        out[M_RMS_POST + i] = bad ? inf : SQRT(a->sse_post[i] / span_post);
        out[M_RMS_LAST + i] = bad ? inf : SQRT(a->sse_last[i] / span_last);
        out[M_MAXE + i] = bad ? inf : a->max_e[i];
        out[M_MAXE_POST + i] = bad ? inf : a->max_e_post[i];
        out[M_ITAE + i] = bad ? inf : a->itae[i];
        out[M_ITAE_POST + i] = bad ? inf : a->itae_post[i];
        out[M_MAXTAU + i] = a->max_tau[i];
        out[M_EFFORT + i] = a->effort[i];
        out[M_CHAT + i] = a->tv[i] / T;
        out[M_LAMERR + i] = bad ? inf : a->lam_err[i] / span_last;
        REAL settle = R(NAN);
        if (a->faulty[i]) {
            settle = nmax(a->last_out[i] + dt - a->tf[i], R(0.0));
            if (a->last_out[i] >= never_t) settle = inf;
        }
        out[M_SETTLE + i] = bad ? inf : settle;
    }
    out[M_MAXMOM] = a->max_mom;
    out[M_STATUS] = (REAL)a->status;
    out[M_TFAIL] = a->t_fail;
}

/* ------------------------------------------------------------------------------------
 * thread pool: items 0 .. n-1 (scenarios or groups) taken one at a time from a counter
 * ---------------------------------------------------------------------------------- */

typedef struct {
    int next, n;
#ifndef CL_NO_THREADS
    pthread_mutex_t lock;
#endif
} Queue;

/* The next item, or -1 when none is left. */
static int queue_take(Queue *q) {
    int i;
#ifndef CL_NO_THREADS
    pthread_mutex_lock(&q->lock);
#endif
    i = q->next < q->n ? q->next++ : -1;
#ifndef CL_NO_THREADS
    pthread_mutex_unlock(&q->lock);
#endif
    return i;
}

/* worker(job) on n_threads threads (at least 1, at most q->n, 256; fewer if a thread cannot
 * be started), the caller's thread one of them; worker takes its items from q. */
static void run_threads(void *(*worker)(void *), void *job, Queue *q, int n_threads) {
    q->next = 0;
    if (n_threads < 1) n_threads = 1;
    if (n_threads > q->n) n_threads = q->n;
#ifdef CL_NO_THREADS
    (void)n_threads;
    worker(job);
#else
    pthread_mutex_init(&q->lock, NULL);
    enum { MAX_THREADS = 256 };
    pthread_t th[MAX_THREADS];
    int started = 0;
    if (n_threads > MAX_THREADS) n_threads = MAX_THREADS;
    for (int i = 0; i < n_threads - 1; i++) {
        if (pthread_create(&th[started], NULL, worker, job) != 0) break; /* run with fewer */
        started++;
    }
    worker(job); /* the caller's thread works too */
    for (int i = 0; i < started; i++) pthread_join(th[i], NULL);
    pthread_mutex_destroy(&q->lock);
#endif
}

#endif /* CLOSED_LOOP_COMMON_H */
