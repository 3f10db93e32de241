/* ---- model part: the bench twin @P@_twin (input u, outputs y and the bench's signals) ---- */
#include "@P@_twin.h"

struct Model {
    @P@_twin_ctx tw;
    double u[@PU@_TW_M];
    double y[@PU@_TW_NY];
    double xn[@PU@_TW_NX];
    double log[@PU@_TW_NLOG];
    int have_y;
    int have_log;
    int started;
};

static size_t model_size(void) { return sizeof(Model); }

static void model_defaults(Model *m)
{
    memset(m, 0, sizeof *m);
    @P@_twin_reset(&m->tw);
}

static int model_start(Model *m)
{
    @P@_twin_reset(&m->tw);
    m->have_y = m->have_log = 0;
    m->started = 1;
    return 0;
}

static int model_get_real(Model *m, unsigned int vr, double *v)
{
    if (vr < @PU@_TW_M) {
        *v = m->u[vr];
        return 0;
    }
    if (vr >= 100 && vr < 100 + @PU@_TW_NY) {
        if (!m->have_y) {
            if (@P@_twin_measure(&m->tw, m->y) != 0) return -1;
            m->have_y = 1;
        }
        *v = m->y[vr - 100];
        return 0;
    }
    if (vr >= 1000 && vr < 1000 + @PU@_TW_NLOG) {
        if (!m->have_log) {
            if (@P@_twin_eval(&m->tw, m->u, m->xn, m->log) != 0) return -1;
            m->have_log = 1;
        }
        *v = m->log[vr - 1000];
        return 0;
    }
    return -1;
}

static int model_set_real(Model *m, unsigned int vr, double v, int initializing)
{
    (void)initializing;
    if (vr < @PU@_TW_M) {
        m->u[vr] = v;
        m->have_log = 0;
        return 0;
    }
    return -1;
}

static int model_get_int(Model *m, unsigned int vr, int *v)
{
    (void)m;
    (void)vr;
    (void)v;
    return -1;
}

static int model_set_int(Model *m, unsigned int vr, int v, int initializing)
{
    (void)m;
    (void)vr;
    (void)v;
    (void)initializing;
    return -1;
}

static int model_do_step(Model *m, double t, double h)
{
    const double dt = @PU@_TW_DT;
    if (!m->started) return -1;
    if (!(fabs(t - (double)m->tw.k * dt) <= 1e-9 * dt && fabs(h - dt) <= 1e-9 * dt)) return -1;
    if (@P@_twin_advance(&m->tw, m->u) != 0) return -1;
    m->have_y = m->have_log = 0;
    return 0;
}

static double model_time(const Model *m) { return (double)m->tw.k * @PU@_TW_DT; }
