/* ---- model part: the exported controller @P@ (input y, outputs u and the signals) ---- */
#include "@P@.h"

struct Model {
    @P@_params par;
    @P@_ctx ctx;
    @P@_ctx saved;
    @P@_out out;
    double y[@PU@_NY];
    long long k;
    int computed;
    int started;
    int status;
};

static size_t model_size(void) { return sizeof(Model); }

static void model_defaults(Model *m)
{
    memset(m, 0, sizeof *m);
    @P@_default_params(&m->par);
}

static int model_start(Model *m)
{
    if (@P@_init(&m->ctx, &m->par) < 0) return -1;
    m->k = 0;
    m->computed = 0;
    m->started = 1;
    return 0;
}

/* the step of sample k with the current input, once; redone if the input changes */
static int compute(Model *m)
{
    if (!m->started || m->computed) return 0;
    m->saved = m->ctx;
    m->status = @P@_step(&m->ctx, (double)m->k * @PU@_DT, m->y, &m->out);
    if (m->status < 0) return -1;
    m->computed = 1;
    return 0;
}

static int model_get_real(Model *m, unsigned int vr, double *v)
{
    unsigned i = vr % 100u, base = vr - i;
    if (vr < @PU@_NY) {
        *v = m->y[vr];
        return 0;
    }
    if (base >= 100 && base <= 600) {
        if (compute(m) != 0) return -1;
        if (i >= (base == 600 ? 1u : (unsigned)@PU@_M)) return -1;
        switch (base) {
        case 100: *v = m->out.u[i]; return 0;
        case 200: *v = m->out.u_ffw[i]; return 0;
        case 300: *v = m->out.u_fb[i]; return 0;
        case 400: *v = m->out.e[i]; return 0;
        case 500: *v = m->out.y_ref[i]; return 0;
        case 600: *v = m->out.psi; return 0;
        default: return -1;
        }
    }
    switch (vr) {
    case 1000: *v = m->par.f_act; return 0;
    case 1001: *v = m->par.f_fric; return 0;
    case 1002: *v = m->par.funnel_s; return 0;
    case 1003: *v = m->par.funnel_q; return 0;
    case 1004: *v = m->par.funnel_c; return 0;
    case 1005: *v = m->par.u_max; return 0;
    case 1006: *v = m->par.du_max; return 0;
    case 1007: *v = m->par.tol; return 0;
    default: break;
    }
    if (vr >= 1100 && vr < 1100 + @PU@_NPFB) {
        *v = m->par.fb_p[vr - 1100];
        return 0;
    }
    return -1;
}

static int model_set_real(Model *m, unsigned int vr, double v, int initializing)
{
    if (vr < @PU@_NY) {
        if (m->computed) { /* a new input at the same instant: redo the step */
            m->ctx = m->saved;
            m->computed = 0;
        }
        m->y[vr] = v;
        return 0;
    }
    if (m->started && !initializing) return -1; /* parameters are fixed after initialisation */
    switch (vr) {
    case 1000: m->par.f_act = v; return 0;
    case 1001: m->par.f_fric = v; return 0;
    case 1002: m->par.funnel_s = v; return 0;
    case 1003: m->par.funnel_q = v; return 0;
    case 1004: m->par.funnel_c = v; return 0;
    case 1005: m->par.u_max = v; return 0;
    case 1006: m->par.du_max = v; return 0;
    case 1007: m->par.tol = v; return 0;
    default: break;
    }
    if (vr >= 1100 && vr < 1100 + @PU@_NPFB) {
        m->par.fb_p[vr - 1100] = v;
        return 0;
    }
    return -1;
}

static int model_get_int(Model *m, unsigned int vr, int *v)
{
    switch (vr) {
    case 700: if (compute(m) != 0) return -1; *v = m->out.newton_iters; return 0;
    case 701: if (compute(m) != 0) return -1; *v = m->status; return 0;
    case 1200: *v = m->par.on_fault; return 0;
    case 1201: *v = m->par.max_iter; return 0;
    default: return -1;
    }
}

static int model_set_int(Model *m, unsigned int vr, int v, int initializing)
{
    if (m->started && !initializing) return -1;
    switch (vr) {
    case 1200: m->par.on_fault = v; return 0;
    case 1201: m->par.max_iter = v; return 0;
    default: return -1;
    }
}

static int model_do_step(Model *m, double t, double h)
{
    const double dt = @PU@_DT;
    if (!m->started) return -1;
    if (!(fabs(t - (double)m->k * dt) <= 1e-9 * dt && fabs(h - dt) <= 1e-9 * dt)) return -1;
    if (compute(m) != 0) return -1;
    m->k += 1;
    m->computed = 0;
    return 0;
}

static double model_time(const Model *m) { return (double)m->k * @PU@_DT; }
