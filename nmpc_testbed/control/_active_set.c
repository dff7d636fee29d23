/* The MPC's per-joint QPs, solved exactly, in one call for all six joints; see
 * nmpc_testbed/control/mpc.py (_DaqpBackend). Per joint:
 *
 * 1. The unconstrained optimum U* = K_x x0 + K_r r and its predicted states (the ZOH
 *    recursion), as the rows z*: the n inputs, then the angle and velocity of steps 1..n,
 *    scaled so that every hard bound is +-c (c = u_max). If z* meets every bound, that is
 *    the optimum (H is positive definite) and nothing else runs.
 * 2. The bounds: +-c on every row, unless the joint's state puts a bound out of reach of
 *    any input sequence. Then the recovery bounds (recovery_bounds): the least violation
 *    any input achieves, velocity first, then angle (the limit of an exact L1 penalty on
 *    the state bounds): the inputs of a prefix are fixed to the extreme trajectory's
 *    (decelerate at the input bound), the state rows of that prefix are free, every later
 *    row keeps its hard bound. A row with lo == hi is an equality.
 * 3. PDAS (pdas): a primal-dual active-set method on the un-condensed QP, O(n) per
 *    iteration, from the caller's active set (the previous step's, shifted by the steps
 *    elapsed, its last step repeated at the end). All joints iterate together, so the
 *    chains of their factorisations overlap. It stops when the active set no longer
 *    changes: then every KKT condition holds for it and the answer is exact for that set.
 * 4. A joint PDAS does not settle goes to the dual active-set method (Goldfarb-Idnani,
 *    dual_joint), from the set PDAS stopped at, in the space of the rows,
 *
 *      z = z* - M lambda,   M = A H^-1 A^T (nc x nc, rank n),
 *
 *    lambda the rows' multipliers; the optimum is the z with lo_i <= z_i <= hi_i on every
 *    row, z_i at a bound and s_i lambda_i >= 0 on the active rows (s_i = +1 at hi, -1 at
 *    lo; an equality's multiplier has either sign), lambda_i = 0 elsewhere. From its warm
 *    start, reduced until its multipliers have the right signs, it adds the most
 *    violated row at a time, dropping a row first where its multiplier would change sign
 *    (a partial step). Its factor M[act, act] = U^T U (U upper triangular) grows by one
 *    forward substitution per added row and loses a row by deleting its column and
 *    restoring the triangle with Givens rotations: O(m^2) per change. At the end the
 *    multipliers of the final set are solved afresh and every KKT condition is checked.
 *
 * A joint the dual method does not solve either (an iteration limit, a failed final check,
 * no recovery possible) is reported; the caller solves it another way or falls back.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

enum {
    STATUS_FREE = 0,          /* the unconstrained optimum is feasible */
    STATUS_CONSTRAINED = 1,   /* solved, some rows active */
    STATUS_INFEASIBLE = -1,   /* no input meets every bound (after any recovery) */
    STATUS_ITERATION_LIMIT = -2,
    STATUS_INACCURATE = -3,   /* the final KKT check failed (round-off trouble) */
    STATUS_NO_RECOVERY = -4,  /* both angle bounds out of reach at once: no recovery plan */
    STATUS_REJECTED = -5,     /* certify: the given active set is not the optimum */
    STATUS_NONFINITE = -6,    /* the joint's state or reference is not finite */
};
/* Added to STATUS_CONSTRAINED for a recovery plan: which state bound is out of reach. */
#define RECOVERY_VELOCITY 4
#define RECOVERY_ANGLE 8

/* Warm-start flags, as DAQP's "sense": bit 0 active, bit 1 at the lower bound. */
#define FLAG_ACTIVE 1
#define FLAG_LOWER 2

/* A row whose Schur complement falls below this fraction of its diagonal is taken as
 * linearly dependent on the active rows. */
#define DEPENDENT_REL 1e-11

/* The work is short dense loops: on x86-64 (GCC) dual_joint, with every helper inlined
 * into it, is built twice, for AVX2+FMA machines and for any, and picked at load time. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define VECTOR_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define VECTOR_CLONES
#endif
#define HELPER static inline __attribute__((always_inline))

typedef struct {
    int n;          /* inputs per joint (the horizon) */
    double dt, u_max, q_max, qd_max;
    /* the stage cost 0.5 (w_q (q - r_q)^2 + w_v (v - r_v)^2 + w_u u^2) (the QP's cost,
     * halved); w_q < 0: not diagonal (a terminal weight), no PDAS */
    double w_q, w_v, w_u;
    int pdas_iter;  /* PDAS iterations before the dual method takes over (0: none) */
    double tol;     /* on bounds and multiplier signs, in the scaled rows */
} Plant;

/* What a call did, over all joints (for the caller's log line). */
typedef struct {
    int pdas;       /* PDAS iterations */
    int dual;       /* dual (Goldfarb-Idnani) iterations */
    int dual_joints; /* joints the dual method solved (PDAS did not settle, or none) */
} Counts;

/* One joint's problem and its PDAS workspace (arrays carved from one block, see
 * scratch_get). */
typedef struct {
    double q0, v0;
    double *zs;       /* nc: the unconstrained optimum in the scaled rows */
    double *ref;      /* 2n: the reference of steps 1..n (natural units) */
    double *lo, *hi;  /* nc: the row bounds (scaled rows; +-inf: a free row) */
    int *rows;        /* nc: the warm start's rows, signed: +-(row + 1) */
    int count;        /* of them */
    int recovery;     /* recovery_bounds' flags */
    int singular;     /* pdas_solve: -1 solved, else the step whose pivot is singular */
    int from;         /* pdas_solve: the first step whose variables changed since it last ran */
    int *state;       /* nc: PDAS: 0 free, +1 at hi, -1 at lo */
    int *released;    /* nc: how often pdas_release freed each variable */
    int *changed;     /* 2 nc: pdas_update's changes (row, to), before it applies them */
    double *lon, *hin; /* nc: the bounds in natural units */
    double *y;        /* nc: the solution of the current set, in natural units */
    double *yhat;     /* nc: the free variables' unconstrained values, the fixed ones' bounds */
    double *dinv;     /* nc: 1 / P_ii of a free variable, 0 of a fixed one */
    double *g;        /* 2n: the forward substitution of the dynamics residual of yhat */
    double *dblk;     /* 3n: inverse of each 2x2 pivot block (a, b, c of [[a, b], [b, c]]) */
    double *lblk;     /* 4n: the block factor's subdiagonal blocks L_k (row-major 2x2) */
    double *nu;       /* 2n: multipliers of the dynamics */
    int one_at_a_time; /* pdas_update: change only the largest (see there) */
    int stalls;        /* pdas_update: updates that left the number of changes the same */
    int last_changes;  /* how many asked to change in the last update */
} Joint;

typedef struct {
    const double *m;
    int nc, n;
    double primal_tol, dual_tol;
    int max_iter;
    double *lo, *hi;  /* nc: this joint's row bounds */
    int m_act;
    int *act;     /* active rows, in factor order (<= n) */
    double *sgn;  /* per row: +1 at hi, -1 at lo, 0 inactive */
    double *lam;  /* per row multiplier */
    double *u;    /* n x n upper factor of M[act, act] = U^T U, row-major */
    double *inv;  /* n: 1 / diagonal of U (no division on the substitutions' chains) */
    double *y;    /* n: U^-T M[act, p] (or the multipliers' right-hand side) */
    double *d;    /* n: M[act, act]^-1 M[act, p] */
    double *v;    /* nc: change of z per unit step */
    double *dense; /* nc x nc scratch: the warm set's M[W, W] while it is factored */
    int *rows;    /* nc scratch: the warm set's rows and signs (as +-(row + 1)) */
} Work;

