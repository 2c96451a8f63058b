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
  VR_R_S = 0, VR_L_D, VR_L_Q, VR_PSI_M, VR_N_P, VR_J, VR_B, VR_OMEGA0, VR_THETA0, VR_V_DC,
  VR_U_A = 10, VR_U_B, VR_U_C, VR_T_LOAD, VR_ENABLE,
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


/* the shared PMSM (../pmsm_plant.h) on this model's parameters */
typedef struct {
  int substeps;
  double h, h2, h6, n_p, r_s, l_d, l_q, psi, b, ild, ilq, ij, kt, dl, v_dc, peak_i, peak_w;
} Plant;

#include "pmsm_plant.h"

static void plant_of(const Model *m, double dt, Plant *p) {
  memset(p, 0, sizeof *p);
  p->substeps = m->substeps;
  p->h = dt / m->substeps;
  p->h2 = 0.5 * p->h;
  p->h6 = p->h / 6.0;
  p->n_p = m->r[VR_N_P]; p->r_s = m->r[VR_R_S]; p->l_d = m->r[VR_L_D]; p->l_q = m->r[VR_L_Q];
  p->psi = m->r[VR_PSI_M]; p->b = m->r[VR_B];
  p->ild = 1.0 / p->l_d; p->ilq = 1.0 / p->l_q; p->ij = 1.0 / m->r[VR_J];
  p->kt = 1.5 * p->n_p; p->dl = p->l_d - p->l_q;
  p->v_dc = m->r[VR_V_DC];
}

/* one step of dt with the bridge switching: the phase voltages' vector (the zero sequence
 * dropped, as drive_hil.models.transforms.clarke) held */
static void step(Model *m, double dt) {
  Plant p;
  plant_of(m, dt, &p);
  const double ua_ = m->r[VR_U_A], ub_ = m->r[VR_U_B], uc_ = m->r[VR_U_C];
  const double u[3] = {(2.0 * ua_ - ub_ - uc_) / 3.0, (ub_ - uc_) * (1.0 / sqrt(3.0)),
                       m->r[VR_T_LOAD]};
  pmsm_step(&p, m->x, u);
}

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

static void defaults(Model *m) {
  memset(m->r, 0, sizeof m->r);
  m->r[VR_R_S] = 1.07; m->r[VR_L_D] = 2.3e-3; m->r[VR_L_Q] = 4.6e-3; m->r[VR_PSI_M] = 0.2;
  m->r[VR_N_P] = 4.0; m->r[VR_J] = 1.0e-3; m->r[VR_B] = 1.0e-4;
  m->r[VR_V_DC] = 300.0; m->r[VR_ENABLE] = 1.0;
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


/* output_enable 0: every switch open, the machine behind the freewheeling diodes (the
 * DC link v_dc), as the native plant's outputs off */
static void step_open(Model *m, double dt) {
  Plant p;
  plant_of(m, dt, &p);
  pmsm_open_step(&p, m->x, m->r[VR_T_LOAD]);
}

/* one communication step: the bridge switching (step) or open (step_open) */
static void advance(Model *m, double dt) {
  if (m->r[VR_ENABLE] < 0.5) step_open(m, dt);
  else step(m, dt);
}
#endif
