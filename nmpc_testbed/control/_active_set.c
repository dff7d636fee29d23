/* The exact per-joint QP of the MPC by a dual active-set method (Goldfarb-Idnani), in the
 * space of the constraint rows. Called once per step for all six joints; see
 * nmpc_testbed/control/mpc.py (_DaqpBackend) for the formulation, which in short is:
 *
 *   z = z* - M lambda,   M = A H^-1 A^T (nc x nc, rank n),
 *
 * where z are the nc constrained quantities of one joint (the n inputs, then the predicted
 * states scaled so that every bound is +-bound), z* their values at the unconstrained
 * optimum, and lambda the multipliers. The optimum is the z with |z_i| <= bound for every
 * row, z_i = s_i bound and s_i lambda_i >= 0 on the active rows, lambda_i = 0 elsewhere.
 *
 * Start: the caller's active set (the previous step's), reduced until its multipliers have
 * the right signs. Then the dual method: add the most violated row; when a multiplier of
 * the active set would change sign first, drop that row instead (partial step). At the end
 * the multipliers of the final active set are solved for afresh and every KKT condition is
 * checked (the answer is then exact for that set to round-off); a joint that does not pass,
 * runs out of iterations or proves infeasible is reported, and the caller solves it another
 * way. The Cholesky factor of M restricted to the active rows grows by one row per added
 * row and is refactored after a drop (the active set has at most n rows).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

enum {
    STATUS_FREE = 0,          /* the unconstrained optimum is feasible */
    STATUS_CONSTRAINED = 1,   /* solved, some rows active */
    STATUS_INFEASIBLE = -1,   /* no input meets every bound */
    STATUS_ITERATION_LIMIT = -2,
    STATUS_INACCURATE = -3,   /* the final KKT check failed (round-off trouble) */
};

/* Warm-start flags, as DAQP's "sense": bit 0 active, bit 1 at the lower bound. */
#define FLAG_ACTIVE 1
#define FLAG_LOWER 2

/* A row whose Schur complement falls below this fraction of its diagonal is taken as
 * linearly dependent on the active rows. */
#define DEPENDENT_REL 1e-11

/* The work is short dense loops: on x86-64 (GCC) solve_joint, with every helper inlined
 * into it, is built twice, for AVX2+FMA machines and for any, and picked at load time. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define VECTOR_CLONES __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define VECTOR_CLONES
#endif
#define HELPER static inline __attribute__((always_inline))

typedef struct {
    const double *m;
    int nc, n;
    double bound, primal_tol, dual_tol;
    int max_iter;
    int m_act;
    int *act;     /* active rows, in the order they were added (<= n) */
    double *sgn;  /* per row: +1 upper, -1 lower, 0 inactive */
    double *lam;  /* per row multiplier */
    double *l;    /* n x n lower Cholesky factor of M[act, act], row-major */
    double *y;    /* n: L^-1 M[act, p] */
    double *d;    /* n: M[act, act]^-1 M[act, p] */
    double *v;    /* nc: change of z per unit step */
} Work;

/* y = L^-1 M[act, p]; returns M_pp - y.y (the Schur complement of the new row). */
HELPER double forward_row(Work *w, int p)
{
    const int n = w->n;
    const double *mp = w->m + (size_t)p * w->nc;
    double s = mp[p];
    for (int i = 0; i < w->m_act; i++) {
        double t = mp[w->act[i]];
        const double *li = w->l + (size_t)i * n;
        for (int j = 0; j < i; j++)
            t -= li[j] * w->y[j];
        t /= li[i];
        w->y[i] = t;
        s -= t * t;
    }
    return s;
}

/* d = L^-T y (so that d = M[act, act]^-1 M[act, p] after forward_row). */
HELPER void backward(Work *w)
{
    const int n = w->n;
    for (int i = w->m_act - 1; i >= 0; i--) {
        double t = w->y[i];
        for (int j = i + 1; j < w->m_act; j++)
            t -= w->l[(size_t)j * n + i] * w->d[j];
        w->d[i] = t / w->l[(size_t)i * n + i];
    }
}

