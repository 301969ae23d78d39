/* A fake OpenHaptics libHD for the driver's tests: a simulated 3D Systems Touch.
 *
 * Built at test time with the system's cc (tests/fake_libhd/__init__.py). It exports
 * the HDAPI calls master_station/openhaptics.py uses, with the signatures and constant
 * values of OpenHaptics' hd.h, hdDefines.h and hdScheduler.h, and behaves as the
 * Programmer's Guide describes: a servo thread at 1 kHz calling the scheduled
 * callbacks; forces only while HD_FORCE_OUTPUT is enabled; the joint torques set in a
 * frame (hdSetDoublev(HD_CURRENT_JOINT_TORQUE), mN m) held over that servo tick only:
 * a tick without a frame that set them outputs zero (the device's own watchdog).
 *
 * The Touch: OpenHaptics joint angles t (rad) integrating the motor torques, gravity
 * on the assumed link masses of master_station/touch.py and a scripted hand, through
 * constant joint inertias (a simple model, not the real coupled one). Positions are
 * OpenHaptics' (mm; y up, z towards the user). The hand is a spring-damper on the
 * stylus pulling it along the paper's task (Figure 3): reach, descend onto the plane,
 * one circle pressing, lift, hold; written in the station's frame (m, z up, the
 * shoulder at the origin). The hand holds still until the forces are first enabled
 * (the station runs), then starts the task, as the simulated operator starts at t = 0.
 *
 * Environment (read at hdInitDevice):
 *   TELEOP_FAKE_HD_ERROR    no-device | calibration-manual | calibration-update
 *   TELEOP_FAKE_HD_STALL_MS the servo thread stops calling callbacks after this many ms
 *   TELEOP_FAKE_HD_FAULT_MS hdGetError reports HD_DEVICE_FAULT in frames after this
 *   TELEOP_FAKE_HD_SCRIPT   paper (default) | none (no hand)
 *   TELEOP_FAKE_HD_GRAVITY  0: no gravity
 *   TELEOP_FAKE_HD_BUTTON_MS button 1 is pressed from this many ms on (default: never)
 *   TELEOP_FAKE_HD_TRACE    a file: one line per enable, disable, stop, close
 * fake_hd_read() and fake_hd_inertia() are for the tests, not part of libHD.
 */
#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

typedef unsigned int HHD, HDenum, HDerror, HDCallbackCode;
typedef unsigned short HDushort;
typedef unsigned long HDSchedulerHandle;
typedef unsigned char HDboolean;
typedef HDCallbackCode (*HDSchedulerCallback)(void *);
typedef struct { HDerror errorCode; int internalErrorCode; HHD hHD; } HDErrorInfo;

#define HD_SUCCESS 0x0000
#define HD_INVALID_ENUM 0x0100
#define HD_INVALID_OPERATION 0x0102
#define HD_DEVICE_FAULT 0x0300
#define HD_COMM_CONFIG_ERROR 0x0303
#define HD_SCHEDULER_FULL 0x0501
#define HD_CURRENT_BUTTONS 0x2000
#define HD_CURRENT_POSITION 0x2050
#define HD_CURRENT_VELOCITY 0x2051
#define HD_CURRENT_JOINT_ANGLES 0x2100
#define HD_CURRENT_GIMBAL_ANGLES 0x2150
#define HD_DEVICE_MODEL_TYPE 0x2501
#define HD_CALIBRATION_STYLE 0x2555
#define HD_NOMINAL_MAX_FORCE 0x2603
#define HD_NOMINAL_MAX_CONTINUOUS_FORCE 0x2604
#define HD_CURRENT_JOINT_TORQUE 0x2703
#define HD_FORCE_OUTPUT 0x4000
#define HD_CALIBRATION_OK 0x5000
#define HD_CALIBRATION_NEEDS_UPDATE 0x5001
#define HD_CALIBRATION_NEEDS_MANUAL_INPUT 0x5002
#define HD_CALIBRATION_INKWELL (1 << 2)
#define HD_INVALID_HANDLE 0xFFFFFFFFu
#define HD_CALLBACK_DONE 0
#define HD_CALLBACK_CONTINUE 1

#define L 0.13335
#define G 9.81
#define M2 0.025
#define M3 0.03
#define MAX_CALLBACKS 8
static const double INERTIA[3] = {1.8e-4, 4.0e-4, 2.1e-4}; /* kg m^2, OpenHaptics' joints */
static const double FRICTION = 2e-4;                        /* N m s/rad */
static const double LIMITS[3][2] = {{-0.98, 0.98}, {0.0, 1.75}, {-0.81, 1.25}};
static const double HAND_K = 1500.0, HAND_B = 6.0;

