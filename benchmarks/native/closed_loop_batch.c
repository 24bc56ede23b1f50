/*
 * Fast native (C99 + SIMD) reference of the spacejax closed loop: the model, discretisation
 * and metrics of closed_loop.c (read that file first: it is the scalar port of
 * benchmarks/baselines.rollout_vectorised, and its comments name the equations), restructured
 * so that the compiler vectorises it:
 *
 *   - scenarios are processed in groups of CLB_W lanes (8 in double, 16 in float by default:
 *     one AVX-512 register), every per-scenario quantity stored as REAL x[CLB_W]
 *     (structure of arrays, one Group per CLB_W scenarios);
 *   - the time loop is outside, and each step is one `for (l = 0; l < CLB_W; l++)` loop
 *     (`#pragma omp simd`, -fopenmp-simd) whose body is the whole closed-loop step of one
 *     lane: reference, control law, Lambda(t), RK4, divergence checks and metric updates;
 *   - the small loops over joints / coordinates inside the body are force-unrolled (UNROLL):
 *     a loop left inside the body would stop the lane loop from vectorising;
 *   - the body is branch-free: the controller kind and sign function are compile-time
 *     constants of four specialised step functions; freeze-on-divergence, sign / tanh / sat,
 *     the fault step or ramp and every metric update are selects (a ? b : c), the early exit
 *     of closed_loop.c becomes a per-lane "alive" mask (the group stops when no lane is alive);
 *   - sin / cos / tanh are polynomials (below) instead of libm calls, and the divisions by
 *     D_00 and by det(Dbar) are one reciprocal each, multiplied in;
 *   - sin / cos of q1 + q2 come from the angle-addition formulas, and the trig at the state
 *     is shared by the control law, the first RK4 stage and the angular momentum.
 *
 * Compile with -O3 -march=native -ffp-contract=fast -fopenmp-simd (benchmarks/native.py
 * does), but NOT -ffast-math: the divergence checks need NaN / inf, and the polynomial
 * range reduction relies on IEEE rounding of (y + C) - C.
 *
 * Agreement with closed_loop.c: the same equations in the same order, but FMA contraction,
 * the polynomial trig (sin / cos within 2 ulp of 1 in double, ~1.3e-7 in float; tanh within
 * 2 ulp / ~1.3e-7 relative), angle addition and reciprocals change the last bits of every
 * step; over 2 s the float64 metrics of CTC and of the smooth-sign SMFTC agree with the
 * scalar kernel to ~1e-13 relative (tests/test_native.py allows 1e-9). The hard-sign SMFTC
 * can flip sgn(S) where |S| sits at rounding level and then follows a slightly different
 * chattering path (see tests/test_benchmarks.py): the tests compare status and t_fail
 * exactly there, the metrics to 1e-3 relative and the settling times to 2 dt (in practice
 * they agree to ~1e-10 over 2 s).
 *
 * Lane independence: every lane executes the same instruction sequence on its own data
 * (no operation mixes lanes, except the "any lane alive" count that ends a group's time loop
 * once all its lanes are frozen, i.e. when further steps change nothing; CLB_W is a
 * multiple of the vector length and the groups are 64-byte aligned, so the vectorised lane
 * loop has no scalar peel or remainder that could round differently). A scenario's
 * metrics are therefore bitwise the same in any lane, in any group, with any batch size
 * (padding lanes of the last group replay the group's first scenario) and any thread count.
 *
 * Precision: REAL is double by default; -DCL_FLOAT gives float (exported names _f32).
 * -DCLB_W=<n> overrides the lane count (a multiple of the vector width is best).
 *
 * Exported functions (same flat layouts as closed_loop.c: scen (n, 31), ctrl (19,),
 * model (11,), opts (5,), metrics_out (n, 27))
 * ------------------
 *   int rollout_batch_f64(const double *scen, int n, const double *ctrl, const double *model,
 *                         double t_final, double dt, int n_steps, const double *opts,
 *                         int n_threads, double *metrics_out);
 *       0 on success, -1 on a bad argument (as closed_loop.c's rollout_f64).
 *   int clb_layout_f64(int *out);  out[0..5] = CL_NS, CL_NC, CL_NM, CL_NO, sizeof(REAL), CLB_W
 *   int clb_math_f64(int which, const double *x, int n, double *out);
 *       the kernel's own sin (which = 0), cos (1) and tanh (2), elementwise (for tests).
 * (and the same with _f32 and float for -DCL_FLOAT).
 *
 * Parallelism: n_threads POSIX threads (the caller's thread is one of them) take groups
 * of CLB_W scenarios one at a time from a shared counter.
 */

#include <float.h>
#include <stdint.h>
#include <string.h>

#if defined(__GNUC__)
#define CLB_INLINE static inline __attribute__((always_inline))
#define CLB_NOINLINE static __attribute__((noinline))
#define CLB_ALIGN __attribute__((aligned(64)))
#else
#define CLB_INLINE static inline
#define CLB_NOINLINE static
#define CLB_ALIGN
#endif
#define CL_FN CLB_INLINE /* the shared model functions, inlined into the lane loop */

#include "closed_loop_common.h" /* REAL, layouts, model, gains, metrics, threads */

#ifdef CL_FLOAT
typedef uint32_t UBITS;
#define REAL_BIG FLT_MAX
#ifndef CLB_W
#define CLB_W 16
#endif
#else
typedef uint64_t UBITS;
#define REAL_BIG DBL_MAX
#ifndef CLB_W
#define CLB_W 8
#endif
#endif