/* Append row p with sign s; 0 if it is (numerically) dependent on the active rows. */
HELPER int append_row(Work *w, int p, double s)
{
    if (w->m_act >= w->n)
        return 0;
    double schur = forward_row(w, p);
    if (!(schur > DEPENDENT_REL * w->m[(size_t)p * w->nc + p]))
        return 0;
    double *lr = w->l + (size_t)w->m_act * w->n;
    memcpy(lr, w->y, sizeof(double) * (size_t)w->m_act);
    lr[w->m_act] = sqrt(schur);
    w->act[w->m_act++] = p;
    w->sgn[p] = s;
    return 1;
}

/* Remove the k-th active row and refactor what is left. */
HELPER void remove_row(Work *w, int k)
{
    int keep[w->m_act];
    int count = 0;
    for (int i = 0; i < w->m_act; i++)
        if (i != k)
            keep[count++] = w->act[i];
    w->sgn[w->act[k]] = 0.0;
    w->lam[w->act[k]] = 0.0;
    w->m_act = 0;
    for (int i = 0; i < count; i++) {
        /* A subset of independent rows stays independent; if round-off says otherwise,
         * the row is dropped and the final KKT check decides. */
        if (!append_row(w, keep[i], w->sgn[keep[i]])) {
            w->sgn[keep[i]] = 0.0;
            w->lam[keep[i]] = 0.0;
        }
    }
}

/* Multipliers of the active set as equalities: M[act, act] lam = z*[act] - s bound. */
HELPER void solve_multipliers(Work *w, const double *zs)
{
    const int n = w->n;
    for (int i = 0; i < w->m_act; i++) {
        int r = w->act[i];
        double t = zs[r] - w->sgn[r] * w->bound;
        const double *li = w->l + (size_t)i * n;
        for (int j = 0; j < i; j++)
            t -= li[j] * w->y[j];
        w->y[i] = t / li[i];
    }
    backward(w);
    for (int i = 0; i < w->m_act; i++)
        w->lam[w->act[i]] = w->d[i];
}

/* z = z* - M[:, act] lam[act]. */
HELPER void primal_from_multipliers(Work *w, const double *zs, double *z)
{
    memcpy(z, zs, sizeof(double) * (size_t)w->nc);
    for (int i = 0; i < w->m_act; i++) {
        int r = w->act[i];
        double li = w->lam[r];
        const double *mr = w->m + (size_t)r * w->nc;
        for (int k = 0; k < w->nc; k++)
            z[k] -= li * mr[k];
    }
}