/* Sum of a[i] b[i], four partial sums (the loop is latency-bound with one). */
HELPER double dot(const double *a, const double *b, int len)
{
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    int i = 0;
    for (; i + 4 <= len; i += 4) {
        s0 += a[i] * b[i];
        s1 += a[i + 1] * b[i + 1];
        s2 += a[i + 2] * b[i + 2];
        s3 += a[i + 3] * b[i + 3];
    }
    for (; i < len; i++)
        s0 += a[i] * b[i];
    return (s0 + s1) + (s2 + s3);
}

HELPER double target(const Work *w, int r)
{
    return w->sgn[r] > 0.0 ? w->hi[r] : w->lo[r];
}

HELPER int is_equality(const Work *w, int r)
{
    return w->lo[r] == w->hi[r];
}

/* y = U^-T b[0..m_act) (b overwritten). Column-wise: each step is an axpy on a row of U. */
HELPER void forward(Work *w, double *b)
{
    const int n = w->n, m = w->m_act;
    for (int k = 0; k < m; k++) {
        const double *uk = w->u + (size_t)k * n;
        const double yk = b[k] * w->inv[k];
        w->y[k] = yk;
        for (int i = k + 1; i < m; i++)
            b[i] -= uk[i] * yk;
    }
}

/* d = U^-1 y. */
HELPER void backward(Work *w)
{
    const int n = w->n, m = w->m_act;
    for (int i = m - 1; i >= 0; i--) {
        const double *ui = w->u + (size_t)i * n;
        w->d[i] = (w->y[i] - dot(ui + i + 1, w->d + i + 1, m - i - 1)) * w->inv[i];
    }
}

/* y = U^-T M[act, p]; returns M_pp - y.y (the Schur complement of row p). */
HELPER double forward_row(Work *w, int p, double *scratch)
{
    const double *mp = w->m + (size_t)p * w->nc;
    for (int k = 0; k < w->m_act; k++)
        scratch[k] = mp[w->act[k]];
    forward(w, scratch);
    return mp[p] - dot(w->y, w->y, w->m_act);
}

/* Put y (from forward_row) and sqrt(schur) in as the factor's new last column. */
HELPER void push_row(Work *w, int p, double s, double schur)
{
    const int n = w->n, m = w->m_act;
    for (int k = 0; k < m; k++)
        w->u[(size_t)k * n + m] = w->y[k];
    const double diag = sqrt(schur);
    w->u[(size_t)m * n + m] = diag;
    w->inv[m] = 1.0 / diag;
    w->act[w->m_act++] = p;
    w->sgn[p] = s;
}

/* Remove the k-th active row: delete column k of U, then Givens rotations on rows
 * (j, j+1), j = k.., zero the subdiagonal this leaves. */
HELPER void remove_row(Work *w, int k)
{
    const int n = w->n, m = w->m_act;
    const int r = w->act[k];
    w->sgn[r] = 0.0;
    w->lam[r] = 0.0;
    for (int i = 0; i < m; i++) {
        double *ui = w->u + (size_t)i * n;
        memmove(ui + k, ui + k + 1, sizeof(double) * (size_t)(m - 1 - k));
    }
    for (int j = k; j < m - 1; j++) {
        double *a = w->u + (size_t)j * n, *b = w->u + (size_t)(j + 1) * n;
        /* no overflow to fear: the entries are square roots of M's */
        const double h = sqrt(a[j] * a[j] + b[j] * b[j]);
        const double hinv = 1.0 / h;
        const double c = a[j] * hinv, s = b[j] * hinv;
        a[j] = h;
        w->inv[j] = hinv;
        b[j] = 0.0;
        for (int col = j + 1; col < m - 1; col++) {
            const double x = a[col], y = b[col];
            a[col] = c * x + s * y;
            b[col] = c * y - s * x;
        }
    }
    memmove(w->act + k, w->act + k + 1, sizeof(int) * (size_t)(m - 1 - k));
    w->m_act = m - 1;
}

/* Multipliers of the active set as equalities: M[act, act] lam = z*[act] - target. */
HELPER void solve_multipliers(Work *w, const double *zs, double *scratch)
{
    for (int i = 0; i < w->m_act; i++) {
        const int r = w->act[i];
        scratch[i] = zs[r] - target(w, r);
    }
    forward(w, scratch);
    backward(w);
    for (int i = 0; i < w->m_act; i++)
        w->lam[w->act[i]] = w->d[i];
}

/* z = z* - M[:, act] lam[act] (M symmetric: rows of M, each an axpy). */
HELPER void primal_from_multipliers(Work *w, const double *zs, double *z)
{
    const int nc = w->nc;
    memcpy(z, zs, sizeof(double) * (size_t)nc);
    for (int i = 0; i < w->m_act; i++) {
        const int r = w->act[i];
        const double li = w->lam[r];
        const double *mr = w->m + (size_t)r * nc;
        for (int k = 0; k < nc; k++)
            z[k] -= li * mr[k];
    }
}

/* Factor the rows w->rows[0..count) (signed: +-(row + 1)) as the active set in one dense
 * Cholesky (right-looking: each pivot's update of the rows below is a run of axpys), a
 * row whose pivot shows it dependent on the rows before it is left out. Replaces the
 * active set. */
HELPER void factor_rows(Work *w, int count)
{
    const int n = w->n, nc = w->nc;
    double *g = w->dense;
    int idx[count > 0 ? count : 1];
    for (int i = 0; i < count; i++)
        idx[i] = abs(w->rows[i]) - 1;
    for (int i = 0; i < count; i++) {
        const double *mr = w->m + (size_t)idx[i] * nc;
        double *gi = g + (size_t)i * count;
        for (int j = i; j < count; j++)
            gi[j] = mr[idx[j]];
    }
    int kept[count > 0 ? count : 1];
    int m = 0;
    for (int k = 0; k < count; k++) {
        double *gk = g + (size_t)k * count;
        const double piv = gk[k];
        if (m >= n || !(piv > DEPENDENT_REL * w->m[(size_t)idx[k] * nc + idx[k]]))
            continue; /* dependent: no update from it, and it is not kept */
        const double diag = sqrt(piv), inv = 1.0 / diag;
        gk[k] = diag;
        for (int j = k + 1; j < count; j++)
            gk[j] *= inv;
        for (int i = k + 1; i < count; i++) {
            const double l = gk[i];
            double *gi = g + (size_t)i * count;
            for (int j = i; j < count; j++)
                gi[j] -= l * gk[j];
        }
        kept[m++] = k;
    }
    /* the kept rows' factor into U (rows and columns of the dependent ones left out) */
    for (int a = 0; a < m; a++) {
        const double *gk = g + (size_t)kept[a] * count;
        double *ua = w->u + (size_t)a * n;
        for (int b = a; b < m; b++)
            ua[b] = gk[kept[b]];
        w->inv[a] = 1.0 / ua[a];
        const int r = idx[kept[a]];
        w->act[a] = r;
        w->sgn[r] = w->rows[kept[a]] > 0 ? 1.0 : -1.0;
    }
    w->m_act = m;
}

/* The active row whose multiplier has the wrong sign by the most, or -1. */
HELPER int worst_multiplier(const Work *w, double tol)
{
    int worst = -1;
    double worst_value = -tol;
    for (int i = 0; i < w->m_act; i++) {
        const int r = w->act[i];
        if (is_equality(w, r))
            continue;
        const double value = w->sgn[r] * w->lam[r];
        if (value < worst_value) {
            worst_value = value;
            worst = i;
        }
    }
    return worst;
}

