/*
 * Hand-written C of the full torsional bench loop: the limit servofunnel's compiled
 * sample map is measured against (issue 11). Same physics, same operation order where it
 * matters, no CasADi:
 *
 *   encoder (floor of the angle in counts) -> finite-difference velocity -> first-order
 *   low-pass -> + noise  ->  funnel law + f_act u_ffw + f_fric  ->  one-sample delay ->
 *   saturation -> gain -> first-order lag (exact, per substep)  ->  plant: 2-DOF
 *   torsional oscillator, Coulomb friction on phi1 with stick-slip (mode decided at the
 *   start of each substep, RK4 with the mode held, the substep split at the stop
 *   instant, velocity projection when stuck), RK4 substeps.
 *
 * The exogenous data come from Python as arrays: y_ref, psi, u_ffw (the feedforward table)
 * and the sensor noise (the simulator's own random numbers). Only the torsional bench
 * without a Stribeck term (Fs == Fc, the documented twin) is written out.
 *
 * The parameter-only divisions are hoisted out of the loop, as the simulator does for a
 * constant mass matrix (and as a C programmer would): 1/I1, 1/I2 and the masked solve's
 * 1/G (G = 1/I1) are computed once per run in bl_run, the stages multiply.
 */
#include <math.h>
#include <string.h>

typedef struct {
    double I1, I2, k, d;            /* plant */
    double Fc, Fs, viscous;         /* friction on phi1 (Fs: breakaway level) */
    double gain, sat, T;            /* actuator: gain, saturation, lag time constant */
    double cpr, fc, sd;             /* encoder counts/rev, filter cutoff (Hz), noise std */
    double f_act, f_fric, max_gain, sign;
    double dt;
    long long ns;                   /* substeps per sample */
} bl_par;

/* computed once per run from bl_par: M^-1 = diag(iI1, iI2) and 1/G with G = iI1 */
typedef struct { double iI1, iI2, iG; } bl_inv;

/* state of one substep phase: q, v (2 each), friction impulse J */
typedef struct { double q[2], v[2], J; int stuck, stop; double theta; } bl_phase;

static double sgn(double x) { return (x > 0) - (x < 0); }

/* constraint: accelerations a0 = M^-1 F0, MinvE0 = 1/I1, slip force and multiplier */
static void bl_constraint(const bl_par* p, const bl_inv* r, const double* q, const double* v,
                          double tau, int d, double s, double* a, double* fl)
{
    double shaft = p->k * (q[0] - q[1]) + p->d * (v[0] - v[1]);
    double a00 = r->iI1 * (-shaft + tau), a01 = r->iI2 * shaft;
    double G = r->iI1;
    double Fs_ = d ? 0.0 : -s * p->Fc - p->viscous * v[0];
    double bf = a00 + G * Fs_;
    double lam = d ? -bf * r->iG : 0.0;
    a[0] = a00 + G * (Fs_ + lam);
    a[1] = a01;
    if (d) a[0] = 0.0;
    *fl = Fs_ + lam;
}

static void bl_phase_run(const bl_par* p, const bl_inv* r, const double* q, const double* v,
                         double tau, double h, int force_stop, bl_phase* out)
{
    static const double A21 = 0.5, A32 = 0.5, A43 = 1.0;
    static const double b1 = 1.0 / 6.0, b2 = 1.0 / 3.0, b3 = 1.0 / 3.0, b4 = 1.0 / 6.0;
    int d = v[0] == 0.0;
    double s = sgn(v[0]);
    double a[2], fl, y[5], k1[5], k2[5], k3[5], k4[5], yi[5];
    int i;
    /* 1. mode at the start */
    bl_constraint(p, r, q, v, tau, d, s, a, &fl);
    {
        double bf = r->iI1 * (-(p->k * (q[0] - q[1]) + p->d * (v[0] - v[1])) + tau);
        double lam = d ? -bf * r->iG : 0.0;
        if (d && fabs(lam) > p->Fs) { s = sgn(-lam); d = 0; }
    }
    /* 2. RK4 with the mode held; y = [q; v; J] */
#define RHS(Y, K) do { bl_constraint(p, r, (Y), (Y) + 2, tau, d, s, a, &fl); \
        (K)[0] = (Y)[2]; (K)[1] = (Y)[3]; (K)[2] = a[0]; (K)[3] = a[1]; (K)[4] = fl; } while (0)
    y[0] = q[0]; y[1] = q[1]; y[2] = v[0]; y[3] = v[1]; y[4] = 0.0;
    RHS(y, k1);
    for (i = 0; i < 5; ++i) yi[i] = y[i] + (h * A21) * k1[i];
    RHS(yi, k2);
    for (i = 0; i < 5; ++i) yi[i] = y[i] + (h * A32) * k2[i];
    RHS(yi, k3);
    for (i = 0; i < 5; ++i) yi[i] = y[i] + (h * A43) * k3[i];
    RHS(yi, k4);
    for (i = 0; i < 5; ++i)
        y[i] = (((y[i] + (h * b1) * k1[i]) + (h * b2) * k2[i]) + (h * b3) * k3[i]) + (h * b4) * k4[i];