#define W CLB_W

/* small per-lane loops (joints, coordinates) must be unrolled before the lane loop is
 * vectorised, whatever the compiler's size limits for complete unrolling */
#if defined(__GNUC__) && !defined(__clang__)
#define UNROLL _Pragma("GCC unroll 8")
#elif defined(__clang__)
#define UNROLL _Pragma("unroll")
#else
#define UNROLL
#endif

enum { K_SMFTC = 0, K_CTC = 1 };
enum { SG_HARD = 0, SG_TANH = 1, SG_SAT = 2 };

/* ------------------------------------------------------------------------------------
 * branch-free scalar helpers (each lane; selects compile to blends)
 * ---------------------------------------------------------------------------------- */

CLB_INLINE UBITS to_bits(REAL x) { UBITS u; memcpy(&u, &x, sizeof u); return u; }
CLB_INLINE REAL from_bits(UBITS u) { REAL x; memcpy(&x, &u, sizeof x); return x; }

/* NumPy's np.maximum: NaN if either argument is NaN (the header's nmax, as selects). */
CLB_INLINE REAL nmax_v(REAL a, REAL b) {
    REAL m = a > b ? a : b;
    m = b != b ? b : m;
    return a != a ? a : m;
}

/* np.clip(x, lo, hi) with NaN passed through. */
CLB_INLINE REAL clip(REAL x, REAL lo, REAL hi) {
    return x < lo ? lo : (x > hi ? hi : x);
}

/* np.sign: -1, 0, 1, NaN for NaN (closed_loop.c's sgn). */
CLB_INLINE REAL sgn(REAL x) {
    const REAL z = x == 0 ? R(0.0) : x;
    return x > 0 ? R(1.0) : (x < 0 ? R(-1.0) : z);
}

/* finite and not NaN */
CLB_INLINE int fin(REAL x) { return FABS(x) <= REAL_BIG; }

/* ------------------------------------------------------------------------------------
 * polynomial sin / cos / tanh
 *
 * sincos: Cody-Waite reduction x = n pi/2 + r, |r| <= ~pi/4, with n from the round-to-
 * nearest shifter (x 2/pi + 1.5 2^p) - 1.5 2^p, whose low mantissa bits also give n mod 4
 * (the quadrant: swap sin/cos and flip signs by bit operations). pi/2 is split in three
 * parts with trailing zeros (fdlibm's pio2_1, pio2_2, pio2_3t in double, cephes' DP1-3 in
 * float) so that n * part is exact without FMA. Kernels on [-pi/4, pi/4]: fdlibm's
 * __kernel_sin / __kernel_cos (< 1 ulp) in double, cephes' sinf / cosf in float.
 * Accurate for |x| < 2^20 pi/2 (double) and |x| < 2^15 pi/2 (float); beyond that the
 * result is inaccurate but stays in [-1, 1] (r is clamped); NaN and inf give NaN.
 * ---------------------------------------------------------------------------------- */

#ifdef CL_FLOAT
#define TWO_OVER_PI 0.636619772367581343f
#define SHIFTER 12582912.0f /* 1.5 * 2^23 */
#define PIO2_1 1.5703125f
#define PIO2_2 4.837512969970703125e-4f
#define PIO2_3 7.54978995489188216e-8f
#define SIGN_SHIFT 30
#else
#define TWO_OVER_PI 6.36619772367581382433e-01
#define SHIFTER 6755399441055744.0 /* 1.5 * 2^52 */
#define PIO2_1 1.57079632673412561417e+00
#define PIO2_2 6.07710050630396597660e-11
#define PIO2_3 2.02226624879595063154e-21
#define SIGN_SHIFT 62
#endif
#define R_CLAMP R(0.8) /* a little beyond pi/4: n may be off by one near half-integers */

/* sin(r), cos(r) for |r| <= ~pi/4 */
CLB_INLINE void sincos_kernel(REAL r, REAL *s, REAL *c) {
    const REAL z = r * r;
#ifdef CL_FLOAT
    *s = ((R(-1.9515295891e-4) * z + R(8.3321608736e-3)) * z - R(1.6666654611e-1)) * z * r + r;
    *c = ((R(2.443315711809948e-5) * z - R(1.388731625493765e-3)) * z
          + R(4.166664568298827e-2)) * z * z - R(0.5) * z + R(1.0);
#else
    const REAL S1 = -1.66666666666666324348e-01, S2 = 8.33333333332248946124e-03,
               S3 = -1.98412698298579493134e-04, S4 = 2.75573137070700676789e-06,
               S5 = -2.50507602534068634195e-08, S6 = 1.58969099521155010221e-10;
    const REAL C1 = 4.16666666666666019037e-02, C2 = -1.38888888888741095749e-03,
               C3 = 2.48015872894767294178e-05, C4 = -2.75573143513906633035e-07,
               C5 = 2.08757232129817482790e-09, C6 = -1.13596475577881948265e-11;
    const REAL w = z * z;
    const REAL ps = S2 + z * (S3 + z * S4) + z * w * (S5 + z * S6);
    *s = r + z * r * (S1 + z * ps); /* __kernel_sin, tail y = 0 */
    const REAL pc = z * (C1 + z * (C2 + z * C3)) + w * w * (C4 + z * (C5 + z * C6));
    const REAL hz = R(0.5) * z, v = R(1.0) - hz;
    *c = v + (((R(1.0) - v) - hz) + z * pc); /* __kernel_cos, tail y = 0 */
#endif
}