/* Recovery bounds of one joint from its state (q0, v0), in the scaled rows of lo/hi
 * (which hold the hard bounds +-c on entry). Returns 0 (the hard bounds are reachable),
 * RECOVERY_VELOCITY and/or RECOVERY_ANGLE, or STATUS_NO_RECOVERY.
 *
 * The extreme trajectories: vlow_i = max(v0 - a dt i, vmin_i) is the lowest velocity any
 * input sequence reaches at step i without breaking the least-violated velocity bound
 * vmin_i = min(-qd_max, v0 + a dt i) (Lipschitz sequences are closed under max), and since
 * the angle is increasing in every velocity (exact ZOH: q_{i+1} = q_i + dt (v_i + v_{i+1})
 * / 2), its angles qlow_i are the lowest reachable too. So the least violation of
 * "v_i <= qd_max" is v0 - a dt i where that exceeds qd_max, which forces u_0..u_{i-1} to
 * -a; and the least violation of "q_i <= q_max" given the velocities is qlow_i where that
 * exceeds q_max, which forces v_1..v_i to vlow (the inputs to its differences). Mirrored
 * for the lower bounds. The forced inputs become equality rows; the state rows of the
 * forced prefix are free (their values follow from the inputs); later rows keep +-c. */
static int recovery_bounds(const Plant *pl, double q0, double v0, double *lo, double *hi)
{
    const int n = pl->n;
    const double a = pl->u_max, dt = pl->dt, qb = pl->q_max, vb = pl->qd_max;
    const double c = pl->u_max;
    int flags = 0;
    int prefix = 0;      /* forced inputs u_0 .. u_{prefix-1} */
    int angle_side = 0;  /* +1: the upper angle bound is out of reach, -1: the lower */
    /* velocity: rows i = 1.. while the extreme still exceeds the bound */
    int velocity_prefix = 0;
    /* "out of reach" beyond the solvers' tolerance (tol, in the scaled rows): within it
     * the hard QP counts as feasible, as the KKT checks count it */
    const double vb_t = vb + pl->tol * vb / c, qb_t = qb + pl->tol * qb / c;
    for (int i = 1; i <= n && (v0 - a * dt * i > vb_t || v0 + a * dt * i < -vb_t); i++)
        velocity_prefix = i;
    if (velocity_prefix > 0)
        flags |= RECOVERY_VELOCITY;
    /* angle: a quick test first (the sampled extreme never passes the continuous-time
     * stopping point), then the trajectory */
    const double reach_up = q0 + (v0 > 0.0 ? v0 * v0 / (2.0 * a) : 0.0);
    const double reach_down = q0 - (v0 < 0.0 ? v0 * v0 / (2.0 * a) : 0.0);
    int up_prefix = 0, down_prefix = 0;
    if (reach_up > qb_t || reach_down < -qb_t) {
        double ql = q0, qh = q0, vl = v0, vh = v0;
        for (int i = 1; i <= n; i++) {
            const double reach = a * dt * i;
            const double vmin = fmin(-vb, v0 + reach), vmax = fmax(vb, v0 - reach);
            const double vl1 = fmax(v0 - reach, vmin), vh1 = fmin(v0 + reach, vmax);
            ql += 0.5 * dt * (vl + vl1);
            qh += 0.5 * dt * (vh + vh1);
            vl = vl1;
            vh = vh1;
            if (ql > qb_t)
                up_prefix = i;
            if (qh < -qb_t)
                down_prefix = i;
        }
    }
    if (up_prefix > 0 && down_prefix > 0)
        return STATUS_NO_RECOVERY;
    if (up_prefix > 0 || down_prefix > 0) {
        flags |= RECOVERY_ANGLE;
        angle_side = up_prefix > 0 ? 1 : -1;
    }
    if (!flags)
        return 0;
    prefix = velocity_prefix;
    if (up_prefix > prefix)
        prefix = up_prefix;
    if (down_prefix > prefix)
        prefix = down_prefix;
    /* the forced inputs: the extreme trajectory's (for velocity alone: decelerate) */
    double v = v0;
    for (int j = 0; j < prefix; j++) {
        const double reach = a * dt * (j + 1);
        double v1;
        if (angle_side > 0)
            v1 = fmax(v0 - reach, fmin(-vb, v0 + reach));
        else if (angle_side < 0)
            v1 = fmin(v0 + reach, fmax(vb, v0 - reach));
        else
            v1 = v0 > 0.0 ? v0 - reach : v0 + reach;
        double uj = (v1 - v) / dt;
        uj = uj > a ? a : (uj < -a ? -a : uj);
        lo[j] = hi[j] = uj * (c / a);
        v = v1;
        lo[n + 2 * j] = lo[n + 2 * j + 1] = -INFINITY;
        hi[n + 2 * j] = hi[n + 2 * j + 1] = INFINITY;
    }
    return flags;
}

static void hard_bounds(int nc, double c, double *lo, double *hi)
{
    for (int i = 0; i < nc; i++) {
        lo[i] = -c;
        hi[i] = c;
    }
}


/* --- PDAS: a primal-dual active-set method on the un-condensed QP ---------------------
 *
 * Variables per step k: u_k, q_{k+1}, v_{k+1} (the rows of the condensed QP: input k,
 * angle and velocity of step k+1), cost 0.5 y^T P y + p^T y with P diagonal, the
 * dynamics E y = e as equalities (ZOH: q_{k+1} = q_k + dt v_k + dt^2/2 u_k, v_{k+1} =
 * v_k + dt u_k), every bound a simple bound on one variable. For an active set (each
 * variable free or fixed at a bound) the KKT system reduces to S nu = E yhat - e with
 * S = E D E^T (D: 1/P_ii of the free variables, 0 of the fixed): block tridiagonal with
 * 2x2 blocks, factored in O(n). Then y = yhat - D E^T nu and the fixed variables'
 * multipliers -s_i (P y + p + E^T nu)_i. One PDAS iteration fixes every free variable
 * beyond a bound and frees every fixed one whose multiplier has the wrong sign; when
 * nothing changes, every KKT condition holds (to the tolerances) and the answer is exact
 * for that set. PDAS can cycle: after pdas_iter iterations the dual method takes over. */

/* The step a row belongs to (input k, or the state of step k + 1): its variables are
 * step k's in pdas_solve. */
HELPER int row_step(int n, int i)
{
    return i < n ? i : (i - n) / 2;
}

/* Which fixed variable of step k's dynamics rows to free (their fixings are dependent):
 * its input first (the state bounds then set it), then its velocity, its angle, the step
 * before's; a variable freed before goes after those never freed (the input freed once
 * and fixed again says the state's fixing was the wrong one). -1 if there is none. */
HELPER int pdas_release_pick(const Joint *a, int n, int k)
{
    const int order[5] = {k, n + 2 * k + 1, n + 2 * k, k > 0 ? n + 2 * k - 1 : -1,
                          k > 0 ? n + 2 * k - 2 : -1};
    int best = -1;
    for (int t = 0; t < 5; t++) {
        const int i = order[t];
        if (i >= 0 && a->state[i] != 0 && a->lon[i] != a->hin[i]
            && (best < 0 || a->released[i] < a->released[best]))
            best = i;
    }
    return best;
}

/* Free row `best`; the factor is stale from its step on. */
HELPER void pdas_release_row(Joint *a, int n, int best)
{
    a->state[best] = 0;
    a->released[best]++;
    const int k_best = row_step(n, best);
    a->from = k_best < a->from ? k_best : a->from;
}

