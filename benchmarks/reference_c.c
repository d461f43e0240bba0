/* The paper's closed loop in plain C99, vectorised over a batch of runs (a speed reference).
 *
 * The same loop as benchmarks/reference_numpy.py and jaxvs.simulate on the paper scenario
 * (docs/model.md §2-§8): two links, one feature point, the continuous loop, classical RK4 at a
 * fixed dt, the metrics of §8.4 and the status checks of §8.5 (a failed run is frozen at its
 * last good state and stops accumulating).  Formulas and their operation order follow
 * reference_numpy._closed_loop line by line.
 *
 * Layout: structure of arrays.  The state is x[c * stride + b] for component c = 0..18 (the
 * order of jaxvs.State.flat(): q1 q2 dq1 dq2 th1..th7 z1 z2 dz1 dz2 xo1 xo2 dxo1 dxo2) and
 * run b; the plant parameters plant[i * stride + b] (i: m1 m2 lc1 lc2 I1 I2) vary per run;
 * every other parameter is one value for the whole batch (cfg[], see CFG_* below).
 *
 * Loop order: tiles of runs outside (a tile's working set stays in the L1 cache over all
 * its steps), time steps inside them, and innermost one loop over the runs of the tile per
 * RK4 stage (the first also folds the step's observation into the metrics, the last also
 * checks the new state).  Those loops have no calls and no branches (selects only), so
 * gcc -O3 vectorises them, one run per SIMD lane (gcc -fopt-info-vec lists them).  sin/cos
 * of the joint angles are branchless polynomials (libm's are scalar calls, which would
 * stop the vectorisation): float uses the Cephes sinf/cosf polynomials of
 * jaxvs/_speed/fastmath.py, double fdlibm's __kernel_sin/__kernel_cos coefficients, both
 * after a three-part Cody-Waite reduction by pi/2 (absolute error below one ulp of 1 for
 * |x| <= 1e4 rad, tests/test_reference_c.py).  The object's path is one point per stage
 * for the whole batch: it uses libm.
 *
 * Build: compiled twice, once with -DVS_FLOAT (float, entry point vs_run_f32) and once
 * without (double, vs_run_f64), and linked into one shared library; benchmarks/reference_c.py
 * does this.  No dependency beyond libm.
 */

#include <math.h>
#include <stdlib.h>

#ifdef VS_FLOAT
typedef float real;
#define VS_RUN vs_run_f32
#define VS_SINCOS vs_sincos_f32
#define R(x) x##f
#define ABS fabsf
#define SQRT sqrtf
#else
typedef double real;
#define VS_RUN vs_run_f64
#define VS_SINCOS vs_sincos_f64
#define R(x) x
#define ABS fabs
#define SQRT sqrt
#endif

/* the vectorised loops need the right-hand side inlined into them */
#if defined(__GNUC__)
#define INLINE static inline __attribute__((always_inline))
#else
#define INLINE static inline
#endif

#define NX 19
#define NPLANT 6
#define NMET 8

/* cfg[] indices: one value for the whole batch (docs/model.md defaults come from Python) */
enum {
    CFG_L1, CFG_L2, CFG_G, CFG_KC, CFG_CX, CFG_CY, CFG_RD, CFG_OMEGA, CFG_PHASE,
    CFG_B0, CFG_B1, CFG_OX, CFG_OY, CFG_RHO, CFG_R, CFG_K, CFG_MODE,
    CFG_MM, CFG_BB, CFG_KK, CFG_LAM, CFG_KGAIN, CFG_GAMMA, CFG_LEAK, CFG_XD1, CFG_XD2,
    CFG_DT, CFG_TRANSIENT, CFG_MAX_SPEED, CFG_MIN_DET_REL, CFG_N
};

/* met[] rows: ise, effort, zone_penalty, max_err (sqrt of the largest |e|^2 after the
 * transient; NaN if none), min_clearance, max_tau, status (bit mask as a number), t_fail */