CLB_INLINE void sincos_poly(REAL x, REAL *s, REAL *c) {
    const REAL y = x * R(TWO_OVER_PI) + R(SHIFTER);
    const REAL n = y - R(SHIFTER);
    REAL r = ((x - n * R(PIO2_1)) - n * R(PIO2_2)) - n * R(PIO2_3);
    r = clip(r, -R_CLAMP, R_CLAMP);
    REAL ps, pc;
    sincos_kernel(r, &ps, &pc);
    const UBITS nb = to_bits(y); /* low bits: n (two's complement) */
    const int swap = (nb & 1) != 0;
    const UBITS sign_s = (nb & 2) << SIGN_SHIFT;        /* quadrants 2, 3: -sin */
    const UBITS sign_c = ((nb + 1) & 2) << SIGN_SHIFT;  /* quadrants 1, 2: -cos */
    *s = from_bits(to_bits(swap ? pc : ps) ^ sign_s);
    *c = from_bits(to_bits(swap ? ps : pc) ^ sign_c);
}

/* exp(a) for 0 <= a <= ~60 (a reduction by ln 2, Taylor polynomial, 2^n by bits) */
CLB_INLINE REAL exp_pos(REAL a) {
#ifdef CL_FLOAT
    const REAL y = a * R(1.44269504088896341f) + R(SHIFTER);
    const REAL n = y - R(SHIFTER);
    const REAL r = (a - n * R(0.693145751953125f)) - n * R(1.42860682030941723212e-6f);
    REAL p = R(1.0 / 5040);
    p = p * r + R(1.0 / 720); p = p * r + R(1.0 / 120); p = p * r + R(1.0 / 24);
    p = p * r + R(1.0 / 6); p = p * r + R(0.5); p = p * r + R(1.0); p = p * r + R(1.0);
    return p * from_bits((to_bits(y) + 127u) << 23);
#else
    const REAL y = a * R(1.44269504088896338700e+00) + R(SHIFTER);
    const REAL n = y - R(SHIFTER);
    const REAL r = (a - n * R(6.93147180369123816490e-01)) - n * R(1.90821492927058770002e-10);
    REAL p = R(1.0 / 6227020800.0); /* 1 / 13! */
    p = p * r + R(1.0 / 479001600.0); p = p * r + R(1.0 / 39916800.0);
    p = p * r + R(1.0 / 3628800.0); p = p * r + R(1.0 / 362880.0);
    p = p * r + R(1.0 / 40320.0); p = p * r + R(1.0 / 5040.0); p = p * r + R(1.0 / 720.0);
    p = p * r + R(1.0 / 120.0); p = p * r + R(1.0 / 24.0); p = p * r + R(1.0 / 6.0);
    p = p * r + R(0.5); p = p * r + R(1.0); p = p * r + R(1.0);
    return p * from_bits((to_bits(y) + 1023u) << 52);
#endif
}

/* tanh (cephes tanh / tanhf): x + x^3 P(x^2) / Q(x^2) for |x| < 0.625, else
 * 1 - 2 / (exp(2|x|) + 1) with the sign of x (2|x| clamped where tanh rounds to 1). */
CLB_INLINE REAL tanh_poly(REAL x) {
    const REAL ax = FABS(x), z = x * x;
#ifdef CL_FLOAT
    const REAL small = ((((R(-5.70498872745e-3) * z + R(2.06390887954e-2)) * z
                          - R(5.37397155531e-2)) * z + R(1.33314422036e-1)) * z
                        - R(3.33332819422e-1)) * z * x + x;
    const REAL a2 = clip(R(2.0) * ax, R(0.0), R(20.0));
#else
    const REAL P = (R(-9.64399179425052238628e-1) * z - R(9.92877231001918586564e1)) * z
                   - R(1.61468768441708447952e3);
    const REAL Q = ((z + R(1.12811678491632931402e2)) * z + R(2.23548839060100448583e3)) * z
                   + R(4.84406305325125486048e3);
    const REAL small = x + x * z * (P / Q);
    const REAL a2 = clip(R(2.0) * ax, R(0.0), R(40.0));
#endif
    const REAL big = R(1.0) - R(2.0) / (exp_pos(a2) + R(1.0));
    const REAL sbig = x < 0 ? -big : big;
    return ax < R(0.625) ? small : sbig; /* NaN: ax < 0.625 false, big is NaN */
}

/* ------------------------------------------------------------------------------------
 * model (closed_loop.c's, with reciprocals)
 * ---------------------------------------------------------------------------------- */

/* sin / cos of theta1, theta2 and (angle addition) theta1 + theta2 */
CLB_INLINE Trig trig(REAL q1, REAL q2) {
    Trig t;
    sincos_poly(q1, &t.s1, &t.c1);
    sincos_poly(q2, &t.s2, &t.c2);
    t.c12 = t.c1 * t.c2 - t.s1 * t.s2;
    t.s12 = t.s1 * t.c2 + t.c1 * t.s2;
    return t;
}

/* dD/dtheta1, dD/dtheta2 (same order as mass; the zero entries are left out). */
CLB_INLINE void mass_partials(const REAL G[6], REAL s1, REAL s2, REAL s12, REAL d1[6],
                              REAL d2[6]) {
    const REAL a01 = -G[3] * s1, a02 = -G[4] * s12, b12 = -G[5] * s2;
    d1[0] = 2 * (a01 + a02); d1[1] = a01 + a02; d1[2] = a02; d1[3] = 0; d1[4] = 0; d1[5] = 0;
    d2[0] = 2 * (a02 + b12); d2[1] = a02 + 2 * b12; d2[2] = a02 + b12; d2[3] = 2 * b12;
    d2[4] = b12; d2[5] = 0;
}