/* Free one fixed variable of step k's dynamics rows; 0 if there is none. */
HELPER int pdas_release(Joint *a, int n, int k)
{
    const int best = pdas_release_pick(a, n, k);
    if (best < 0)
        return 0;
    pdas_release_row(a, n, best);
    return 1;
}

/* Solve the equality-constrained QP of each joint's current PDAS state, all joints at
 * once: the block factorisation is a chain of n dependent 2x2 steps per joint, and with
 * the joints in the inner loop their chains overlap. Sets each joint's `singular`: -1
 * solved, else the step k whose pivot block is singular (the fixed variables leave a
 * dynamics row of step k without a free variable: they are dependent). */
static void pdas_solve(Joint **js, int count, const Plant *pl)
{
    const int n = pl->n;
    const double dt = pl->dt, c = 0.5 * pl->dt * pl->dt;
    const double inv_w[3] = {1.0 / pl->w_u, 1.0 / pl->w_q, 1.0 / pl->w_v};
    double prev_q[count], prev_v[count], prev_dq[count], prev_dv[count];
    double wa_prev[count], wb_prev[count], d0[count], d1[count], d2[count];
    int first = n;
    for (int m = 0; m < count; m++) {
        Joint *a = js[m];
        a->singular = -1;
        /* the factor of the steps before a->from is still that of this set: resume there,
         * from what that step left (or from x0) */
        const int k = a->from;
        first = k < first ? k : first;
        if (k == 0) {
            prev_q[m] = a->q0, prev_v[m] = a->v0, prev_dq[m] = prev_dv[m] = 0.0;
            wa_prev[m] = wb_prev[m] = d0[m] = d1[m] = d2[m] = 0.0;
        } else {
            const int iq = n + 2 * (k - 1), iv = iq + 1;
            prev_q[m] = a->yhat[iq], prev_v[m] = a->yhat[iv];
            prev_dq[m] = a->dinv[iq], prev_dv[m] = a->dinv[iv];
            wa_prev[m] = a->g[2 * (k - 1)], wb_prev[m] = a->g[2 * (k - 1) + 1];
            d0[m] = a->dblk[3 * (k - 1)], d1[m] = a->dblk[3 * (k - 1) + 1];
            d2[m] = a->dblk[3 * (k - 1) + 2];
        }
    }
    /* the dynamics residual of yhat and the block LDL^T, the forward substitution
     * folded in */
    for (int k = first; k < n; k++) {
        const int iu = k, iq = n + 2 * k, iv = iq + 1;
        for (int m = 0; m < count; m++) {
            Joint *a = js[m];
            if (a->singular >= 0 || k < a->from)
                continue;
          redo:;
            /* this step's variables: 1 / P_ii if free, and the value they take without
             * the dynamics (their reference, or their bound) */
            const int su = a->state[iu], sq = a->state[iq], sv = a->state[iv];
            const double du = su ? 0.0 : inv_w[0], dq = sq ? 0.0 : inv_w[1];
            const double dv = sv ? 0.0 : inv_w[2];
            a->dinv[iu] = du, a->dinv[iq] = dq, a->dinv[iv] = dv;
            a->yhat[iu] = su > 0 ? a->hin[iu] : (su < 0 ? a->lon[iu] : 0.0);
            a->yhat[iq] = sq > 0 ? a->hin[iq] : (sq < 0 ? a->lon[iq] : a->ref[2 * k]);
            a->yhat[iv] = sv > 0 ? a->hin[iv] : (sv < 0 ? a->lon[iv] : a->ref[2 * k + 1]);
            const double pdq = prev_dq[m], pdv = prev_dv[m];
            const double ga = a->yhat[iq] - prev_q[m] - dt * prev_v[m] - c * a->yhat[iu];
            const double gb = a->yhat[iv] - prev_v[m] - dt * a->yhat[iu];
            /* S_kk */
            double s00 = du * c * c + dq + pdq + dt * dt * pdv;
            double s01 = du * c * dt + dt * pdv;
            double s11 = du * dt * dt + dv + pdv;
            double wa = ga, wb = gb;
            if (k > 0) {
                /* S_{k,k-1} = [[-pdq, -dt pdv], [0, -pdv]]; L_k = S_{k,k-1} D_{k-1}^-1 */
                const double b00 = -pdq, b01 = -dt * pdv, b11 = -pdv;
                const double l00 = b00 * d0[m] + b01 * d1[m], l01 = b00 * d1[m] + b01 * d2[m];
                const double l10 = b11 * d1[m], l11 = b11 * d2[m];
                double *lk = a->lblk + 4 * k;
                lk[0] = l00, lk[1] = l01, lk[2] = l10, lk[3] = l11;
                /* D_k = S_kk - L_k S_{k,k-1}^T */
                s00 -= l00 * b00 + l01 * b01;
                s01 -= l01 * b11;
                s11 -= l11 * b11;
                wa -= l00 * wa_prev[m] + l01 * wb_prev[m];
                wb -= l10 * wa_prev[m] + l11 * wb_prev[m];
            }
            const double det = s00 * s11 - s01 * s01;
            if (!(det > 1e-13 * (s00 * s11)) || !(s00 > 0.0)) {
                /* a variable of this very step to free: free it and factor the step
                 * again (the warm start's tail often fixes a dependent pair or two); one
                 * of the step before: the next iteration, from there */
                const int r = pdas_release_pick(a, n, k);
                if (r >= 0 && row_step(n, r) == k) {
                    pdas_release_row(a, n, r);
                    goto redo;
                }
                a->singular = k;
                continue;
            }
            const double idet = 1.0 / det;
            d0[m] = s11 * idet, d1[m] = -s01 * idet, d2[m] = s00 * idet;
            double *dk = a->dblk + 3 * k;
            dk[0] = d0[m], dk[1] = d1[m], dk[2] = d2[m];
            a->g[2 * k] = wa, a->g[2 * k + 1] = wb;
            wa_prev[m] = wa, wb_prev[m] = wb;
            prev_q[m] = a->yhat[iq], prev_v[m] = a->yhat[iv], prev_dq[m] = dq, prev_dv[m] = dv;
        }
    }
    /* backward: nu_k = D_k^-1 w_k - L_{k+1}^T nu_{k+1} (prev_q, prev_v hold nu_{k+1}) */
    for (int m = 0; m < count; m++)
        prev_q[m] = prev_v[m] = 0.0;
    for (int k = n - 1; k >= 0; k--) {
        for (int m = 0; m < count; m++) {
            Joint *a = js[m];
            if (a->singular >= 0)
                continue;
            const double *dk = a->dblk + 3 * k;
            double ta = dk[0] * a->g[2 * k] + dk[1] * a->g[2 * k + 1];
            double tb = dk[1] * a->g[2 * k] + dk[2] * a->g[2 * k + 1];
            if (k < n - 1) {
                const double *l = a->lblk + 4 * (k + 1);
                ta -= l[0] * prev_q[m] + l[2] * prev_v[m];
                tb -= l[1] * prev_q[m] + l[3] * prev_v[m];
            }
            a->nu[2 * k] = prev_q[m] = ta;
            a->nu[2 * k + 1] = prev_v[m] = tb;
        }
    }
}

/* One PDAS update of a solved joint: fix every free variable beyond a bound, free every
 * fixed one whose multiplier has the wrong sign; once their number rises, or twice stays
 * the same (PDAS may be cycling), only the largest of them, from then on (which stops
 * most cycles). A switching point of a bang-bang plan moving back by a step per update
 * keeps the number the same; all at once, it moves a step per iteration, not per two.
 * Returns how many asked to change (0: every KKT condition holds to tol, in the scaled
 * rows' units). */