VECTOR_CLONES static int solve_joint(Work *w, const double *zs, const int *warm, double *z, int *iterations)
{
    const int nc = w->nc;
    const double c = w->bound;
    double largest = 0.0;
    for (int i = 0; i < nc; i++) {
        double a = fabs(zs[i]);
        if (a > largest || a != a) /* a NaN, once met, stays */
            largest = a;
    }
    w->m_act = 0;
    memset(w->sgn, 0, sizeof(double) * (size_t)nc);
    memset(w->lam, 0, sizeof(double) * (size_t)nc);
    if (largest <= c + w->primal_tol) {
        memcpy(z, zs, sizeof(double) * (size_t)nc);
        return STATUS_FREE;
    }
    if (!isfinite(largest))
        return STATUS_INFEASIBLE;

    /* Warm start: the rows flagged active, then drop the worst wrong-signed multiplier
     * until every one has the right sign (a dual feasible start). */
    for (int i = 0; i < nc; i++)
        if (warm[i] & FLAG_ACTIVE)
            append_row(w, i, (warm[i] & FLAG_LOWER) ? -1.0 : 1.0);
    for (;;) {
        solve_multipliers(w, zs);
        int worst = -1;
        double worst_value = 0.0;
        for (int i = 0; i < w->m_act; i++) {
            double value = w->sgn[w->act[i]] * w->lam[w->act[i]];
            if (value < worst_value) {
                worst_value = value;
                worst = i;
            }
        }
        if (worst < 0)
            break;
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
            double excess = fabs(z[i]) - c;
            if (excess > most) {
                most = excess;
                p = i;
            }
        }
        if (p < 0)
            break;
        const double sp = z[p] > 0.0 ? 1.0 : -1.0;
        for (;;) {
            if (++it > w->max_iter) {
                *iterations += it - 1;
                return STATUS_ITERATION_LIMIT;
            }
            double schur = forward_row(w, p);
            backward(w);
            const double *mp = w->m + (size_t)p * nc;
            /* n independent rows already fix every input: p depends on them */
            double t_full = w->m_act < w->n && schur > DEPENDENT_REL * mp[p]
                                ? (sp * z[p] - c) / schur : INFINITY;
            double t_drop = INFINITY;
            int k_drop = -1;
            for (int k = 0; k < w->m_act; k++) {
                int r = w->act[k];
                double q = w->sgn[r] * sp * w->d[k];
                if (q > 0.0) {
                    double t = w->sgn[r] * w->lam[r] / q;
                    if (t < t_drop) {
                        t_drop = t;
                        k_drop = k;
                    }
                }
            }
            if (isinf(t_full) && isinf(t_drop)) {
                *iterations += it;
                return STATUS_INFEASIBLE;
            }
            double t = t_full <= t_drop ? t_full : t_drop;
            if (t < 0.0)
                t = 0.0;
            /* v = M[:, p] - M[:, act] d; z -= sp t v */
            for (int i = 0; i < nc; i++)
                w->v[i] = mp[i];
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
                /* y still holds L^-1 M[act, p] from forward_row */
                double *lr = w->l + (size_t)w->m_act * w->n;
                memcpy(lr, w->y, sizeof(double) * (size_t)w->m_act);
                lr[w->m_act] = sqrt(schur);
                w->act[w->m_act++] = p;
                w->sgn[p] = sp;
                z[p] = sp * c;
                break;
            }
            remove_row(w, k_drop);
        }
    }
    *iterations += it;

    /* Exact multipliers and primal of the final set (the start's are that already), then
     * every KKT condition. */
    if (it > 0) {
        solve_multipliers(w, zs);
        primal_from_multipliers(w, zs, z);
    }
    for (int i = 0; i < w->m_act; i++)
        if (!(w->sgn[w->act[i]] * w->lam[w->act[i]] >= -w->dual_tol))
            return STATUS_INACCURATE;
    for (int i = 0; i < nc; i++)
        if (!(fabs(z[i]) <= c + w->primal_tol))
            return STATUS_INACCURATE;
    return STATUS_CONSTRAINED;
}