enum { M_ISE, M_EFFORT, M_ZONE, M_MAXERR2, M_MINCLEAR, M_MAXTAU, M_STATUS, M_TFAIL };

/* force modes (cfg[CFG_MODE]) */
#define MODE_REFRACTORY 0
#define MODE_ATTRACTIVE 1
#define MODE_OFF 2

typedef struct {
    real l1, l2, g, kc, b0, b1, ox, oy, rho, r, k, Mm, Bb, Kk, lam, K, gamma, L, xd1, xd2;
    real kcl1, kcl2, det_scale, max_speed, min_det_rel;
    int refractory, attractive;   /* force mode: the force acts inside the zone, always */
} consts;

/* sin and cos of x: reduction by pi/2 into [-pi/4, pi/4], then minimax polynomials. */
INLINE void sincos_poly(real x, real *s_out, real *c_out)
{
#ifdef VS_FLOAT
    const real p1 = 1.5703125f, p2 = 4.837512969970703125e-4f, p3 = 7.54978995489188216e-8f;
    real j = nearbyintf(x * 0.63661977236758134308f);
    real y = ((x - j * p1) - j * p2) - j * p3;
    real z = y * y;
    real s = y + y * z * (-1.6666654611e-1f + z * (8.3321608736e-3f + z * -1.9515295891e-4f));
    real c = 1.0f - 0.5f * z + z * z * (4.166664568298827e-2f + z * (-1.388731625493765e-3f
                                                                + z * 2.443315711809948e-5f));
    real jm = j - 4.0f * nearbyintf(j * 0.25f - 0.375f);   /* j mod 4 (floor: not vectorised) */
#else
    /* pi/2 = p1 + p2 + p3, p1 and p2 with 33 significant bits (fdlibm's pio2_1, pio2_2) */
    const real p1 = 1.57079632673412561417e+00, p2 = 6.07710050630396597660e-11,
               p3 = 2.02226624879595063154e-21;
    real j = nearbyint(x * 6.36619772367581382433e-01);
    real y = ((x - j * p1) - j * p2) - j * p3;
    real z = y * y;
    real s = y + z * y * (-1.66666666666666324348e-01 + z * (8.33333333332248946124e-03
             + z * (-1.98412698298579493134e-04 + z * (2.75573137070700676789e-06
             + z * (-2.50507602534068634195e-08 + z * 1.58969099521155010221e-10)))));
    real c = 1.0 - (0.5 * z - z * z * (4.16666666666666019037e-02
             + z * (-1.38888888888741095749e-03 + z * (2.48015872894767294178e-05
             + z * (-2.75573143513906633035e-07 + z * (2.08757232129817482790e-09
             + z * -1.13596475577881948265e-11))))));
    real jm = j - 4.0 * nearbyint(j * 0.25 - 0.375);
#endif
    int odd = (jm == 1) | (jm == 3);
    real sv = odd ? c : s;
    real cv = odd ? s : c;
    *s_out = (jm >= 2) ? -sv : sv;
    *c_out = ((jm == 1) | (jm == 2)) ? -cv : cv;
}

/* sin_poly(x), cos_poly(x) of n values (for the tests of the polynomials) */
void VS_SINCOS(long n, const real *x, real *s, real *c)
{
    for (long i = 0; i < n; i++)
        sincos_poly(x[i], &s[i], &c[i]);
}

/* Observations of one right-hand side evaluation (docs/model.md §8.4) */
typedef struct { real e1, e2, tau1, tau2, dist, det_rel; } obs;

/* The closed loop's vector field (docs/model.md §2-§8): dx = f(x, t) for one run.
 * (so1, so2): the object position s_o(t); (h11, h12, hk, g1c, g12c): the true plant. */