#undef RHS
    double q1[2] = {y[0], y[1]}, v1[2] = {y[2], y[3]}, J = y[4];
    if (d) { q1[0] = q[0]; v1[0] = 0.0; }
    /* 3. stop: slipping and the velocity reached zero or reversed */
    int stop = !d && s * v1[0] <= 0.0;
    double sv0 = s * v[0], sv1 = s * v1[0], sa0 = s * k1[2] * h;
    double lin = sv0 / (sv0 - sv1);
    double c2 = sv1 - sv0 - sa0;
    double disc = sa0 * sa0 - 4.0 * c2 * sv0;
    double quad = 2.0 * sv0 / (-sa0 + sqrt(fmax(disc, 0.0)));
    double th = (sa0 < 0 && disc >= 0) ? quad : lin;
    out->theta = stop ? fmin(1.0, fmax(0.0, th)) : 1.0;
    if (force_stop && !d) stop = 1;
    int d2 = d || stop;
    double G1 = r->iI1;
    double P = d2 ? -v1[0] * r->iG : 0.0;
    if (stop) { v1[0] = v1[0] + G1 * P; }
    if (d2) v1[0] = 0.0;
    if (stop) J = J + P;
    out->q[0] = q1[0]; out->q[1] = q1[1]; out->v[0] = v1[0]; out->v[1] = v1[1];
    out->J = J; out->stuck = d2; out->stop = stop;
}

/* one plant substep with the split at the stop instant */
static void bl_substep(const bl_par* p, const bl_inv* r, double* q, double* v, double tau,
                       double h, double* stuck)
{
    bl_phase A, B, C;
    bl_phase_run(p, r, q, v, tau, h, 0, &A);
    if (!A.stop) {
        memcpy(q, A.q, sizeof A.q); memcpy(v, A.v, sizeof A.v); *stuck = A.stuck;
        return;
    }
    double th = A.theta;
    bl_phase_run(p, r, q, v, tau, th * h, 1, &B);
    bl_phase_run(p, r, B.q, B.v, tau, (1.0 - th) * h, 0, &C);
    memcpy(q, C.q, sizeof C.q); memcpy(v, C.v, sizeof C.v); *stuck = C.stuck;
}

/* The loop over N samples. u_out, y_out: the controller's input and the measured output
 * per sample. Returns the number of samples done (< N: left the funnel, logged, as the
 * simulator's stop_on_exit; -1: non-finite state). */
long long bl_run(const bl_par* p, long long N, const double* y_ref, const double* psi,
                 const double* u_ffw, const double* noise, double* u_out, double* y_out)
{
    double q[2] = {0.0, 0.0}, v[2] = {0.0, 0.0}, stuck = 1.0;
    double started = 0.0, prev = 0.0, z = 0.0;  /* sensor */
    double buf = 0.0, tau = 0.0;                /* actuator: delay buffer, lag state */
    const double two_pi = 2.0 * M_PI;
    const double a_f = exp(-2.0 * M_PI * p->fc * p->dt);
    const double h = p->dt / (double)p->ns;
    const double a_l = exp(-h / p->T);
    const double mean_factor = p->T / h * (1.0 - a_l);
    bl_inv r;
    r.iI1 = 1.0 / p->I1;
    r.iI2 = 1.0 / p->I2;
    r.iG = 1.0 / r.iI1;
    long long k, j;
    (void)mean_factor;
    for (k = 0; k < N; ++k) {
        /* sensor */
        double count = floor(q[0] * p->cpr / two_pi);
        double raw = started > 0.5 ? (count - prev) * two_pi / (p->cpr * p->dt) : 0.0;
        double yf = a_f * z + (1.0 - a_f) * raw;
        double y = yf + p->sd * noise[k];
        started = 1.0; prev = count; z = yf;
        /* controller */
        double e = y - y_ref[k];
        double e2 = e * e, psi2 = psi[k] * psi[k];
        double g = fmin(p->max_gain, 1.0 / fmax(1.0 - e2 / psi2, 1e-300));
        double u = -p->sign * g * e + p->f_act * u_ffw[k] + p->f_fric * 1.0;
        u_out[k] = u; y_out[k] = y;
        /* actuator */
        double ua = fmin(fmax(buf, -p->sat), p->sat);
        double tc = p->gain * ua;
        buf = u;
        /* plant */
        for (j = 0; j < p->ns; ++j) {
            bl_substep(p, &r, q, v, tc + (tau - tc) * mean_factor, h, &stuck);
            tau = tc + (tau - tc) * a_l;
        }
        if (e2 >= psi2) return k + 1;
        if (!(isfinite(q[0]) && isfinite(q[1]) && isfinite(v[0]) && isfinite(v[1]))) return -1;
    }
    return N;
}