/* Dbar (eq. 12): (B11, B12, B22); i00 = 1 / D00. */
CLB_INLINE void dbar(const REAL D[6], REAL i00, REAL b[3]) {
    b[0] = D[3] - D[1] * D[1] * i00;
    b[1] = D[4] - D[1] * D[2] * i00;
    b[2] = D[5] - D[2] * D[2] * i00;
}

CLB_INLINE REAL quot(REAL i00, REAL i00sq, REAL e00, REAL di, REAL dj, REAL ei, REAL ej) {
    return (ei * dj + di * ej) * i00 - di * dj * e00 * i00sq;
}

/* dDbar/dtheta_k by the quotient rule, from D and dD/dtheta_k. */
CLB_INLINE void dbar_partial(const REAL D[6], REAL i00, REAL i00sq, const REAL e[6],
                             REAL out[3]) {
    const REAL d01 = D[1], d02 = D[2];
    out[0] = e[3] - quot(i00, i00sq, e[0], d01, d01, e[1], e[1]);
    out[1] = e[4] - quot(i00, i00sq, e[0], d01, d02, e[1], e[2]);
    out[2] = e[5] - quot(i00, i00sq, e[0], d02, d02, e[2], e[2]);
}

/* qdd of D qdd + H qd = [0, u], eliminating the unactuated base row; also returns D. */
CLB_INLINE void plant_acc(const REAL G[6], const Trig *tr, const REAL qd[3], REAL u0, REAL u1,
                          REAL a[3], REAL D[6]) {
    REAL h[3], b[3];
    mass(G, tr->c1, tr->c2, tr->c12, D);
    coriolis(G, tr->s1, tr->s2, tr->s12, qd, h);
    const REAL i00 = R(1.0) / D[0];
    dbar(D, i00, b);
    const REAL d01 = D[1], d02 = D[2];
    const REAL r1 = u0 - h[1] + d01 * h[0] * i00;
    const REAL r2 = u1 - h[2] + d02 * h[0] * i00;
    const REAL idet = R(1.0) / (b[0] * b[2] - b[1] * b[1]);
    a[1] = (b[2] * r1 - b[1] * r2) * idet;
    a[2] = (b[0] * r2 - b[1] * r1) * idet;
    a[0] = -(h[0] + d01 * a[1] + d02 * a[2]) * i00;
}

/* Lambda(t) of one joint: a step (ramp <= 0) or a linear ramp from 1 to lam;
 * iramp = 1 / ramp (0 for a step). */
CLB_INLINE REAL fault_gain(REAL t, REAL tf, REAL lam, REAL ramp, REAL iramp) {
    const REAL step = t >= tf ? R(1.0) : R(0.0);
    const REAL frac = ramp <= 0 ? step : clip((t - tf) * iramp, R(0.0), R(1.0));
    return R(1.0) - (R(1.0) - lam) * frac;
}

/* ------------------------------------------------------------------------------------
 * control laws (on the controller's model Gm; kind and sign are compile-time constants)
 * ---------------------------------------------------------------------------------- */

typedef struct {
    REAL Gm[6];
    Gains k;
    REAL lo, hi, iwidth;
    REAL dt, half, sixth, T, t_last, e_max, qd_max, tau_max, lam_band;
} Uni; /* quantities shared by all lanes */

typedef struct { REAL rq[2], rqd[2], rqdd[2]; } Ref;

/* sgn S, tanh(S / width) or sat(S / width) */
CLB_INLINE REAL sign_fn(REAL S, REAL iwidth, const int sign) {
    if (sign == SG_HARD) return sgn(S);
    if (sign == SG_TANH) return tanh_poly(S * iwidth);
    return clip(S * iwidth, R(-1.0), R(1.0));
}

/* Eqs. (16)-(20) sampled: tau, v_next, lam_hat_next. */
CLB_INLINE void smftc_lane(const Uni *u, const Trig *tr, const REAL q[3], const REAL qd[3],
                           const Ref *rf, const REAL v[2], const REAL lh[2], const int sign,
                           REAL tau[2], REAL vn[2], REAL ln[2]) {
    REAL D[6], b[3], dD1[6], dD2[6], B1[3], B2[3];
    mass(u->Gm, tr->c1, tr->c2, tr->c12, D);
    const REAL i00 = R(1.0) / D[0], i00sq = i00 * i00;
    dbar(D, i00, b);
    mass_partials(u->Gm, tr->s1, tr->s2, tr->s12, dD1, dD2);
    dbar_partial(D, i00, i00sq, dD1, B1);
    dbar_partial(D, i00, i00sq, dD2, B2);
    const REAL w1 = qd[1], w2 = qd[2];
    REAL hq[2];
    dbar_christoffel(B1, B2, w1, w2, hq);
    const REAL eps = u->k.eps;
    REAL ed[2], S[2], sg[2], a[2];
    ed[0] = w1 - rf->rqd[0];
    ed[1] = w2 - rf->rqd[1];
    S[0] = ed[0] + eps * (q[1] - rf->rq[0]); /* eq. (16) */
    S[1] = ed[1] + eps * (q[2] - rf->rq[1]);
    UNROLL
    for (int i = 0; i < 2; i++) sg[i] = sign_fn(S[i], u->iwidth, sign);
    /* eq. (18): tau = Lam_hat^-1 Dbar (-k1 sqrt|S| sgn S + v + Dbar^-1 Hbar qd_r + qdd_d - eps ed) */
    UNROLL
    for (int i = 0; i < 2; i++)
        a[i] = -u->k.k1[i] * SQRT(FABS(S[i])) * sg[i] + v[i] + rf->rqdd[i] - eps * ed[i];
    tau[0] = (b[0] * a[0] + b[1] * a[1] + hq[0]) / lh[0];
    tau[1] = (b[1] * a[0] + b[2] * a[1] + hq[1]) / lh[1];
    UNROLL
    for (int i = 0; i < 2; i++)
        vn[i] = v[i] - R(0.5) * u->dt * u->k.k2[i] * sg[i]; /* eq. (19) */
    const REAL idet = R(1.0) / (b[0] * b[2] - b[1] * b[1]);
    const REAL r0 = (b[2] * sg[0] - b[1] * sg[1]) * idet; /* Dbar^-T sgn S */
    const REAL r1 = (b[0] * sg[1] - b[1] * sg[0]) * idet;
    /* eq. (20), diagonal, projected onto [lo, hi] (+-inf without bounds) */
    ln[0] = clip(lh[0] + u->dt * u->k.gain * r0 * tau[0], u->lo, u->hi);
    ln[1] = clip(lh[1] + u->dt * u->k.gain * r1 * tau[1], u->lo, u->hi);
}