INLINE obs rhs(const consts *c, const real *x, real *dx, long ld, long b, real so1, real so2,
               real h11, real h12, real hk, real g1c, real g12c)
{
#define X(j) x[(j) * ld + b]
#define DX(j) dx[(j) * ld + b]
    const real q1 = X(0), q2 = X(1), dq1 = X(2), dq2 = X(3);
    const real th[7] = {X(4), X(5), X(6), X(7), X(8), X(9), X(10)};
    const real z1 = X(11), z2 = X(12), v1 = X(13), v2 = X(14);
    const real xo1 = X(15), xo2 = X(16), dxo1 = X(17), dxo2 = X(18);
    const real kc = c->kc, l1 = c->l1, l2 = c->l2, lam = c->lam;

    /* §1 kinematics */
    real s1, c1, s2, c2;
    sincos_poly(q1, &s1, &c1);
    sincos_poly(q2, &s2, &c2);
    real s12 = s1 * c2 + c1 * s2;
    real c12 = c1 * c2 - s1 * s2;
    real p1 = l1 * s1 + l2 * s12;
    real p2 = -l1 * c1 - l2 * c12;

    /* §3 camera (eq. 5-7): image, J, J_o and their rates along (q', v_o_hat) */
    real r1 = so1 - p1, r2 = so2 - p2;
    real jc = kc * c12, js = kc * s12;
    real xi1 = jc * r1 + js * r2;
    real xi2 = -js * r1 + jc * r2;
    real kl1s2 = c->kcl1 * s2;
    real J0 = xi2 - kc * (l1 * c2 + l2), J1 = xi2 - c->kcl2, J2 = kl1s2 - xi1, J3 = -xi1;
    real dxi1 = J0 * dq1 + J1 * dq2 + jc * v1 + js * v2;
    real dxi2 = J2 * dq1 + J3 * dq2 - js * v1 + jc * v2;
    real Jd0 = dxi2 + kl1s2 * dq2, Jd1 = dxi2, Jd2 = c->kcl1 * c2 * dq2 - dxi1, Jd3 = -dxi1;
    real dphi = dq1 + dq2;
    real Jod0 = -dphi * js, Jod1 = dphi * jc, Jod2 = -dphi * jc, Jod3 = -dphi * js;

    /* §4 velocity filter (eq. 13) on the object position rebuilt from the image */
    real sm1 = p1 + (c12 * xi1 - s12 * xi2) / kc;
    real sm2 = p2 + (s12 * xi1 + c12 * xi2) / kc;
    real dv1 = c->b0 * (sm1 - z1) - c->b1 * v1;
    real dv2 = c->b0 * (sm2 - z2) - c->b1 * v2;

    /* §5 fictitious force (eq. 1) and impedance filter (eq. 10) */
    real u1 = c->ox - p1, u2 = c->oy - p2;
    real nu = SQRT(u1 * u1 + u2 * u2);
    real scale = R(1.0) - c->rho / nu;
    real d1 = u1 * scale, d2 = u2 * scale;
    real dist = ABS(nu - c->rho);
    real gain = c->k * (dist - c->r) / dist;
    gain = (c->attractive | (c->refractory & (dist < c->r))) ? gain : R(0.0);
    real F1 = gain * d1, F2 = gain * d2;
    real Fi1 = jc * F1 + js * F2, Fi2 = -js * F1 + jc * F2;
    real ddxo1 = -(Fi1 + c->Bb * dxo1 + c->Kk * xo1) / c->Mm;
    real ddxo2 = -(Fi2 + c->Bb * dxo2 + c->Kk * xo2) / c->Mm;

    /* §6 control law (eq. 11-17) */
    real e1 = c->xd1 + xo1 - xi1, e2 = c->xd2 + xo2 - xi2;
    real Jov1 = jc * v1 + js * v2, Jov2 = -js * v1 + jc * v2;
    real Jdq1 = J0 * dq1 + J1 * dq2, Jdq2 = J2 * dq1 + J3 * dq2;
    real ed1 = dxo1 - Jdq1 - Jov1, ed2 = dxo2 - Jdq2 - Jov2;
    real det = J0 * J3 - J1 * J2;
    real w1 = dxo1 - Jov1 + lam * e1, w2 = dxo2 - Jov2 + lam * e2;
    real qr1 = (J3 * w1 - J1 * w2) / det, qr2 = (J0 * w2 - J2 * w1) / det;
    real n1 = qr1 - dq1, n2 = qr2 - dq2;
    real Jodv1 = Jod0 * v1 + Jod1 * v2, Jodv2 = Jod2 * v1 + Jod3 * v2;
    real Jo_dv1 = jc * dv1 + js * dv2, Jo_dv2 = -js * dv1 + jc * dv2;
    real Jdqr1 = Jd0 * qr1 + Jd1 * qr2, Jdqr2 = Jd2 * qr1 + Jd3 * qr2;
    real a1 = ddxo1 - Jodv1 - Jo_dv1 + lam * ed1 - Jdqr1;
    real a2 = ddxo2 - Jodv2 - Jo_dv2 + lam * ed2 - Jdqr2;
    real qrr1 = (J3 * a1 - J1 * a2) / det, qrr2 = (J0 * a2 - J2 * a1) / det;

    /* regressor Y(q, q', qr'', qr') of eq. (4): its distinct entries */
    real ya = qrr1, yb = c->g * s1, ys = qrr1 + qrr2, gs12 = c->g * s12;
    real y14 = l1 * (c2 * (R(2.0) * qrr1 + qrr2) - s2 * (dq2 * qr1 + (dq1 + dq2) * qr2)) + gs12;
    real y15 = l1 * (l1 * qrr1 + yb);
    real y24 = l1 * (c2 * qrr1 + s2 * dq1 * qr1) + gs12;
    real s_th = ys * (th[2] + th[6]);
    real tau1 = c->K * n1 + (ya * (th[0] + th[5]) + yb * th[1] + s_th + y14 * th[3]
                             + y15 * th[4]);
    real tau2 = c->K * n2 + (s_th + y24 * th[3]);

    /* §7 adaptation (eq. 18, sigma-modification): theta_hat' = gamma Y^T nu' - L theta_hat */
    real an = ya * n1, sn = ys * (n1 + n2);
    DX(4) = c->gamma * an - c->L * th[0];
    DX(5) = c->gamma * (yb * n1) - c->L * th[1];
    DX(6) = c->gamma * sn - c->L * th[2];
    DX(7) = c->gamma * (y14 * n1 + y24 * n2) - c->L * th[3];
    DX(8) = c->gamma * (y15 * n1) - c->L * th[4];
    DX(9) = c->gamma * an - c->L * th[5];
    DX(10) = c->gamma * sn - c->L * th[6];

    /* §2 plant with the true parameters (eq. 2): q'' = H^-1 (tau - C q' - g) */
    real H0 = h11 + R(2.0) * hk * c2, H1 = h12 + hk * c2, H3 = h12;
    real h = hk * s2;
    real Cq1 = -h * (dq2 * dq1 + (dq1 + dq2) * dq2), Cq2 = h * dq1 * dq1;
    real gg2 = g12c * s12, gg1 = g1c * s1 + gg2;
    real b1 = tau1 - Cq1 - gg1, b2 = tau2 - Cq2 - gg2;
    real detH = H0 * H3 - H1 * H1;
    DX(0) = dq1;
    DX(1) = dq2;
    DX(2) = (H3 * b1 - H1 * b2) / detH;
    DX(3) = (H0 * b2 - H1 * b1) / detH;
    DX(11) = v1;
    DX(12) = v2;
    DX(13) = dv1;
    DX(14) = dv2;
    DX(15) = dxo1;
    DX(16) = dxo2;
    DX(17) = ddxo1;
    DX(18) = ddxo2;

    obs o = {e1, e2, tau1, tau2, dist, det / c->det_scale};
    return o;
#undef X
#undef DX
}