static int pdas_update(Joint *a, const Plant *pl, double tol)
{
    const int n = pl->n;
    const double sq = pl->u_max / pl->q_max, sv = pl->u_max / pl->qd_max;
    const double isq = pl->q_max / pl->u_max, isv = pl->qd_max / pl->u_max;
    const double pw[3] = {pl->w_u, pl->w_q, pl->w_v};
    const double sc[3] = {1.0, sq, sv}, isc[3] = {1.0, isq, isv};
    const double dt = pl->dt, c = 0.5 * pl->dt * pl->dt;
    int changes = 0, pick = -1, pick_state = 0;
    double pick_size = 0.0;
    int *list = a->changed; /* the rows that ask to change, and to what */
    for (int k = 0; k < n; k++) {
        /* the step's input, angle and velocity: row and unconstrained value; E^T nu and y
         * (the solution of the set) for them */
        const int rows[3] = {k, n + 2 * k, n + 2 * k + 1};
        const double unc[3] = {0.0, a->ref[2 * k], a->ref[2 * k + 1]};
        const double a0 = a->nu[2 * k], b0 = a->nu[2 * k + 1];
        const double a1 = k + 1 < n ? a->nu[2 * k + 2] : 0.0;
        const double b1 = k + 1 < n ? a->nu[2 * k + 3] : 0.0;
        const double etn[3] = {-c * a0 - dt * b0, a0 - a1, b0 - dt * a1 - b1};
        for (int t = 0; t < 3; t++) {
            const int i = rows[t], st = a->state[i];
            const double lo = a->lon[i], hi = a->hin[i];
            const double y = a->yhat[i] - a->dinv[i] * etn[t];
            a->y[i] = y;
            /* free: how far beyond a bound; fixed: the multiplier -s (P y + p + E^T nu)_i in
             * the rows' units (the rows' multiplier is this one over the row's scale).
             * Computed either way, so that the no-change case takes no branch. */
            const double over = (y - hi) * sc[t], under = (lo - y) * sc[t];
            const double at = st > 0 ? hi : lo;
            const double mult = -st * (pw[t] * (at - unc[t]) + etn[t]) * isc[t];
            const int fix_hi = st == 0 && over > tol;
            const int fix_lo = st == 0 && !(over > tol) && under > tol;
            const int release = st != 0 && lo != hi && mult < -tol; /* equalities stay */
            if (!(fix_hi | fix_lo | release))
                continue;
            const int to = fix_hi ? 1 : (fix_lo ? -1 : 0);
            const double size = fix_hi ? over : (fix_lo ? under : -mult);
            list[2 * changes] = i, list[2 * changes + 1] = to;
            changes++;
            if (size > pick_size)
                pick = i, pick_state = to, pick_size = size;
        }
    }
    /* all at once until then, then only the largest, from then on */
    if (changes > a->last_changes || (changes == a->last_changes && ++a->stalls >= 2))
        a->one_at_a_time = 1;
    a->last_changes = changes;
    const int apply = a->one_at_a_time ? (pick >= 0) : changes;
    for (int m = 0; m < apply; m++) {
        const int i = a->one_at_a_time ? pick : list[2 * m];
        a->state[i] = a->one_at_a_time ? pick_state : list[2 * m + 1];
        const int k = row_step(n, i);
        a->from = k < a->from ? k : a->from;
    }
    return changes;
}

/* PDAS for the `count` joints in js, from the warm sets in their rows; returns how many
 * settled, moved to the front of js (their y is the optimum); the others did not within
 * pl->pdas_iter iterations. */
static int pdas(Joint **js, int count, const Plant *pl, double tol, Counts *counts)
{
    const int n = pl->n, nc = 3 * n;
    const double isq = pl->q_max / pl->u_max, isv = pl->qd_max / pl->u_max;
    for (int m = 0; m < count; m++) {
        Joint *a = js[m];
        for (int i = 0; i < n; i++)
            a->lon[i] = a->lo[i], a->hin[i] = a->hi[i];
        for (int i = n; i < nc; i += 2) {
            a->lon[i] = a->lo[i] * isq, a->hin[i] = a->hi[i] * isq;
            a->lon[i + 1] = a->lo[i + 1] * isv, a->hin[i + 1] = a->hi[i + 1] * isv;
        }
        memset(a->state, 0, sizeof(int) * (size_t)nc);
        memset(a->released, 0, sizeof(int) * (size_t)nc);
        for (int r = 0; r < a->count; r++)
            a->state[abs(a->rows[r]) - 1] = a->rows[r] > 0 ? 1 : -1;
        if (a->count == 0) {
            /* nothing to start from: the inputs the unconstrained optimum puts beyond their
             * bound (fixing its states too, as a first PDAS iteration would, mostly fixes
             * dependent pairs and cycles) */
            for (int i = 0; i < n; i++)
                a->state[i] = a->zs[i] > a->hi[i] ? 1 : (a->zs[i] < a->lo[i] ? -1 : 0);
        }
        a->from = 0;
        a->one_at_a_time = 0;
        a->stalls = 0;
        a->last_changes = 3 * n + 1;
    }
    int settled = 0; /* js[0..settled) settled, js[settled..active) still iterating */
    int active = count;
    for (int it = 0; it < pl->pdas_iter && active > settled; it++) {
        pdas_solve(js + settled, active - settled, pl);
        counts->pdas += active - settled;
        for (int m = settled; m < active; m++)
            js[m]->from = n; /* lowered by whatever changes next */
        for (int m = settled; m < active; m++) {
            Joint *a = js[m];
            int keep = 1;
            if (a->singular >= 0)
                keep = pdas_release(a, n, a->singular) ? 1 : -1;
            else if (!pdas_update(a, pl, tol))
                keep = 0;
            if (keep == 0) { /* settled: to the front */
                js[m] = js[settled];
                js[settled++] = a;
            } else if (keep < 0) { /* no way on: to the back, out of the iteration */
                js[m--] = js[--active];
                js[active] = a;
            }
        }
    }
    return settled;
}

/* Phase one of a joint: 1 if it needs a solve (its bounds and warm rows set), else its
 * status (STATUS_FREE: its inputs are zs[0..n)) minus 2 (so that every value but 1 is a
 * final answer: see run). */
static int prepare_joint(Joint *jt, const Plant *pl, const int *warm, int shift, int strict,
                         double tol)
{
    const int n = pl->n, nc = 3 * n;
    const double c = pl->u_max;
    hard_bounds(nc, c, jt->lo, jt->hi);
    jt->count = 0;
    jt->recovery = 0;
    if (!strict) {
        double largest = 0.0;
        for (int i = 0; i < nc; i++) {
            const double a = fabs(jt->zs[i]);
            largest = a > largest ? a : largest;
        }
        if (largest <= c + tol)
            return STATUS_FREE - 2;
    }
    jt->recovery = recovery_bounds(pl, jt->q0, jt->v0, jt->lo, jt->hi);
    if (jt->recovery < 0)
        return jt->recovery - 2;
    /* the start: the forced inputs (equalities), then the rows flagged active in the warm
     * start, shifted by `shift` steps (row k of step i was row k of step i + shift; past
     * the old horizon, its last step: what held there most likely holds one step on) */
    for (int i = 0; i < n; i++)
        if (jt->lo[i] == jt->hi[i])
            jt->rows[jt->count++] = i + 1;
    for (int i = 0; i < nc; i++) {
        const int k = i < n ? i : (i - n) / 2;
        const int k_from = k + shift < n ? k + shift : n - 1;
        const int from = i < n ? k_from : n + 2 * k_from + (i - n) % 2;
        if (shift >= n || !(warm[from] & FLAG_ACTIVE) || jt->lo[i] == jt->hi[i])
            continue;
        const int lower = warm[from] & FLAG_LOWER;
        if (!isfinite(lower ? jt->lo[i] : jt->hi[i]))
            continue;
        jt->rows[jt->count++] = lower ? -(i + 1) : i + 1;
    }
    return 1;
}