static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_t thread;
static int running, opened, force_on, in_frame, frame_set, calibration;
static int stall_ms = -1, fault_ms = -1, button_ms = -1, script = 1, gravity = 1;
static long ticks, callback_calls, enables, disables;
static double t_s, t_go = -1.0, th[3], thd[3], frame_tau[3], applied[3];
static HDerror pending;
static FILE *trace;
static struct { HDSchedulerCallback fn; void *data; int active; } cbs[MAX_CALLBACKS];

static void note(const char *what) {
    if (trace) { fprintf(trace, "%s %ld\n", what, ticks); fflush(trace); }
}

static long env_long(const char *name, long fallback) {
    const char *v = getenv(name);
    return v && *v ? atol(v) : fallback;
}

/* The model's joints q from t (master_station/touch.py: model_joints). */
static void model_q(const double *t, double *q) {
    q[0] = -t[0]; q[1] = -t[1]; q[2] = 0.5 * M_PI - t[2] + t[1];
}

/* Tool position p (m, station frame) and Jacobian rows jac[i][j] = dp_i/dq_j. */
static void kinematics(const double *q, double *p, double jac[3][3]) {
    double s1 = sin(q[0]), c1 = cos(q[0]), s2 = sin(q[1]), c2 = cos(q[1]);
    double s23 = sin(q[1] + q[2]), c23 = cos(q[1] + q[2]);
    double r = L * c2 + L * c23, dr2 = -L * s2 - L * s23, dr3 = -L * s23;
    p[0] = r * c1; p[1] = r * s1; p[2] = -(L * s2 + L * s23);
    jac[0][0] = -r * s1; jac[0][1] = dr2 * c1; jac[0][2] = dr3 * c1;
    jac[1][0] = r * c1;  jac[1][1] = dr2 * s1; jac[1][2] = dr3 * s1;
    jac[2][0] = 0.0;     jac[2][1] = -(L * c2 + L * c23); jac[2][2] = -L * c23;
}

static double smooth(double a, double b, double t0, double t1, double t) {
    double u = t <= t0 ? 0.0 : t >= t1 ? 1.0 : (t - t0) / (t1 - t0);
    return a + (b - a) * u * u * (3.0 - 2.0 * u);
}

/* The hand's intended point (m, station frame) at time t: the paper's task. */
static void intent(double t, double *x) {
    const double start[3] = {0.105, 0.025, 0.075}, cx = 0.100, r = 0.018;
    const double above = 0.045, press = 0.033, t_circle = 5.0, period = 8.0;
    x[0] = smooth(start[0], cx + r, 1.0, 3.0, t);
    x[1] = smooth(start[1], 0.0, 1.0, 3.0, t);
    x[2] = smooth(smooth(start[2], above, 1.0, 3.0, t), press, 3.0, 5.0, t);
    if (t > t_circle) {
        double a = 2.0 * M_PI * fmin(t - t_circle, period) / period;
        x[0] = cx + r * cos(a); x[1] = r * sin(a);
        x[2] = smooth(press, above, t_circle + period, t_circle + period + 2.0, t);
    }
}

/* One physics substep of dt under the applied torques, gravity and the hand. */
static void substep(double dt) {
    double q[3], qd[3], p[3], jac[3][3], tq[3] = {0, 0, 0}, v[3];
    model_q(th, q);
    qd[0] = -thd[0]; qd[1] = -thd[1]; qd[2] = thd[1] - thd[2];
    kinematics(q, p, jac);
    for (int i = 0; i < 3; i++) v[i] = jac[i][0] * qd[0] + jac[i][1] * qd[1] + jac[i][2] * qd[2];
    if (script) {
        double xd[3], xn[3], f[3];
        double ts = t_go < 0.0 ? 0.0 : t_s - t_go; /* the task's clock */
        intent(ts, xd); intent(ts + 1e-4, xn);
        for (int i = 0; i < 3; i++) f[i] = HAND_K * (xd[i] - p[i]) + HAND_B * ((xn[i] - xd[i]) / 1e-4 - v[i]);
        for (int j = 0; j < 3; j++) tq[j] += jac[0][j] * f[0] + jac[1][j] * f[1] + jac[2][j] * f[2];
    }
    if (gravity) { /* minus the generalised gravity of the rods (touch.py's masses) */
        double c2 = cos(q[1]), c23 = cos(q[1] + q[2]);
        tq[1] += G * (c2 * (M2 * L / 2 + M3 * L) + M3 * L / 2 * c23);
        tq[2] += G * M3 * L / 2 * c23;
    }
    /* model torques to OpenHaptics' joints: A^T (touch.py: device_torques) */
    double tt[3] = {-tq[0], tq[2] - tq[1], -tq[2]};
    for (int i = 0; i < 3; i++) {
        double acc = (tt[i] + applied[i] - FRICTION * thd[i]) / INERTIA[i];
        thd[i] += dt * acc;
        th[i] += dt * thd[i];
        if (th[i] < LIMITS[i][0] || th[i] > LIMITS[i][1]) {
            th[i] = fmin(fmax(th[i], LIMITS[i][0]), LIMITS[i][1]);
            thd[i] = 0.0;
        }
    }
}