/* Eq. (37): tau = Dbar (qdd_d - kv ed - kp e) + Cbar. */
CLB_INLINE void ctc_lane(const Uni *u, const Trig *tr, const REAL q[3], const REAL qd[3],
                         const Ref *rf, REAL tau[2]) {
    REAL D[6], b[3], h[3], a[2];
    mass(u->Gm, tr->c1, tr->c2, tr->c12, D);
    const REAL i00 = R(1.0) / D[0];
    dbar(D, i00, b);
    coriolis(u->Gm, tr->s1, tr->s2, tr->s12, qd, h);
    const REAL cb1 = h[1] - D[1] * h[0] * i00; /* eq. (12) */
    const REAL cb2 = h[2] - D[2] * h[0] * i00;
    UNROLL
    for (int i = 0; i < 2; i++)
        a[i] = rf->rqdd[i] - u->k.kv * (qd[i + 1] - rf->rqd[i]) - u->k.kp * (q[i + 1] - rf->rq[i]);
    tau[0] = b[0] * a[0] + b[1] * a[1] + cb1;
    tau[1] = b[1] * a[0] + b[2] * a[1] + cb2;
}

/* ------------------------------------------------------------------------------------
 * one group of W scenarios, structure of arrays
 * ---------------------------------------------------------------------------------- */

typedef struct {
    /* per-lane inputs */
    REAL Gp[6][W], tf[2][W], lam[2][W], ramp[2][W], iramp[2][W];
    REAL A[2][W], om[2][W], ph[2][W], off[2][W], t_post[W], faulty[2][W];
    /* state */
    REAL q[3][W], qd[3][W], v[2][W], lh[2][W];
    /* metric accumulators (baselines._Metrics) */
    REAL sse[2][W], sse_post[2][W], sse_last[2][W], max_e[2][W], max_e_post[2][W];
    REAL itae[2][W], itae_post[2][W], max_tau[2][W], effort[2][W], tv[2][W], tau_prev[2][W];
    REAL lam_err[2][W], last_out[2][W], max_mom[W], status[W], t_fail[W], alive[W];
} CLB_ALIGN Group;

/* Reference q_d, qd_d, qdd_d of both joints at t. */
CLB_INLINE Ref reference(const Group *g, int l, REAL t) {
    Ref rf;
    UNROLL
    for (int i = 0; i < 2; i++) {
        const REAL A = g->A[i][l], om = g->om[i][l];
        REAL sn, cs;
        sincos_poly(om * t + g->ph[i][l], &sn, &cs);
        rf.rq[i] = g->off[i][l] + A * sn;
        rf.rqd[i] = A * om * cs;
        rf.rqdd[i] = -A * om * om * sn;
    }
    return rf;
}

/* Left-point metric updates of one lane (masked by alive; selects, no branches). */
CLB_INLINE void metrics_lane(Group *g, int l, const Uni *u, REAL t, int not_first, int last,
                             int alive, const REAL e[2], const REAL tau[2],
                             const REAL lam_used[2], const REAL L0[2], REAL mom) {
    const REAL dt = u->dt, t_post = g->t_post[l];
    const int post = t >= t_post, al = alive && last;
    UNROLL
    for (int i = 0; i < 2; i++) {
        const REAL e2 = e[i] * e[i], ae = FABS(e[i]), at = FABS(tau[i]);
        g->sse[i][l] = alive ? g->sse[i][l] + dt * e2 : g->sse[i][l];
        g->sse_post[i][l] = alive ? g->sse_post[i][l] + (post ? dt : R(0.0)) * e2
                                  : g->sse_post[i][l];
        g->sse_last[i][l] = al ? g->sse_last[i][l] + dt * e2 : g->sse_last[i][l];
        g->max_e[i][l] = alive ? nmax_v(g->max_e[i][l], ae) : g->max_e[i][l];
        g->max_e_post[i][l] = alive ? nmax_v(g->max_e_post[i][l], post ? ae : R(0.0))
                                    : g->max_e_post[i][l];
        g->itae[i][l] = alive ? g->itae[i][l] + dt * t * ae : g->itae[i][l];
        g->itae_post[i][l] = alive ? g->itae_post[i][l]
                                     + (post ? dt * (t - t_post) : R(0.0)) * ae
                                   : g->itae_post[i][l];
        g->max_tau[i][l] = alive ? nmax_v(g->max_tau[i][l], at) : g->max_tau[i][l];
        g->effort[i][l] = alive ? g->effort[i][l] + dt * (tau[i] * tau[i]) : g->effort[i][l];
        g->tv[i][l] = alive && not_first ? g->tv[i][l] + FABS(tau[i] - g->tau_prev[i][l])
                                         : g->tv[i][l];
        g->tau_prev[i][l] = tau[i];
        const REAL lerr = FABS(lam_used[i] - L0[i]);
        g->lam_err[i][l] = al ? g->lam_err[i][l] + dt * lerr : g->lam_err[i][l];
        const int out = alive && lerr > u->lam_band && t >= g->tf[i][l] && g->faulty[i][l] != 0;
        g->last_out[i][l] = out ? t : g->last_out[i][l];
    }
    g->max_mom[l] = alive ? nmax_v(g->max_mom[l], FABS(mom)) : g->max_mom[l];
}