/* The dual method (Goldfarb-Idnani) for one joint from its warm rows; strict: take them
 * as they are (no drops, no adds) and only check them. Writes the final active set into
 * flags (DAQP sense) and the inputs into z[0..n) (z: all nc rows). */
VECTOR_CLONES static int dual_joint(Work *w, Joint *jt, int strict, double *z, double *scratch,
                                    int *flags, Counts *counts)
{
    const int nc = w->nc, n = w->n;
    const double *zs = jt->zs;
    w->lo = jt->lo;
    w->hi = jt->hi;
    w->rows = jt->rows;
    w->m_act = 0;
    memset(w->sgn, 0, sizeof(double) * (size_t)nc);
    memset(w->lam, 0, sizeof(double) * (size_t)nc);
    counts->dual_joints++;
    /* a row dependent on the others is left out (the final check covers it) */
    factor_rows(w, jt->count);
    /* drop the worst wrong-signed multiplier until every one has the right sign */
    for (;;) {
        solve_multipliers(w, zs, scratch);
        const int worst = worst_multiplier(w, 0.0);
        if (worst < 0)
            break;
        if (strict)
            break; /* the final check says so */
        remove_row(w, worst);
    }
    primal_from_multipliers(w, zs, z);

    int it = 0;
    for (;;) {
        int p = -1;
        double most = w->primal_tol;
        for (int i = 0; i < nc; i++) {
            if (w->sgn[i] != 0.0)
                continue;
            const double excess = fmax(z[i] - w->hi[i], w->lo[i] - z[i]);
            if (excess > most) {
                most = excess;
                p = i;
            }
        }
        if (p < 0)
            break;
        if (strict) {
            counts->dual += it;
            return STATUS_REJECTED;
        }
        const double sp = z[p] > w->hi[p] ? 1.0 : -1.0;
        const double bp = sp > 0.0 ? w->hi[p] : w->lo[p];
        for (;;) {
            if (++it > w->max_iter) {
                counts->dual += it - 1;
                return STATUS_ITERATION_LIMIT;
            }
            const double schur = forward_row(w, p, scratch);
            backward(w);
            const double *mp = w->m + (size_t)p * nc;
            /* n independent rows already fix every input: p depends on them */
            const double t_full = w->m_act < n && schur > DEPENDENT_REL * mp[p]
                                      ? sp * (z[p] - bp) / schur : INFINITY;
            double t_drop = INFINITY;
            int k_drop = -1;
            for (int k = 0; k < w->m_act; k++) {
                const int r = w->act[k];
                if (is_equality(w, r))
                    continue;
                const double q = w->sgn[r] * sp * w->d[k];
                if (q > 0.0) {
                    const double t = w->sgn[r] * w->lam[r] / q;
                    if (t < t_drop) {
                        t_drop = t;
                        k_drop = k;
                    }
                }
            }
            if (isinf(t_full) && isinf(t_drop)) {
                counts->dual += it;
                return STATUS_INFEASIBLE;
            }
            double t = t_full <= t_drop ? t_full : t_drop;
            if (t < 0.0)
                t = 0.0;
            /* v = M[:, p] - M[:, act] d; z -= sp t v */
            memcpy(w->v, mp, sizeof(double) * (size_t)nc);
            for (int k = 0; k < w->m_act; k++) {
                const double dk = w->d[k];
                const double *mr = w->m + (size_t)w->act[k] * nc;
                for (int i = 0; i < nc; i++)
                    w->v[i] -= dk * mr[i];
            }
            const double step = sp * t;
            for (int i = 0; i < nc; i++)
                z[i] -= step * w->v[i];
            w->lam[p] += step;
            for (int k = 0; k < w->m_act; k++)
                w->lam[w->act[k]] -= step * w->d[k];
            if (t_full <= t_drop) {
                /* y still holds U^-T M[act, p] from forward_row */
                push_row(w, p, sp, schur);
                z[p] = bp;
                break;
            }
            remove_row(w, k_drop);
        }
    }
    counts->dual += it;

    /* Exact multipliers and primal of the final set (the start's are that already), then
     * every KKT condition. */
    if (it > 0) {
        solve_multipliers(w, zs, scratch);
        primal_from_multipliers(w, zs, z);
    }
    if (worst_multiplier(w, w->dual_tol) >= 0)
        return strict ? STATUS_REJECTED : STATUS_INACCURATE;
    for (int i = 0; i < nc; i++)
        if (!(z[i] <= w->hi[i] + w->primal_tol && z[i] >= w->lo[i] - w->primal_tol))
            return strict ? STATUS_REJECTED : STATUS_INACCURATE;
    memset(flags, 0, sizeof(int) * (size_t)nc);
    for (int k = 0; k < w->m_act; k++)
        flags[w->act[k]] = w->sgn[w->act[k]] > 0.0 ? FLAG_ACTIVE : FLAG_ACTIVE | FLAG_LOWER;
    return STATUS_CONSTRAINED + jt->recovery;
}

static int check_buffer(const Py_buffer *b, Py_ssize_t bytes, const char *name)
{
    if (b->len != bytes) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd bytes, got %zd", name, bytes, b->len);
        return 0;
    }
    return 1;
}

static int check_plant(const Plant *pl)
{
    if (!(pl->dt > 0.0 && pl->u_max > 0.0 && pl->q_max > 0.0 && pl->qd_max > 0.0
          && isfinite(pl->dt) && isfinite(pl->u_max) && isfinite(pl->q_max)
          && isfinite(pl->qd_max))) {
        PyErr_SetString(PyExc_ValueError, "dt and the bounds must be finite and > 0");
        return 0;
    }
    return 1;
}

/* The buffers: one block, kept between calls and grown for a larger problem (a call runs
 * under the GIL, so one block serves every call). */
#define MAX_JOINTS 16

typedef struct {
    Work w;
    Joint joints[MAX_JOINTS];
    double *z, *scratch;
} Scratch;

static double *scratch_block = NULL;
static size_t scratch_doubles = 0;

static int scratch_get(Scratch *s, int n, int nc, int joints)
{
    /* Work: sgn lam v z scratch (nc each), dense (nc^2), u (n^2), inv y d (n), act (n
     * ints), per joint: zs lo hi lon hin y yhat dinv (nc), ref g nu (2n), dblk (3n), lblk
     * (4n), rows state released (nc ints: an int takes a double's room), changed (2 nc
     * ints) */
    const size_t per_joint = 12 * (size_t)nc + 13 * (size_t)n;
    const size_t need = 5 * (size_t)nc + (size_t)nc * nc + (size_t)n * n + 4 * (size_t)n
                        + (size_t)joints * per_joint;
    if (need > scratch_doubles) {
        double *block = malloc(sizeof(double) * need);
        if (!block) {
            PyErr_NoMemory();
            return 0;
        }
        free(scratch_block);
        scratch_block = block;
        scratch_doubles = need;
    }
    double *p = scratch_block;
    memset(&s->w, 0, sizeof(s->w));
    s->w.sgn = p, p += nc;
    s->w.lam = p, p += nc;
    s->w.v = p, p += nc;
    s->z = p, p += nc;
    s->scratch = p, p += nc;
    s->w.dense = p, p += (size_t)nc * nc;
    s->w.u = p, p += (size_t)n * n;
    s->w.inv = p, p += n;
    s->w.y = p, p += n;
    s->w.d = p, p += n;
    s->w.act = (int *)p, p += n;
    for (int j = 0; j < joints; j++) {
        Joint *jt = &s->joints[j];
        memset(jt, 0, sizeof(*jt));
        jt->zs = p, p += nc;
        jt->lo = p, p += nc;
        jt->hi = p, p += nc;
        jt->lon = p, p += nc;
        jt->hin = p, p += nc;
        jt->y = p, p += nc;
        jt->yhat = p, p += nc;
        jt->dinv = p, p += nc;
        jt->ref = p, p += 2 * n;
        jt->g = p, p += 2 * n;
        jt->nu = p, p += 2 * n;
        jt->dblk = p, p += 3 * n;
        jt->lblk = p, p += 4 * n;
        jt->rows = (int *)p, p += nc;
        jt->state = (int *)p, p += nc;
        jt->released = (int *)p, p += nc;
        jt->changed = (int *)p, p += nc;  /* 2 nc ints */
    }
    return 1;
}