/* The object's position s_o(t) on its circle (docs/model.md §4) */
static void object_at(const double *cfg, real t, real *so1, real *so2)
{
    real wt = (real)cfg[CFG_OMEGA] * t + (real)cfg[CFG_PHASE];
    *so1 = (real)cfg[CFG_CX] + (real)cfg[CFG_RD] * R(cos)(wt);
    *so2 = (real)cfg[CFG_CY] + (real)cfg[CFG_RD] * R(sin)(wt);
}


/* Fold the observation o of a run at time t (weight w: dt, or 0 for the final state) into
 * its metrics m[i * ld + b] while it is alive (docs/model.md §8.4). */
INLINE void accumulate(real *m, long ld, long b, obs o, real w, int in_window, real r)
{
#define M(i) m[(i) * ld + b]
    const real status = M(M_STATUS);
    const int alive = status == R(0.0);
    const real e2 = o.e1 * o.e1 + o.e2 * o.e2;
    const real tau2 = o.tau1 * o.tau1 + o.tau2 * o.tau2;
    real intr = r - o.dist;
    intr = intr > R(0.0) ? intr : R(0.0);
    const real wa = alive ? w : R(0.0);
    M(M_ISE) += wa * e2;
    M(M_EFFORT) += wa * tau2;
    M(M_ZONE) += wa * intr * intr;
    const real me2 = M(M_MAXERR2), mc = M(M_MINCLEAR), mt = M(M_MAXTAU);
    const real at = ABS(o.tau1), bt = ABS(o.tau2);
    const real tmax = at > bt ? at : bt;
    M(M_MAXERR2) = (alive & in_window & (e2 > me2)) ? e2 : me2;
    M(M_MINCLEAR) = (alive & (o.dist < mc)) ? o.dist : mc;
    M(M_MAXTAU) = (alive & (tmax > mt)) ? tmax : mt;
#undef M
}