/* One RK4 stage after the first: the state (q + h kq, qd + h kw) from the previous stage's
 * (kq, kw), its rate kq_out = qd + h kw and its acceleration kw_out under the torques
 * (u0, u1); Ds: scratch for the mass matrix. */
CLB_INLINE void rk4_stage(const REAL G[6], const REAL q[3], const REAL qd[3], const REAL kq[3],
                          const REAL kw[3], REAL h, REAL u0, REAL u1, REAL kq_out[3],
                          REAL kw_out[3], REAL Ds[6]) {
    REAL x[3];
    UNROLL
    for (int i = 0; i < 3; i++) { x[i] = q[i] + h * kq[i]; kq_out[i] = qd[i] + h * kw[i]; }
    const Trig ts = trig(x[1], x[2]);
    plant_acc(G, &ts, kq_out, u0, u1, kw_out, Ds);
}

/* One closed-loop step of lane l at t = k dt; returns 1 if the lane is still alive. */
CLB_INLINE REAL lane_step(Group *restrict g, int l, const Uni *restrict u, REAL t,
                          int not_first, int last, const int kind, const int sign) {
    const REAL dt = u->dt, half = u->half, sixth = u->sixth;
    REAL G[6], q[3], qd[3], v[2] = {0, 0}, lh[2] = {1, 1};
    UNROLL
    for (int j = 0; j < 6; j++) G[j] = g->Gp[j][l];
    UNROLL
    for (int i = 0; i < 3; i++) { q[i] = g->q[i][l]; qd[i] = g->qd[i][l]; }
    if (kind == K_SMFTC)
        UNROLL
        for (int i = 0; i < 2; i++) { v[i] = g->v[i][l]; lh[i] = g->lh[i][l]; }

    /* control at the sample (zero-order hold over the step) */
    const Ref rf = reference(g, l, t);
    const Trig tr = trig(q[1], q[2]);
    REAL tau[2], vn[2] = {0, 0}, ln[2] = {0, 0};
    if (kind == K_SMFTC)
        smftc_lane(u, &tr, q, qd, &rf, v, lh, sign, tau, vn, ln);
    else
        ctc_lane(u, &tr, q, qd, &rf, tau);

    /* Lambda at the stage times t, t + dt/2, t + dt (eq. 14) */
    REAL L0[2], L1[2], L2[2];
    UNROLL
    for (int i = 0; i < 2; i++) {
        const REAL tf = g->tf[i][l], lam = g->lam[i][l], ramp = g->ramp[i][l];
        const REAL ir = g->iramp[i][l];
        L0[i] = fault_gain(t, tf, lam, ramp, ir);
        L1[i] = fault_gain(t + half, tf, lam, ramp, ir);
        L2[i] = fault_gain(t + dt, tf, lam, ramp, ir);
    }

    /* classical RK4, tau held, Lambda at the stage times */
    REAL k1w[3], k2w[3], k3w[3], k4w[3], k2q[3], k3q[3], k4q[3], D0[6], Ds[6];
    plant_acc(G, &tr, qd, L0[0] * tau[0], L0[1] * tau[1], k1w, D0);
    rk4_stage(G, q, qd, qd, k1w, half, L1[0] * tau[0], L1[1] * tau[1], k2q, k2w, Ds);
    rk4_stage(G, q, qd, k2q, k2w, half, L1[0] * tau[0], L1[1] * tau[1], k3q, k3w, Ds);
    rk4_stage(G, q, qd, k3q, k3w, dt, L2[0] * tau[0], L2[1] * tau[1], k4q, k4w, Ds);
    REAL q_new[3], qd_new[3];
    UNROLL
    for (int i = 0; i < 3; i++) {
        q_new[i] = q[i] + sixth * (qd[i] + 2 * k2q[i] + 2 * k3q[i] + k4q[i]);
        qd_new[i] = qd[i] + sixth * (k1w[i] + 2 * k2w[i] + 2 * k3w[i] + k4w[i]);
    }

    /* divergence checks (on the step's results) */
    const REAL e[2] = {q[1] - rf.rq[0], q[2] - rf.rq[1]};
    int finite = fin(tau[0]) & fin(tau[1]);
    UNROLL
    for (int i = 0; i < 3; i++) finite &= fin(q_new[i]) & fin(qd_new[i]);
    if (kind == K_SMFTC) finite &= fin(vn[0]) & fin(vn[1]) & fin(ln[0]) & fin(ln[1]);
    int in_b = (FABS(e[0]) <= u->e_max) & (FABS(e[1]) <= u->e_max);
    UNROLL
    for (int i = 0; i < 3; i++) in_b &= FABS(qd_new[i]) <= u->qd_max;
    in_b &= (FABS(tau[0]) <= u->tau_max) & (FABS(tau[1]) <= u->tau_max);
    const int alive = g->alive[l] != 0;
    const int fail = alive & !(finite & in_b);
    const int keep = alive & !fail;
    g->status[l] = fail ? (finite ? R(ST_BOUND) : R(ST_NONFINITE)) : g->status[l];
    g->t_fail[l] = fail ? t : g->t_fail[l];

    /* metrics at the left point (state q, qd at t; tau held over [t, t + dt)) */
    const REAL lam_used[2] = {lh[0], lh[1]}; /* 1 for CTC */
    const REAL mom = D0[0] * qd[0] + D0[1] * qd[1] + D0[2] * qd[2]; /* angular momentum */
    metrics_lane(g, l, u, t, not_first, last, alive, e, tau, lam_used, L0, mom);

    /* freeze on divergence: a failed or frozen lane keeps its state */
    UNROLL
    for (int i = 0; i < 3; i++) {
        g->q[i][l] = keep ? q_new[i] : q[i];
        g->qd[i][l] = keep ? qd_new[i] : qd[i];
    }
    if (kind == K_SMFTC)
        UNROLL
        for (int i = 0; i < 2; i++) {
            g->v[i][l] = keep ? vn[i] : v[i];
            g->lh[i][l] = keep ? ln[i] : lh[i];
        }
    g->alive[l] = keep ? R(1.0) : R(0.0);
    return keep ? R(1.0) : R(0.0);
}