static void tick(void) {
    pthread_mutex_lock(&mu);
    for (int k = 0; k < 10; k++) { substep(1e-4); t_s += 1e-4; }
    ticks++;
    frame_set = 0;
    pthread_mutex_unlock(&mu);
    int stalled = stall_ms >= 0 && ticks > stall_ms;
    for (int i = 0; i < MAX_CALLBACKS && !stalled; i++) {
        if (!cbs[i].active) continue;
        callback_calls++;
        if (cbs[i].fn(cbs[i].data) == HD_CALLBACK_DONE) cbs[i].active = 0;
    }
    pthread_mutex_lock(&mu);
    if (!frame_set) applied[0] = applied[1] = applied[2] = 0.0; /* the watchdog */
    pthread_mutex_unlock(&mu);
}

static void *servo(void *arg) {
    (void)arg;
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    while (__atomic_load_n(&running, __ATOMIC_ACQUIRE)) {
        next.tv_nsec += 1000000;
        if (next.tv_nsec >= 1000000000) { next.tv_nsec -= 1000000000; next.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        tick();
    }
    return NULL;
}

/* ------------------------------------------------------------------ the HDAPI */

HHD hdInitDevice(const char *name) {
    (void)name;
    const char *err = getenv("TELEOP_FAKE_HD_ERROR");
    const char *path = getenv("TELEOP_FAKE_HD_TRACE");
    if (path && *path && !trace) trace = fopen(path, "a");
    if (err && strcmp(err, "no-device") == 0) { pending = HD_COMM_CONFIG_ERROR; return HD_INVALID_HANDLE; }
    if (opened) { pending = 0x0301; return HD_INVALID_HANDLE; } /* HD_DEVICE_ALREADY_INITIATED */
    calibration = !err ? HD_CALIBRATION_OK
        : strcmp(err, "calibration-manual") == 0 ? HD_CALIBRATION_NEEDS_MANUAL_INPUT
        : strcmp(err, "calibration-update") == 0 ? HD_CALIBRATION_NEEDS_UPDATE : HD_CALIBRATION_OK;
    stall_ms = (int)env_long("TELEOP_FAKE_HD_STALL_MS", -1);
    fault_ms = (int)env_long("TELEOP_FAKE_HD_FAULT_MS", -1);
    button_ms = (int)env_long("TELEOP_FAKE_HD_BUTTON_MS", -1);
    gravity = (int)env_long("TELEOP_FAKE_HD_GRAVITY", 1);
    const char *s = getenv("TELEOP_FAKE_HD_SCRIPT");
    script = !(s && strcmp(s, "none") == 0);
    /* the stylus held where the paper's operator starts, (0.105, 0.025, 0.075) m */
    th[0] = -0.23371; th[1] = 1.66307; th[2] = 1.12312;
    opened = 1;
    note("init");
    return 1;
}

void hdMakeCurrentDevice(HHD h) { (void)h; }
HHD hdGetCurrentDevice(void) { return opened ? 1 : HD_INVALID_HANDLE; }

void hdDisableDevice(HHD h) {
    (void)h;
    force_on = 0;
    opened = 0;
    note("close");
}

HDErrorInfo hdGetError(void) {
    HDErrorInfo e = {pending, 0, 1};
    if (!pending && fault_ms >= 0 && ticks > fault_ms) e.errorCode = HD_DEVICE_FAULT;
    pending = HD_SUCCESS;
    return e;
}

const char *hdGetErrorString(HDerror code) {
    switch (code) {
    case HD_SUCCESS: return "No error";
    case HD_COMM_CONFIG_ERROR: return "Device not found: no Touch is connected (fake libHD)";
    case HD_DEVICE_FAULT: return "Device fault (fake libHD)";
    case 0x0301: return "Device already initiated (fake libHD)";
    case HD_INVALID_ENUM: return "Invalid enumeration (fake libHD)";
    default: return "Unknown error (fake libHD)";
    }
}

void hdBeginFrame(HHD h) { (void)h; in_frame = 1; }

void hdEndFrame(HHD h) {
    (void)h;
    pthread_mutex_lock(&mu);
    for (int i = 0; i < 3; i++) applied[i] = force_on ? frame_tau[i] * 1e-3 : 0.0; /* mN m */
    frame_set = 1;
    frame_tau[0] = frame_tau[1] = frame_tau[2] = 0.0;
    pthread_mutex_unlock(&mu);
    in_frame = 0;
}

void hdEnable(HDenum cap) {
    if (cap != HD_FORCE_OUTPUT) { pending = HD_INVALID_ENUM; return; }
    if (t_go < 0.0) t_go = t_s; /* the hand starts the task once the forces are on */
    force_on = 1; enables++; note("enable");
}

void hdDisable(HDenum cap) {
    if (cap != HD_FORCE_OUTPUT) { pending = HD_INVALID_ENUM; return; }
    force_on = 0; disables++; note("disable");
}

HDboolean hdIsEnabled(HDenum cap) { return cap == HD_FORCE_OUTPUT && force_on; }

void hdGetDoublev(HDenum what, double *out) {
    double q[3], p[3], jac[3][3], qd[3];
    pthread_mutex_lock(&mu);
    model_q(th, q);
    qd[0] = -thd[0]; qd[1] = -thd[1]; qd[2] = thd[1] - thd[2];
    kinematics(q, p, jac);
    switch (what) {
    case HD_CURRENT_JOINT_ANGLES: memcpy(out, th, sizeof th); break;
    case HD_CURRENT_GIMBAL_ANGLES: out[0] = out[1] = out[2] = 0.0; break;
    case HD_CURRENT_POSITION: /* station frame (m) to OpenHaptics' (mm) */
        out[0] = p[1] * 1e3; out[1] = (p[2] + L) * 1e3; out[2] = (p[0] - L) * 1e3; break;
    case HD_CURRENT_VELOCITY: {
        double v[3];
        for (int i = 0; i < 3; i++) v[i] = jac[i][0] * qd[0] + jac[i][1] * qd[1] + jac[i][2] * qd[2];
        out[0] = v[1] * 1e3; out[1] = v[2] * 1e3; out[2] = v[0] * 1e3; break;
    }
    case HD_NOMINAL_MAX_FORCE: out[0] = 3.3; break;
    case HD_NOMINAL_MAX_CONTINUOUS_FORCE: out[0] = 0.88; break;
    default: pending = HD_INVALID_ENUM;
    }
    pthread_mutex_unlock(&mu);
}

void hdGetIntegerv(HDenum what, int *out) {
    if (what == HD_CURRENT_BUTTONS) *out = button_ms >= 0 && ticks >= button_ms ? 1 : 0;
    else if (what == HD_CALIBRATION_STYLE) *out = HD_CALIBRATION_INKWELL;
    else pending = HD_INVALID_ENUM;
}

const char *hdGetString(HDenum what) {
    if (what == HD_DEVICE_MODEL_TYPE) return "Touch (fake libHD)";
    pending = HD_INVALID_ENUM;
    return "";
}

void hdSetDoublev(HDenum what, const double *in) {
    if (what != HD_CURRENT_JOINT_TORQUE || !in_frame) { pending = HD_INVALID_OPERATION; return; }
    memcpy(frame_tau, in, sizeof frame_tau);
}

HDenum hdCheckCalibration(void) { return (HDenum)calibration; }

void hdUpdateCalibration(HDenum style) {
    (void)style;
    if (calibration == HD_CALIBRATION_NEEDS_UPDATE) calibration = HD_CALIBRATION_OK;
}

HDSchedulerHandle hdScheduleAsynchronous(HDSchedulerCallback fn, void *data, HDushort prio) {
    (void)prio;
    for (int i = 0; i < MAX_CALLBACKS; i++)
        if (!cbs[i].active) { cbs[i].fn = fn; cbs[i].data = data; cbs[i].active = 1; return (HDSchedulerHandle)i + 1; }
    pending = HD_SCHEDULER_FULL;
    return 0;
}

void hdUnschedule(HDSchedulerHandle h) {
    if (h >= 1 && h <= MAX_CALLBACKS) cbs[h - 1].active = 0;
}

void hdStartScheduler(void) {
    if (running) return;
    running = 1;
    pthread_create(&thread, NULL, servo, NULL);
}

void hdStopScheduler(void) {
    if (!running) return;
    __atomic_store_n(&running, 0, __ATOMIC_RELEASE);
    pthread_join(thread, NULL);
    note("stop");
}

/* ------------------------------------------------------------ for the tests */

/* force_on, ticks, callback_calls, enables, disables, applied[3] (N m), t[3], t_s */
void fake_hd_read(double *out) {
    pthread_mutex_lock(&mu);
    out[0] = force_on; out[1] = (double)ticks; out[2] = (double)callback_calls;
    out[3] = (double)enables; out[4] = (double)disables;
    for (int i = 0; i < 3; i++) { out[5 + i] = applied[i]; out[8 + i] = th[i]; }
    out[11] = t_s;
    pthread_mutex_unlock(&mu);
}

/* the joint inertias (kg m^2) and the viscous friction (N m s/rad) */
void fake_hd_inertia(double *out) { memcpy(out, INERTIA, sizeof INERTIA); out[3] = FRICTION; }