/* Run runs [b_begin, b_end) of a batch laid out with `stride` (>= b_end) for n_steps steps
 * of cfg[CFG_DT], in tiles of `tile` runs.  x (NX * stride): the initial states in, the
 * final states out; plant (NPLANT * stride): m1 m2 lc1 lc2 I1 I2 per run; met (NMET *
 * stride): the metrics out.  Returns 0, or 1 if its scratch memory could not be allocated. */
int VS_RUN(long stride, long b_begin, long b_end, long n_steps, long tile, const double *cfg,
           const double *plant, real *x, real *met)
{
    consts c;
    c.l1 = (real)cfg[CFG_L1];
    c.l2 = (real)cfg[CFG_L2];
    c.g = (real)cfg[CFG_G];
    c.kc = (real)cfg[CFG_KC];
    c.b0 = (real)cfg[CFG_B0];
    c.b1 = (real)cfg[CFG_B1];
    c.ox = (real)cfg[CFG_OX];
    c.oy = (real)cfg[CFG_OY];
    c.rho = (real)cfg[CFG_RHO];
    c.r = (real)cfg[CFG_R];
    c.k = (real)cfg[CFG_K];
    c.refractory = (int)cfg[CFG_MODE] == MODE_REFRACTORY;
    c.attractive = (int)cfg[CFG_MODE] == MODE_ATTRACTIVE;
    c.Mm = (real)cfg[CFG_MM];
    c.Bb = (real)cfg[CFG_BB];
    c.Kk = (real)cfg[CFG_KK];
    c.lam = (real)cfg[CFG_LAM];
    c.K = (real)cfg[CFG_KGAIN];
    c.gamma = (real)cfg[CFG_GAMMA];
    c.L = (real)cfg[CFG_LEAK];
    c.xd1 = (real)cfg[CFG_XD1];
    c.xd2 = (real)cfg[CFG_XD2];
    c.kcl1 = (real)(cfg[CFG_KC] * cfg[CFG_L1]);
    c.kcl2 = (real)(cfg[CFG_KC] * cfg[CFG_L2]);
    c.det_scale = (real)(cfg[CFG_KC] * cfg[CFG_KC] * cfg[CFG_L1] * cfg[CFG_L2]);
    c.max_speed = (real)cfg[CFG_MAX_SPEED];
    c.min_det_rel = (real)cfg[CFG_MIN_DET_REL];
    const real dt = (real)cfg[CFG_DT], half = R(0.5) * dt, sixth = dt / R(6.0);
    const real transient = (real)cfg[CFG_TRANSIENT];
    const real big = (real)HUGE_VAL;
    if (b_end <= b_begin)
        return 0;
    if (tile < 1)
        tile = 1;
    if (tile > b_end - b_begin)
        tile = b_end - b_begin;

    /* one tile's working set, each row `ld` = tile runs long: the state (NX rows), the stage
     * state (NX), k1 (then k1 + 2 (k2 + k3)), k2, the metrics (NMET), the true plant's
     * constants (5) and det J / (k_c^2 l1 l2) at the start of the step (1) */
    const long ld = tile;
    real *buf = malloc(sizeof(real) * (size_t)ld * (4 * NX + NMET + 6));
    if (buf == NULL)
        return 1;
    real *xs = buf, *st = xs + NX * ld, *k1 = st + NX * ld, *k2 = k1 + NX * ld;
    real *ms = k2 + NX * ld, *pc = ms + NMET * ld, *detr = pc + 5 * ld;
#define AT(p, j) (p)[(j) * ld + b]

    for (long t0 = b_begin; t0 < b_end; t0 += tile) {
        const long nb = (b_end - t0 < tile) ? b_end - t0 : tile;
        for (long b = 0; b < nb; b++) {
            for (int j = 0; j < NX; j++)
                AT(xs, j) = x[j * stride + t0 + b];
            /* the true plant's constants (docs/model.md §2), computed in double:
             * h11, h12 = h22, hk = m2 l1 lc2, g1 = (m1 lc1 + m2 l1) g, g12 = m2 lc2 g */
            const double m1 = plant[0 * stride + t0 + b], m2 = plant[1 * stride + t0 + b];
            const double lc1 = plant[2 * stride + t0 + b], lc2 = plant[3 * stride + t0 + b];
            const double I1 = plant[4 * stride + t0 + b], I2 = plant[5 * stride + t0 + b];
            const double l1 = cfg[CFG_L1], g = cfg[CFG_G];
            AT(pc, 0) = (real)(m1 * (lc1 * lc1) + m2 * (l1 * l1 + lc2 * lc2) + I1 + I2);
            AT(pc, 1) = (real)(m2 * (lc2 * lc2) + I2);
            AT(pc, 2) = (real)(m2 * l1 * lc2);
            AT(pc, 3) = (real)((m1 * lc1 + m2 * l1) * g);
            AT(pc, 4) = (real)(m2 * lc2 * g);
            AT(ms, M_ISE) = AT(ms, M_EFFORT) = AT(ms, M_ZONE) = R(0.0);
            AT(ms, M_MAXERR2) = R(-1.0);
            AT(ms, M_MINCLEAR) = big;
            AT(ms, M_MAXTAU) = R(0.0);
            AT(ms, M_STATUS) = R(0.0);
            AT(ms, M_TFAIL) = big;
        }
#define PLANT AT(pc, 0), AT(pc, 1), AT(pc, 2), AT(pc, 3), AT(pc, 4)
        for (long i = 0; i < n_steps; i++) {
            /* one classical RK4 step (docs/model.md §8.2) of every run of the tile, one
             * vectorised loop per stage: k_s = f(x + a_s dt k_{s-1}, t + c_s dt) */
            const real t = (real)i * dt, t_half = t + half, t_end = t + dt;
            const int in_window = t >= transient;
            real s1a, s1b, s2a, s2b, s4a, s4b;
            object_at(cfg, t, &s1a, &s1b);
            object_at(cfg, t_half, &s2a, &s2b);
            object_at(cfg, t_end, &s4a, &s4b);
#pragma GCC ivdep
            for (long b = 0; b < nb; b++) {
                /* stage 1, at the start of the step: also the step's observation */
                obs o = rhs(&c, xs, k1, ld, b, s1a, s1b, PLANT);
                accumulate(ms, ld, b, o, dt, in_window, c.r);
                AT(detr, 0) = o.det_rel;
#pragma GCC unroll 19
                for (int j = 0; j < NX; j++)
                    AT(st, j) = AT(xs, j) + half * AT(k1, j);
            }
#pragma GCC ivdep
            for (long b = 0; b < nb; b++) {
                rhs(&c, st, k2, ld, b, s2a, s2b, PLANT);
#pragma GCC unroll 19
                for (int j = 0; j < NX; j++)
                    AT(st, j) = AT(xs, j) + half * AT(k2, j);
            }
#pragma GCC ivdep
            for (long b = 0; b < nb; b++) {
                /* k3 into st (rhs reads all of its input before it writes) */
                rhs(&c, st, st, ld, b, s2a, s2b, PLANT);
#pragma GCC unroll 19
                for (int j = 0; j < NX; j++) {
                    AT(k1, j) = AT(k1, j) + R(2.0) * (AT(k2, j) + AT(st, j));
                    AT(st, j) = AT(xs, j) + dt * AT(st, j);
                }
            }
#pragma GCC ivdep
            for (long b = 0; b < nb; b++) {
                /* k4 into st; the new state x + dt/6 (k1 + 2 (k2 + k3) + k4) and its failure
                 * code (docs/model.md §8.5); a failed run keeps its last good state */
                rhs(&c, st, st, ld, b, s4a, s4b, PLANT);
                int finite = 1;
#pragma GCC unroll 19
                for (int j = 0; j < NX; j++) {
                    AT(st, j) = AT(xs, j) + sixth * (AT(k1, j) + AT(st, j));
                    finite &= ABS(AT(st, j)) < big;   /* false for inf and NaN */
                }
                const real ad1 = ABS(AT(st, 2)), ad2 = ABS(AT(st, 3));
                const real speed = ad1 > ad2 ? ad1 : ad2;
                const real code = (finite ? R(0.0) : R(1.0))
                                  + (speed > c.max_speed ? R(2.0) : R(0.0))
                                  + (ABS(AT(detr, 0)) < c.min_det_rel ? R(4.0) : R(0.0));
                const real status = AT(ms, M_STATUS), t_fail = AT(ms, M_TFAIL);
                const int alive = status == R(0.0), ok = alive & (code == R(0.0));
#pragma GCC unroll 19
                for (int j = 0; j < NX; j++)
                    AT(xs, j) = ok ? AT(st, j) : AT(xs, j);
                AT(ms, M_STATUS) = alive ? code : status;
                AT(ms, M_TFAIL) = (alive & (code != R(0.0))) ? t : t_fail;
            }
        }
        /* the final state is observed too, with weight 0 (docs/model.md §8.4) */
        const real t = (real)n_steps * dt;
        real sa, sb;
        object_at(cfg, t, &sa, &sb);
        for (long b = 0; b < nb; b++) {
            obs o = rhs(&c, xs, k1, ld, b, sa, sb, PLANT);
            accumulate(ms, ld, b, o, R(0.0), t >= transient, c.r);
            const real me2 = AT(ms, M_MAXERR2);
            AT(ms, M_MAXERR2) = me2 >= R(0.0) ? SQRT(me2) : (real)NAN;
            for (int j = 0; j < NX; j++)
                x[j * stride + t0 + b] = AT(xs, j);
            for (int j = 0; j < NMET; j++)
                met[j * stride + t0 + b] = AT(ms, j);
        }
#undef PLANT
    }
#undef AT
    free(buf);
    return 0;
}