/* The whole horizon of one group (stops once no lane is alive). */
CLB_INLINE void run_steps(Group *restrict g, const Uni *restrict u, int n_steps,
                          const int kind, const int sign) {
    for (int k = 0; k < n_steps; k++) {
        const REAL t = (REAL)k * u->dt;
        const int not_first = k > 0, last = t >= u->t_last;
        REAL n_alive = 0;
#pragma omp simd reduction(+ : n_alive)
        for (int l = 0; l < W; l++)
            n_alive += lane_step(g, l, u, t, not_first, last, kind, sign);
        if (!(n_alive > 0)) break;
    }
}

CLB_NOINLINE void run_ctc(Group *g, const Uni *u, int n) { run_steps(g, u, n, K_CTC, 0); }
CLB_NOINLINE void run_hard(Group *g, const Uni *u, int n) { run_steps(g, u, n, K_SMFTC, SG_HARD); }
CLB_NOINLINE void run_tanh(Group *g, const Uni *u, int n) { run_steps(g, u, n, K_SMFTC, SG_TANH); }
CLB_NOINLINE void run_sat(Group *g, const Uni *u, int n) { run_steps(g, u, n, K_SMFTC, SG_SAT); }

/* Lane l <- scenario row s (per-lane inputs, initial state, zeroed accumulators). */
static void load_lane(Group *g, int l, const REAL *s, const Uni *u, int smftc) {
    REAL Gp[6];
    link_gram(s + S_ROBOT, Gp);
    for (int j = 0; j < 6; j++) g->Gp[j][l] = Gp[j];
    REAL t_post = R(INFINITY);
    int any = 0;
    for (int i = 0; i < 2; i++) {
        const REAL tf = s[S_TFAULT + i], lam = s[S_LAM + i], ramp = s[S_RAMP + i];
        g->tf[i][l] = tf; g->lam[i][l] = lam; g->ramp[i][l] = ramp;
        const REAL ir = R(1.0) / ramp; /* (t - tf) / ramp as a product; kept finite */
        g->iramp[i][l] = ramp > 0 ? (ir < REAL_BIG ? ir : REAL_BIG) : R(0.0);
        g->A[i][l] = s[S_AMP + i]; g->om[i][l] = s[S_OMEGA + i];
        g->ph[i][l] = s[S_PHASE + i]; g->off[i][l] = s[S_OFFSET + i];
        const int faulty = lam < 1;
        g->faulty[i][l] = faulty ? R(1.0) : R(0.0);
        if (faulty) { any = 1; t_post = t_post < tf ? t_post : tf; }
        g->v[i][l] = smftc ? u->k.v0[i] : R(0.0);
        g->lh[i][l] = smftc ? u->k.lh0[i] : R(1.0);
        g->sse[i][l] = g->sse_post[i][l] = g->sse_last[i][l] = 0;
        g->max_e[i][l] = g->max_e_post[i][l] = g->itae[i][l] = g->itae_post[i][l] = 0;
        g->max_tau[i][l] = g->effort[i][l] = g->tv[i][l] = g->tau_prev[i][l] = 0;
        g->lam_err[i][l] = 0;
        g->last_out[i][l] = R(-INFINITY);
    }
    g->t_post[l] = any ? t_post : R(0.0);
    for (int i = 0; i < 3; i++) { g->q[i][l] = s[S_Q0 + i]; g->qd[i][l] = s[S_QD0 + i]; }
    g->max_mom[l] = 0;
    g->status[l] = R(ST_OK);
    g->t_fail[l] = R(INFINITY);
    g->alive[l] = R(1.0);
}