/* The joint's unconstrained optimum in the rows: zs[0..n) = U* = K_x x0 + K_r r (kx_t, kr_t
 * are K_x and K_r transposed), zs[n + 2k], zs[n + 2k + 1] the angle and velocity of step
 * k + 1 under U* (the ZOH recursion), scaled as the rows are; ref_j gets the joint's
 * reference of steps 1..n. 0 if the joint's state or any reference row (row 0 too: a NaN
 * anywhere is bad input) is not finite. */
static int unconstrained(const Plant *pl, const double *kx_t, const double *kr_t,
                         const double *x0, const double *ref, int joints, int j, Joint *jt)
{
    const int n = pl->n;
    const double q0 = x0[2 * j], v0 = x0[2 * j + 1];
    double *zs = jt->zs, *ref_j = jt->ref;
    jt->q0 = q0, jt->v0 = v0;
    int finite = isfinite(q0) && isfinite(v0);
    for (int i = 0; i <= n; i++) {
        const double *r = ref + ((size_t)i * joints + j) * 2;
        finite &= isfinite(r[0]) && isfinite(r[1]);
        if (i > 0)
            ref_j[2 * (i - 1)] = r[0], ref_j[2 * (i - 1) + 1] = r[1];
    }
    if (!finite)
        return 0;
    for (int i = 0; i < n; i++)
        zs[i] = kx_t[i] * q0 + kx_t[n + i] * v0;
    for (int c = 0; c < 2 * n; c++) {
        const double rc = ref_j[c];
        const double *col = kr_t + (size_t)c * n;
        for (int i = 0; i < n; i++)
            zs[i] += col[i] * rc;
    }
    const double dt = pl->dt, half = 0.5 * dt * dt;
    const double sq = pl->u_max / pl->q_max, sv = pl->u_max / pl->qd_max;
    double q = q0, v = v0;
    for (int k = 0; k < n; k++) {
        q += dt * v + half * zs[k];
        v += dt * zs[k];
        zs[n + 2 * k] = q * sq;
        zs[n + 2 * k + 1] = v * sv;
    }
    return 1;
}

/* Joint j's inputs (the first n of z), clipped to +-u_max (round-off may leave them a hair
 * above it), into column j of u (n x joints). */
static void write_inputs(double *u, int joints, int j, int n, double u_max, const double *z)
{
    for (int i = 0; i < n; i++)
        u[(size_t)i * joints + j] = z[i] > u_max ? u_max : (z[i] < -u_max ? -u_max : z[i]);
}

/* Every joint of one call (see solve_doc); returns the number of constrained joints. */
static int solve_all(Scratch *sc, const Plant *plp, int joints, const double *x0,
                     const double *ref, const double *kx_t, const double *kr_t,
                     const int *warm, int shift, int strict, double tol, double *u, int *wout,
                     int *status, Counts *counts)
{
    const Plant pl = *plp;
    const int n = pl.n, nc = 3 * n;
    int constrained = 0;
    Joint *pending[MAX_JOINTS];
    int n_pending = 0;
    /* per joint: its unconstrained optimum, then (if that breaks a bound) its bounds and
     * warm rows */
    for (int j = 0; j < joints; j++) {
        Joint *jt = &sc->joints[j];
        memset(wout + (size_t)j * nc, 0, sizeof(int) * (size_t)nc);
        if (!unconstrained(&pl, kx_t, kr_t, x0, ref, joints, j, jt)) {
            status[j] = STATUS_NONFINITE;
            continue;
        }
        const int st = prepare_joint(jt, &pl, warm + (size_t)j * nc, shift, strict, tol);
        if (st == 1) {
            pending[n_pending++] = jt;
            status[j] = 1;
            continue;
        }
        status[j] = st + 2;
        if (status[j] == STATUS_FREE)
            write_inputs(u, joints, j, n, pl.u_max, jt->zs);
    }
    /* PDAS for all the joints that need a solve, together; the dual method for any it
     * leaves */
    int settled = 0;
    const int ran_pdas = !strict && pl.pdas_iter > 0 && pl.w_q >= 0.0 && n_pending > 0;
    if (ran_pdas)
        settled = pdas(pending, n_pending, &pl, tol, counts);
    for (int m = 0; m < n_pending; m++) {
        Joint *jt = pending[m];
        const int j = (int)(jt - sc->joints);
        int *flags = wout + (size_t)j * nc;
        if (m < settled) {
            for (int i = 0; i < nc; i++)
                flags[i] = jt->state[i] > 0 ? FLAG_ACTIVE
                           : (jt->state[i] < 0 ? FLAG_ACTIVE | FLAG_LOWER : 0);
            write_inputs(u, joints, j, n, pl.u_max, jt->y);
            status[j] = STATUS_CONSTRAINED + jt->recovery;
        } else {
            if (ran_pdas) { /* the dual method from where PDAS stopped: mostly a row or two off */
                jt->count = 0;
                for (int i = 0; i < nc; i++)
                    if (jt->state[i])
                        jt->rows[jt->count++] = jt->state[i] > 0 ? i + 1 : -(i + 1);
            }
            status[j] = dual_joint(&sc->w, jt, strict, sc->z, sc->scratch, flags, counts);
            if (status[j] >= 0)
                write_inputs(u, joints, j, n, pl.u_max, sc->z);
        }
        constrained += status[j] > 0;
    }
    return constrained;
}

