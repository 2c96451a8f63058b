/* drive-hil's PMSM for its reference FMUs (FMI 2.0: pmsm_fmu.c, FMI 3.0: pmsm_fmu3.c).
 *
 * Seed 001's machine (Kim, Baik, Joo, Youn), the arithmetic of
 * drive_hil.emulator.plant.pmsm.make_stepper operation for operation, built with
 * -ffp-contract=off: driven with the same phase voltages it follows the native plant to the
 * last bit. Inputs: the star phase voltages u_a, u_b, u_c (their zero sequence drives no
 * current) and the load torque; outputs: the mechanical angle and speed, the phase currents,
 * the torque and the rotor-frame currents. A step integrates in `substeps` classical RK4
 * steps with the input held. The value references are those of modelDescription.xml, which
 * drive_hil/emulator/fmu/build.py writes from the same table (VARIABLES). */
#ifndef DRIVE_HIL_PMSM_CORE_H
#define DRIVE_HIL_PMSM_CORE_H
#include <math.h>
#include <stdlib.h>
#include <string.h>

enum {
  VR_R_S = 0, VR_L_D, VR_L_Q, VR_PSI_M, VR_N_P, VR_J, VR_B, VR_OMEGA0, VR_THETA0,
  VR_U_A = 10, VR_U_B, VR_U_C, VR_T_LOAD,
  VR_THETA_M = 20, VR_OMEGA_M, VR_I_A, VR_I_B, VR_I_C, VR_T_E, VR_I_D, VR_I_Q,
  VR_SUBSTEPS = 100
};
#define N_REAL 28

typedef struct {
  double r[N_REAL];
  int substeps;
  double x[4]; /* i_d, i_q, omega_m, theta_m */
  double time;
} Model;

static const double SQRT3 = 1.7320508075688772;

static void outputs(Model *m) {
  double th = m->r[VR_N_P] * m->x[3];
  double c = cos(th), s = sin(th);
  double alpha = m->x[0] * c - m->x[1] * s, beta = m->x[0] * s + m->x[1] * c;
  double hb = 0.5 * SQRT3 * beta;
  m->r[VR_I_A] = alpha;
  m->r[VR_I_B] = -0.5 * alpha + hb;
  m->r[VR_I_C] = -0.5 * alpha - hb;
  m->r[VR_I_D] = m->x[0];
  m->r[VR_I_Q] = m->x[1];
  m->r[VR_OMEGA_M] = m->x[2];
  m->r[VR_THETA_M] = m->x[3];
  m->r[VR_T_E] = 1.5 * m->r[VR_N_P] *
                 (m->r[VR_PSI_M] * m->x[1] + (m->r[VR_L_D] - m->r[VR_L_Q]) * m->x[0] * m->x[1]);
}

/* one step of h in n RK4 substeps (plant.pmsm.make_stepper's stepper) */
static void step(Model *m, double dt) {
  const double n_p = m->r[VR_N_P], r_s = m->r[VR_R_S], l_d = m->r[VR_L_D];
  const double l_q = m->r[VR_L_Q], psi = m->r[VR_PSI_M], b = m->r[VR_B];
  const double ild = 1.0 / l_d, ilq = 1.0 / l_q, ij = 1.0 / m->r[VR_J];
  const double kt = 1.5 * n_p, dl = l_d - l_q;
  const double ua_ = m->r[VR_U_A], ub_ = m->r[VR_U_B], uc_ = m->r[VR_U_C];
  /* drive_hil.models.transforms.clarke: the zero sequence dropped */
  const double ua = (2.0 * ua_ - ub_ - uc_) / 3.0, ub = (ub_ - uc_) * (1.0 / sqrt(3.0));
  const double tl = m->r[VR_T_LOAD];
  const double h = dt / m->substeps, h2 = 0.5 * h, h6 = h / 6.0;
  double i_d = m->x[0], i_q = m->x[1], w = m->x[2], th = m->x[3];
  for (int it = 0; it < m->substeps; it++) {
    double te, c, s, we, a1, b1, c1, d1, x1, y1, w1, t1, a2, b2, c2, d2, x2, y2, w2, t2;
    double a3, b3, c3, d3, x3, y3, w3, t3, a4, b4, c4;
    te = n_p * th; c = cos(te); s = sin(te); we = n_p * w;
    a1 = (ua * c + ub * s - r_s * i_d + we * l_q * i_q) * ild;
    b1 = (ub * c - ua * s - r_s * i_q - we * (l_d * i_d + psi)) * ilq;
    c1 = (kt * (psi + dl * i_d) * i_q - tl - b * w) * ij;
    d1 = w;
    x1 = i_d + h2 * a1; y1 = i_q + h2 * b1; w1 = w + h2 * c1; t1 = th + h2 * d1;
    te = n_p * t1; c = cos(te); s = sin(te); we = n_p * w1;
    a2 = (ua * c + ub * s - r_s * x1 + we * l_q * y1) * ild;
    b2 = (ub * c - ua * s - r_s * y1 - we * (l_d * x1 + psi)) * ilq;
    c2 = (kt * (psi + dl * x1) * y1 - tl - b * w1) * ij;
    d2 = w1;
    x2 = i_d + h2 * a2; y2 = i_q + h2 * b2; w2 = w + h2 * c2; t2 = th + h2 * d2;
    te = n_p * t2; c = cos(te); s = sin(te); we = n_p * w2;
    a3 = (ua * c + ub * s - r_s * x2 + we * l_q * y2) * ild;
    b3 = (ub * c - ua * s - r_s * y2 - we * (l_d * x2 + psi)) * ilq;
    c3 = (kt * (psi + dl * x2) * y2 - tl - b * w2) * ij;
    d3 = w2;
    x3 = i_d + h * a3; y3 = i_q + h * b3; w3 = w + h * c3; t3 = th + h * d3;
    te = n_p * t3; c = cos(te); s = sin(te); we = n_p * w3;
    a4 = (ua * c + ub * s - r_s * x3 + we * l_q * y3) * ild;
    b4 = (ub * c - ua * s - r_s * y3 - we * (l_d * x3 + psi)) * ilq;
    c4 = (kt * (psi + dl * x3) * y3 - tl - b * w3) * ij;
    (void)t3;
    i_d += h6 * (a1 + 2.0 * (a2 + a3) + a4);
    i_q += h6 * (b1 + 2.0 * (b2 + b3) + b4);
    w += h6 * (c1 + 2.0 * (c2 + c3) + c4);
    th += h6 * (d1 + 2.0 * (d2 + d3) + w3);
  }
  m->x[0] = i_d; m->x[1] = i_q; m->x[2] = w; m->x[3] = th;
}

static void defaults(Model *m) {
  memset(m->r, 0, sizeof m->r);
  m->r[VR_R_S] = 1.07; m->r[VR_L_D] = 2.3e-3; m->r[VR_L_Q] = 4.6e-3; m->r[VR_PSI_M] = 0.2;
  m->r[VR_N_P] = 4.0; m->r[VR_J] = 1.0e-3; m->r[VR_B] = 1.0e-4;
  m->substeps = 2;
  m->x[0] = m->x[1] = 0.0;
  m->x[2] = m->x[3] = 0.0;
  m->time = 0.0;
}

static void start(Model *m) {
  m->x[0] = m->x[1] = 0.0;
  m->x[2] = m->r[VR_OMEGA0];
  m->x[3] = m->r[VR_THETA0];
  outputs(m);
}

#endif