/* Final metrics of lane l (the header's finish_metrics on the lane's accumulators). */
static void finish_lane(const Group *g, int l, const Uni *u, REAL *out) {
    Acc m;
    for (int i = 0; i < 2; i++) {
        m.sse[i] = g->sse[i][l]; m.sse_post[i] = g->sse_post[i][l];
        m.sse_last[i] = g->sse_last[i][l]; m.max_e[i] = g->max_e[i][l];
        m.max_e_post[i] = g->max_e_post[i][l]; m.itae[i] = g->itae[i][l];
        m.itae_post[i] = g->itae_post[i][l]; m.max_tau[i] = g->max_tau[i][l];
        m.effort[i] = g->effort[i][l]; m.tv[i] = g->tv[i][l]; m.lam_err[i] = g->lam_err[i][l];
        m.last_out[i] = g->last_out[i][l]; m.tf[i] = g->tf[i][l];
        m.faulty[i] = g->faulty[i][l] != 0;
    }
    m.t_post = g->t_post[l]; m.max_mom = g->max_mom[l]; m.t_fail = g->t_fail[l];
    m.status = (int)g->status[l];
    finish_metrics(&m, u->T, u->dt, u->t_last, out);
}

/* ------------------------------------------------------------------------------------
 * batch driver
 * ---------------------------------------------------------------------------------- */

typedef struct {
    const REAL *scen;
    const Uni *u;
    int kind, sign, n, n_steps;
    REAL *out;
    Queue q; /* over the groups */
} Job;

static void run_group(const Job *job, int gi, Group *g) {
    const int first = gi * W, n_valid = job->n - first < W ? job->n - first : W;
    const int smftc = job->kind == K_SMFTC;
    for (int l = 0; l < W; l++) /* padding lanes replay the group's first scenario */
        load_lane(g, l, job->scen + (size_t)(first + (l < n_valid ? l : 0)) * CL_NS, job->u,
                  smftc);
    if (!smftc) run_ctc(g, job->u, job->n_steps);
    else if (job->sign == SG_HARD) run_hard(g, job->u, job->n_steps);
    else if (job->sign == SG_TANH) run_tanh(g, job->u, job->n_steps);
    else run_sat(g, job->u, job->n_steps);
    for (int l = 0; l < n_valid; l++)
        finish_lane(g, l, job->u, job->out + (size_t)(first + l) * CL_NM);
}

static void *worker(void *arg) {
    Job *job = (Job *)arg;
    Group g; /* ~6-12 KB: stays in L1 for the whole horizon */
    for (int i = queue_take(&job->q); i >= 0; i = queue_take(&job->q)) run_group(job, i, &g);
    return NULL;
}

CL_EXPORT int CL_NAME(clb_layout)(int *out) {
    if (!out) return -1;
    out[0] = CL_NS; out[1] = CL_NC; out[2] = CL_NM; out[3] = CL_NO; out[4] = (int)sizeof(REAL);
    out[5] = W;
    return 0;
}

CL_EXPORT int CL_NAME(clb_math)(int which, const REAL *x, int n, REAL *out) {
    if (n < 0 || (n > 0 && (!x || !out)) || which < 0 || which > 2) return -1;
    for (int i = 0; i < n; i++) {
        REAL s, c;
        sincos_poly(x[i], &s, &c);
        out[i] = which == 0 ? s : (which == 1 ? c : tanh_poly(x[i]));
    }
    return 0;
}

/* The shared quantities from ctrl, model and opts; -1 on a bad controller. */
static int make_uni(const REAL *ctrl, const REAL *model, const REAL *opts, REAL t_final,
                    REAL dt, Uni *u, int *kind, int *sign) {
    *kind = (int)ctrl[C_KIND];
    if (*kind != K_SMFTC && *kind != K_CTC) return -1;
    *sign = (int)ctrl[C_SIGN];
    if (*kind == K_SMFTC && (*sign < SG_HARD || *sign > SG_SAT)) return -1;
    link_gram(model, u->Gm);
    read_gains(ctrl, &u->k);
    const int has_bounds = ctrl[C_HASB] != 0;
    u->lo = has_bounds ? ctrl[C_LO] : R(-INFINITY);
    u->hi = has_bounds ? ctrl[C_HI] : R(INFINITY);
    u->iwidth = R(1.0) / ctrl[C_SIGNW];
    u->dt = dt; u->half = R(0.5) * dt; u->sixth = dt / 6;
    u->T = t_final; u->t_last = t_final - opts[O_WINDOW];
    u->e_max = opts[O_EMAX]; u->qd_max = opts[O_QDMAX]; u->tau_max = opts[O_TAUMAX];
    u->lam_band = opts[O_LAMBAND];
    return 0;
}

CL_EXPORT int CL_NAME(rollout_batch)(const REAL *scen, int n, const REAL *ctrl,
                                     const REAL *model, REAL t_final, REAL dt, int n_steps,
                                     const REAL *opts, int n_threads, REAL *metrics_out) {
    if (n < 0 || n_steps < 1 || !(dt > 0) || !ctrl || !model || !opts) return -1;
    if (n > 0 && (!scen || !metrics_out)) return -1;
    Uni u;
    Job job;
    if (make_uni(ctrl, model, opts, t_final, dt, &u, &job.kind, &job.sign) != 0) return -1;
    if (n == 0) return 0;
    job.scen = scen; job.u = &u; job.n = n; job.n_steps = n_steps;
    job.q.n = (n + W - 1) / W;
    job.out = metrics_out;
    run_threads(worker, &job, &job.q, n_threads);
    return 0;
}