/* Shared by solve and certify: the buffers' sizes, then every joint. */
static PyObject *run(PyObject *args, int strict)
{
    Py_buffer bx, bref, bkx, bkr, bm, bwarm, bu, bwout, bstatus;
    int n, max_iter, shift;
    double tol;
    Plant pl;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*iw*w*w*iddddddddii", &bx, &bref, &bkx, &bkr,
                          &bm, &bwarm, &shift, &bu, &bwout, &bstatus, &n, &pl.dt, &pl.u_max,
                          &pl.q_max, &pl.qd_max, &pl.w_q, &pl.w_v, &pl.w_u, &tol, &max_iter,
                          &pl.pdas_iter))
        return NULL;
    PyObject *result = NULL;
    Scratch s;
    const Py_ssize_t joints = bstatus.len / (Py_ssize_t)sizeof(int);
    const Py_ssize_t nc = 3 * (Py_ssize_t)n;
    const Py_ssize_t d = (Py_ssize_t)sizeof(double);
    if (bstatus.len % (Py_ssize_t)sizeof(int) != 0 || joints < 1) {
        PyErr_SetString(PyExc_ValueError, "status_out must hold one int32 per joint");
        goto done;
    }
    if (n < 1) {
        PyErr_SetString(PyExc_ValueError, "n must be >= 1");
        goto done;
    }
    pl.n = n;
    pl.tol = tol;
    if (!strict && !(isfinite(pl.w_q) && isfinite(pl.w_v) && pl.w_v >= 0 && pl.w_u > 0)) {
        PyErr_SetString(PyExc_ValueError, "w_q, w_v must be finite (w_q < 0: no PDAS), "
                        "w_v >= 0, w_u > 0");
        goto done;
    }
    if (!(check_plant(&pl)
          && check_buffer(&bx, joints * 2 * d, "x0")
          && check_buffer(&bref, (n + 1) * joints * 2 * d, "reference")
          && check_buffer(&bkx, 2 * n * d, "k_state_t")
          && check_buffer(&bkr, 2 * (Py_ssize_t)n * n * d, "k_reference_t")
          && check_buffer(&bm, nc * nc * d, "m")
          && check_buffer(&bwarm, joints * nc * (Py_ssize_t)sizeof(int), "warm")
          && check_buffer(&bu, n * joints * d, "u_out")
          && check_buffer(&bwout, joints * nc * (Py_ssize_t)sizeof(int), "warm_out")))
        goto done;
    if (joints > MAX_JOINTS) {
        PyErr_Format(PyExc_ValueError, "at most %d joints", MAX_JOINTS);
        goto done;
    }
    if (!scratch_get(&s, n, (int)nc, (int)joints))
        goto done;
    s.w.m = bm.buf;
    s.w.nc = (int)nc;
    s.w.n = n;
    s.w.primal_tol = tol;
    s.w.dual_tol = tol;
    s.w.max_iter = max_iter;
    if (strict)
        shift = 0; /* the sets to check, as they are */
    else if (shift < 0)
        shift = n; /* nothing carries over */
    Counts counts = {0, 0, 0};
    const int constrained = solve_all(&s, &pl, (int)joints, bx.buf, bref.buf, bkx.buf, bkr.buf,
                                      bwarm.buf, shift, strict, tol, bu.buf, bwout.buf,
                                      bstatus.buf, &counts);
    result = Py_BuildValue("(iiii)", constrained, counts.pdas, counts.dual, counts.dual_joints);
done:
    PyBuffer_Release(&bx);
    PyBuffer_Release(&bref);
    PyBuffer_Release(&bkx);
    PyBuffer_Release(&bkr);
    PyBuffer_Release(&bm);
    PyBuffer_Release(&bwarm);
    PyBuffer_Release(&bu);
    PyBuffer_Release(&bwout);
    PyBuffer_Release(&bstatus);
    return result;
}

PyDoc_STRVAR(solve_doc,
"solve(x0, reference, k_state_t, k_reference_t, m, warm, shift, u_out, warm_out, status_out,\n"
"      n, dt, u_max, q_max, qd_max, w_q, w_v, w_u, tol, max_iter, pdas_iter)\n"
"    -> (constrained joints, PDAS iterations, dual iterations, joints the dual method solved)\n"
"\n"
"Per joint j (joints = len(status_out)): the exact optimum of its QP. x0 (joints x 2): the\n"
"states (angle, velocity); reference ((n + 1) x joints x 2): rows 0..n (row 0 unused but\n"
"checked); k_state_t (2 x n), k_reference_t (2n x n): the unconstrained gain transposed;\n"
"m = A H^-1 A^T (3n x 3n) of the rows (n inputs, then the predicted (angle, velocity) of\n"
"steps 1..n, each scaled so that its hard bound is +-u_max). Where a state makes the hard\n"
"bounds unreachable, the joint gets its recovery bounds (see recovery_bounds). warm\n"
"(joints x 3n int32): the active sets (DAQP sense flags) of `shift` steps ago (< 0: none).\n"
"w_q, w_v, w_u: the diagonal stage weights (w_q < 0: none, no PDAS); pdas_iter: PDAS\n"
"iterations before the dual method. Writes the inputs, clipped to +-u_max, into u_out\n"
"(n x joints float64), the final active sets into warm_out, and per joint a status into\n"
"status_out (int32): 0 unconstrained, 1 constrained, + 4 recovery (velocity) + 8 recovery\n"
"(angle); -1 infeasible, -2 iteration limit, -3 inaccurate, -4 no recovery, -6 non-finite\n"
"input. A joint's column of u_out is undefined where its status is negative. tol: on the\n"
"bounds and multiplier signs (scaled rows).");

static PyObject *py_solve(PyObject *self, PyObject *args)
{
    (void)self;
    return run(args, 0);
}

PyDoc_STRVAR(certify_doc,
"certify(... as solve ...) -> as solve\n"
"\n"
"As solve (shift and the iteration limits are ignored), but each joint's active set is warm\n"
"as given (no row is dropped or added): its optimum is computed and every KKT condition\n"
"checked. status -5: not the optimum.");

static PyObject *py_certify(PyObject *self, PyObject *args)
{
    (void)self;
    return run(args, 1);
}

PyDoc_STRVAR(bounds_doc,
"bounds(x0, lo_out, hi_out, status_out, n, dt, u_max, q_max, qd_max, tol)\n"
"\n"
"Per joint (x0: joints x 2 states), the row bounds solve uses (lo_out, hi_out: joints x 3n\n"
"float64, rows scaled as in solve; +-inf for a free row) and in status_out 0 (the hard\n"
"bounds), 4 and/or 8 (recovery: the velocity and/or angle bound is out of reach) or -4 (no\n"
"recovery).");

static PyObject *py_bounds(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer bx, blo, bhi, bstatus;
    int n;
    Plant pl = {0};
    if (!PyArg_ParseTuple(args, "y*w*w*w*iddddd", &bx, &blo, &bhi, &bstatus, &n, &pl.dt,
                          &pl.u_max, &pl.q_max, &pl.qd_max, &pl.tol))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t joints = bstatus.len / (Py_ssize_t)sizeof(int);
    const Py_ssize_t nc = 3 * (Py_ssize_t)n;
    pl.n = n;
    if (bstatus.len % (Py_ssize_t)sizeof(int) != 0 || joints < 1 || n < 1) {
        PyErr_SetString(PyExc_ValueError, "status_out must hold one int32 per joint; n >= 1");
        goto done;
    }
    if (!(check_plant(&pl)
          && check_buffer(&bx, joints * 2 * (Py_ssize_t)sizeof(double), "x0")
          && check_buffer(&blo, joints * nc * (Py_ssize_t)sizeof(double), "lo_out")
          && check_buffer(&bhi, joints * nc * (Py_ssize_t)sizeof(double), "hi_out")))
        goto done;
    const double *x0 = bx.buf;
    double *lo = blo.buf, *hi = bhi.buf;
    int *status = bstatus.buf;
    for (Py_ssize_t j = 0; j < joints; j++) {
        hard_bounds((int)nc, pl.u_max, lo + j * nc, hi + j * nc);
        status[j] = recovery_bounds(&pl, x0[2 * j], x0[2 * j + 1], lo + j * nc, hi + j * nc);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&bx);
    PyBuffer_Release(&blo);
    PyBuffer_Release(&bhi);
    PyBuffer_Release(&bstatus);
    return result;
}

static PyMethodDef methods[] = {
    {"solve", py_solve, METH_VARARGS, solve_doc},
    {"certify", py_certify, METH_VARARGS, certify_doc},
    {"bounds", py_bounds, METH_VARARGS, bounds_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_active_set",
    "The MPC's per-joint QP by a dual active-set method (see nmpc_testbed/control/mpc.py).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__active_set(void)
{
    return PyModule_Create(&module);
}