static int check_buffer(const Py_buffer *b, Py_ssize_t bytes, const char *name)
{
    if (b->len != bytes) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd bytes, got %zd", name, bytes, b->len);
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(solve_doc,
"solve(m, z, warm, u_out, warm_out, status_out, n, bound, primal_tol, dual_tol, max_iter)\n"
"\n"
"Per joint j (rows of z): the exact optimum of the constrained QP given its unconstrained\n"
"optimum z[j] (nc float64 values: n inputs, then the scaled predicted states) and\n"
"m = A H^-1 A^T (nc x nc float64). warm (joints x nc int32) are the starting active sets\n"
"(DAQP sense flags). Writes the inputs clipped to +-bound into u_out (joints x n float64),\n"
"the final active sets into warm_out, and per joint a status into status_out (int32):\n"
"0 unconstrained, 1 constrained, -1 infeasible, -2 iteration limit, -3 inaccurate.\n"
"u_out and warm_out of a joint with a negative status are undefined. Returns the number\n"
"of iterations over all joints.");

static PyObject *py_solve(PyObject *self, PyObject *args)
{
    (void)self;
    Py_buffer bm, bz, bwarm, bu, bwout, bstatus;
    int n, max_iter;
    double bound, primal_tol, dual_tol;
    if (!PyArg_ParseTuple(args, "y*y*y*w*w*w*idddi", &bm, &bz, &bwarm, &bu, &bwout, &bstatus,
                          &n, &bound, &primal_tol, &dual_tol, &max_iter))
        return NULL;
    PyObject *result = NULL;
    Work w = {0};
    double *z = NULL;
    const Py_ssize_t joints = bstatus.len / (Py_ssize_t)sizeof(int);
    if (bstatus.len % (Py_ssize_t)sizeof(int) != 0 || joints < 1) {
        PyErr_SetString(PyExc_ValueError, "status_out must hold one int32 per joint");
        goto done;
    }
    const Py_ssize_t nc = joints > 0 ? bz.len / (Py_ssize_t)sizeof(double) / joints : 0;
    if (n < 1 || nc < n) {
        PyErr_SetString(PyExc_ValueError, "n must be >= 1 and z must have >= n columns");
        goto done;
    }
    if (!(check_buffer(&bm, nc * nc * (Py_ssize_t)sizeof(double), "m")
          && check_buffer(&bz, joints * nc * (Py_ssize_t)sizeof(double), "z")
          && check_buffer(&bwarm, joints * nc * (Py_ssize_t)sizeof(int), "warm")
          && check_buffer(&bu, joints * n * (Py_ssize_t)sizeof(double), "u_out")
          && check_buffer(&bwout, joints * nc * (Py_ssize_t)sizeof(int), "warm_out")))
        goto done;
    w.m = bm.buf;
    w.nc = (int)nc;
    w.n = n;
    w.bound = bound;
    w.primal_tol = primal_tol;
    w.dual_tol = dual_tol;
    w.max_iter = max_iter;
    w.act = malloc(sizeof(int) * (size_t)n);
    w.sgn = malloc(sizeof(double) * (size_t)nc);
    w.lam = malloc(sizeof(double) * (size_t)nc);
    w.l = malloc(sizeof(double) * (size_t)n * (size_t)n);
    w.y = malloc(sizeof(double) * (size_t)n);
    w.d = malloc(sizeof(double) * (size_t)n);
    w.v = malloc(sizeof(double) * (size_t)nc);
    z = malloc(sizeof(double) * (size_t)nc);
    if (!(w.act && w.sgn && w.lam && w.l && w.y && w.d && w.v && z)) {
        PyErr_NoMemory();
        goto done;
    }
    int iterations = 0;
    const double *zs = bz.buf;
    const int *warm = bwarm.buf;
    double *u = bu.buf;
    int *wout = bwout.buf;
    int *status = bstatus.buf;
    for (Py_ssize_t j = 0; j < joints; j++) {
        int s = solve_joint(&w, zs + j * nc, warm + j * nc, z, &iterations);
        status[j] = s;
        if (s < 0)
            continue;
        double *uj = u + j * n;
        for (int i = 0; i < n; i++) /* round-off may leave |u| a hair above the bound */
            uj[i] = z[i] > bound ? bound : (z[i] < -bound ? -bound : z[i]);
        int *wj = wout + j * nc;
        memset(wj, 0, sizeof(int) * (size_t)nc);
        for (int k = 0; k < w.m_act; k++)
            wj[w.act[k]] = w.sgn[w.act[k]] > 0.0 ? FLAG_ACTIVE : FLAG_ACTIVE | FLAG_LOWER;
    }
    result = PyLong_FromLong(iterations);
done:
    free(z);
    free(w.act);
    free(w.sgn);
    free(w.lam);
    free(w.l);
    free(w.y);
    free(w.d);
    free(w.v);
    PyBuffer_Release(&bm);
    PyBuffer_Release(&bz);
    PyBuffer_Release(&bwarm);
    PyBuffer_Release(&bu);
    PyBuffer_Release(&bwout);
    PyBuffer_Release(&bstatus);
    return result;
}

static PyMethodDef methods[] = {
    {"solve", py_solve, METH_VARARGS, solve_doc},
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
