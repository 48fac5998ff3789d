/* The communication steps of one sampling interval of a Co-Simulation FMU under the law of eq. 27
 * (docs/method.md sections 6.2 and 6.4), in one call: the compiled form of usvx.fmi.interval.run_interval
 * without a velocity loop (usvx.fmi.interval.CompiledInterval loads it; tests/test_interval.py compares the
 * two). The FMU's own set/step/get functions are called through the pointers given, as fmpy loaded them.
 *
 * At each point t_i (i = 0 .. S): e_i = eta_i - eta_bar_i, omega_i = omega_bar + on K_i (e_i - e_bar_i) - comp_i
 * (usvx.control.law.ancillary, same operations in the same order), nu_i = nu_mid_i + omega_i; for i < S the
 * real inputs in_refs are set to nu_i, the FMU is stepped from t by h (t += h after a step that succeeded)
 * and the pose is read back from refs[0..2] (after the last step refs[0..n_last-1], the extra outputs too).
 *
 * req is the request's numbers, row-major float64, one after the other: eta (3), omega_bar (3), eta_bar,
 * nu_mid (3, S+1), K (S+1, 3, 3), e_bar, comp (3, S+1). refs: in_refs (3), then the pose's and the extra
 * outputs' references (n_last). out (3, 3, S+1): eta, nu, omega at the points; y (n_last) the last values read. progress (1) is set to t before each step (the isolated child's watchdog reads it).
 * Returns 0; or 1 when an FMI call returned a status above warning (fail = {step, call 0 set / 1 step / 2 get,
 * status}); or 2 when the pose read after step fail[0] is not finite.
 */
#include <math.h>
#include <stddef.h>

typedef int (*set2_t)(void *, const unsigned int *, size_t, const double *);
typedef int (*get2_t)(void *, const unsigned int *, size_t, double *);
typedef int (*step2_t)(void *, double, double, int);            /* fmi2DoStep */
typedef int (*step1_t)(void *, double, double, char);           /* fmiDoStep (FMI 1.0: fmiBoolean is char) */
typedef int (*set3_t)(void *, const unsigned int *, size_t, const double *, size_t);
typedef int (*get3_t)(void *, const unsigned int *, size_t, double *, size_t);
typedef int (*step3_t)(void *, double, double, _Bool, _Bool *, _Bool *, _Bool *, double *);

static int fmi_set(int version, void *f, void *c, const unsigned int *vr, size_t n, const double *x)
{
    return version == 3 ? ((set3_t)f)(c, vr, n, x, n) : ((set2_t)f)(c, vr, n, x);
}

static int fmi_get(int version, void *f, void *c, const unsigned int *vr, size_t n, double *x)
{
    return version == 3 ? ((get3_t)f)(c, vr, n, x, n) : ((get2_t)f)(c, vr, n, x);
}

static int fmi_step(int version, void *f, void *c, double t, double h)
{
    if (version == 3) {
        _Bool event = 0, terminate = 0, early = 0;
        double last = 0.0;
        return ((step3_t)f)(c, t, h, 1, &event, &terminate, &early, &last);
    }
    if (version == 1)
        return ((step1_t)f)(c, t, h, (char)1);
    return ((step2_t)f)(c, t, h, 1);
}

int usvx_fmu_interval(int version, void *c, void *set_fn, void *step_fn, void *get_fn, int S, double h,
                      double on, double *t, double *progress, const unsigned int *in_refs, int n_last,
                      const double *req, double *out, double *y, int *fail)
{
    const int n = S + 1;
    const unsigned int *refs = in_refs + 3;
    const double *eta0 = req, *omega_bar = req + 3, *eta_bar = req + 6, *nu_mid = eta_bar + 3 * n;
    const double *K = nu_mid + 3 * n, *e_bar = K + 9 * n, *comp = e_bar + 3 * n;
    double eta[3] = {eta0[0], eta0[1], eta0[2]};
    for (int i = 0; i <= S; ++i) {
        double d[3], nu[3];
        for (int k = 0; k < 3; ++k)
            d[k] = (eta[k] - eta_bar[k * n + i]) - e_bar[k * n + i];
        const double *Ki = K + 9 * i;
        for (int k = 0; k < 3; ++k) {
            double Kd = Ki[3 * k] * d[0] + Ki[3 * k + 1] * d[1] + Ki[3 * k + 2] * d[2];
            double omega = (omega_bar[k] + on * Kd) - comp[k * n + i];
            nu[k] = nu_mid[k * n + i] + omega;
            out[k * n + i] = eta[k];
            out[3 * n + k * n + i] = nu[k];
            out[6 * n + k * n + i] = omega;
        }
        if (i == S)
            break;
        *progress = *t;
        int status = fmi_set(version, set_fn, c, in_refs, 3, nu);
        if (status > 1) {
            fail[0] = i; fail[1] = 0; fail[2] = status;
            return 1;
        }
        status = fmi_step(version, step_fn, c, *t, h);
        if (status > 1) {
            fail[0] = i; fail[1] = 1; fail[2] = status;
            return 1;
        }
        *t += h;
        status = fmi_get(version, get_fn, c, refs, (size_t)(i == S - 1 ? n_last : 3), y);
        if (status > 1) {
            fail[0] = i; fail[1] = 2; fail[2] = status;
            return 1;
        }
        if (!(isfinite(y[0]) && isfinite(y[1]) && isfinite(y[2]))) {
            fail[0] = i;
            return 2;
        }
        eta[0] = y[0]; eta[1] = y[1]; eta[2] = y[2];
    }
    return 0;
}
