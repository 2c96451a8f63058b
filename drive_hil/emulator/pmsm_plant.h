/* drive-hil's PMSM in C, shared by the compiled engine (_rtengine.c) and the reference FMU
 * (fmu/pmsm_core.h): the RK4 stepper of drive_hil.emulator.plant.pmsm.make_stepper and the
 * open bridge of drive_hil.emulator.plant.pmsm_open, operation for operation (built with
 * -ffp-contract=off, so that both agree with the Python engine to the last bit).
 *
 * The includer defines `Plant` first, with at least: int substeps; double h, h2, h6, n_p,
 * r_s, l_d, l_q, psi, b, ild, ilq, ij, kt, dl, v_dc, peak_i, peak_w (the inverses and
 * products precomputed as _rtengine.c does). */
#ifndef DRIVE_HIL_PMSM_PLANT_H
#define DRIVE_HIL_PMSM_PLANT_H
#include <math.h>
#include <string.h>

static const double SQRT3 = 1.7320508075688772;

/* the peaks at a substep's end: the PMSM's phase currents from (i_d, i_q, theta_m) */
static void pmsm_track(Plant *p, double i_d, double i_q, double w, double th) {
  double te = p->n_p * th;
  double c = cos(te), s = sin(te);
  double alpha = i_d * c - i_q * s, beta = i_d * s + i_q * c;
  double hb = 0.5 * SQRT3 * beta;
  double ia = fabs(alpha), ib = fabs(-0.5 * alpha + hb), ic = fabs(-0.5 * alpha - hb);
  if (ia > p->peak_i) p->peak_i = ia;
  if (ib > p->peak_i) p->peak_i = ib;
  if (ic > p->peak_i) p->peak_i = ic;
  if (fabs(w) > p->peak_w) p->peak_w = fabs(w);
}

/* drive_hil.emulator.plant.pmsm.make_stepper, operation for operation */
static void pmsm_step(Plant *p, double *x, const double *u) {
  double i_d = x[0], i_q = x[1], w = x[2], th = x[3];
  double ua = u[0], ub = u[1], tl = u[2];
  const double n_p = p->n_p, r_s = p->r_s, l_d = p->l_d, l_q = p->l_q, psi = p->psi;
  const double b = p->b, ild = p->ild, ilq = p->ilq, ij = p->ij, kt = p->kt, dl = p->dl;
  const double h = p->h, h2 = p->h2, h6 = p->h6;
  for (int it = 0; it < p->substeps; it++) {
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
    pmsm_track(p, i_d, i_q, w, th);
  }
  x[0] = i_d; x[1] = i_q; x[2] = w; x[3] = th;
}

/* drive_hil.emulator.plant.pmsm_open: the PMSM behind the open bridge (the freewheeling
 * diodes), operation for operation */
#define OB_SQRT3_2 0.8660254037844386
#define OB_ZERO_A 1e-9
#define OB_CROSSING_A 1e-12
#define OB_CROSSING_V 1e-9
#define OB_MAX_EVENTS 8
#define OB_MAX_ITER 60
static const double OB_EX[3] = {1.0, -0.5, -0.5};
static const double OB_EY[3] = {0.0, OB_SQRT3_2, -OB_SQRT3_2};
static const double OB_TWO_THIRDS = 2.0 / 3.0;

static double ob_hold_voltage(const Plant *p, double g_d, double g_q, double di_d,
                              double di_q, double we, double i_d, double i_q) {
  double a = g_d * di_d + g_q * di_q + we * (g_q * i_d - g_d * i_q);
  return -a / (OB_TWO_THIRDS * (g_d * g_d * p->ild + g_q * g_q * p->ilq));
}

/* with every current at zero: the line-to-line back-EMF between the phases of the highest
 * and the lowest back-EMF, and those phases */
static double ob_emf_spread(const Plant *p, double w, double th, int *kmax_out,
                            int *kmin_out) {
  double te = p->n_p * th;
  double we = p->n_p * w;
  double ea = -we * p->psi * sin(te);
  double eb = we * p->psi * cos(te);
  double e0 = ea;
  double e1 = OB_EX[1] * ea + OB_EY[1] * eb;
  double e2 = OB_EX[2] * ea + OB_EY[2] * eb;
  int kmax = (e0 >= e1 && e0 >= e2) ? 0 : (e1 >= e2 ? 1 : 2);
  int kmin = (e0 < e1 && e0 < e2) ? 0 : (e1 < e2 ? 1 : 2);
  double emax = kmax == 0 ? e0 : (kmax == 1 ? e1 : e2);
  double emin = kmin == 0 ? e0 : (kmin == 1 ? e1 : e2);
  *kmax_out = kmax; *kmin_out = kmin;
  return emax - emin;
}

/* out: di_d, di_q, domega, u_d, u_q */
static void ob_derivative(const Plant *p, double i_d, double i_q, double w, double th,
                          double tl, const int *modes, double *out) {
  double te = p->n_p * th;
  double c = cos(te);
  double s = sin(te);
  double we = p->n_p * w;
  double v_dc = p->v_dc;
  double sum_x = 0.0, sum_y = 0.0;
  int free_k = -1, nfree = 0;
  for (int k = 0; k < 3; k++) {
    if (modes[k] == 0) {
      nfree += 1;
      free_k = k;
    } else if (modes[k] < 0) {
      sum_x += v_dc * OB_EX[k];
      sum_y += v_dc * OB_EY[k];
    }
  }
  if (nfree == 3) {
    out[0] = 0.0; out[1] = 0.0;
    out[2] = (p->kt * (p->psi + p->dl * i_d) * i_q - tl - p->b * w) * p->ij;
    out[3] = 0.0; out[4] = we * p->psi;
    return;
  }
  double ua = OB_TWO_THIRDS * sum_x;
  double ub = OB_TWO_THIRDS * sum_y;
  double u_d = ua * c + ub * s;
  double u_q = ub * c - ua * s;
  double di_d = (u_d - p->r_s * i_d + we * p->l_q * i_q) * p->ild;
  double di_q = (u_q - p->r_s * i_q - we * (p->l_d * i_d + p->psi)) * p->ilq;
  if (nfree == 1) {
    double g_d = OB_EX[free_k] * c + OB_EY[free_k] * s;
    double g_q = OB_EY[free_k] * c - OB_EX[free_k] * s;
    double v = ob_hold_voltage(p, g_d, g_q, di_d, di_q, we, i_d, i_q);
    double du_d = OB_TWO_THIRDS * v * g_d;
    double du_q = OB_TWO_THIRDS * v * g_q;
    u_d += du_d;
    u_q += du_q;
    di_d += du_d * p->ild;
    di_q += du_q * p->ilq;
  }
  out[0] = di_d; out[1] = di_q;
  out[2] = (p->kt * (p->psi + p->dl * i_d) * i_q - tl - p->b * w) * p->ij;
  out[3] = u_d; out[4] = u_q;
}

/* the terminal voltage that holds the blocked phase free_k at zero, at state x */
static double ob_free_voltage(const Plant *p, const double *x, const int *modes, int free_k) {
  double i_d = x[0], i_q = x[1], w = x[2], th = x[3];
  double te = p->n_p * th;
  double c = cos(te);
  double s = sin(te);
  double g_d = OB_EX[free_k] * c + OB_EY[free_k] * s;
  double g_q = OB_EY[free_k] * c - OB_EX[free_k] * s;
  double v_dc = p->v_dc;
  double sum_x = 0.0, sum_y = 0.0;
  for (int k = 0; k < 3; k++) {
    if (modes[k] < 0) {
      sum_x += v_dc * OB_EX[k];
      sum_y += v_dc * OB_EY[k];
    }
  }
  double ua = OB_TWO_THIRDS * sum_x;
  double ub = OB_TWO_THIRDS * sum_y;
  double we = p->n_p * w;
  double di_d = (ua * c + ub * s - p->r_s * i_d + we * p->l_q * i_q) * p->ild;
  double di_q = (ub * c - ua * s - p->r_s * i_q - we * (p->l_d * i_d + p->psi)) * p->ilq;
  return ob_hold_voltage(p, g_d, g_q, di_d, di_q, we, i_d, i_q);
}

static void ob_rk4(const Plant *p, const double *x, double h, double tl, const int *modes,
                   double *xo) {
  double i_d = x[0], i_q = x[1], w = x[2], th = x[3];
  double h2 = 0.5 * h;
  double k1[5], k2[5], k3[5], k4[5];
  ob_derivative(p, i_d, i_q, w, th, tl, modes, k1);
  double x1 = i_d + h2 * k1[0], y1 = i_q + h2 * k1[1], w1 = w + h2 * k1[2], t1 = th + h2 * w;
  ob_derivative(p, x1, y1, w1, t1, tl, modes, k2);
  double x2 = i_d + h2 * k2[0], y2 = i_q + h2 * k2[1], w2 = w + h2 * k2[2], t2 = th + h2 * w1;
  ob_derivative(p, x2, y2, w2, t2, tl, modes, k3);
  double x3 = i_d + h * k3[0], y3 = i_q + h * k3[1], w3 = w + h * k3[2], t3 = th + h * w2;
  ob_derivative(p, x3, y3, w3, t3, tl, modes, k4);
  double h6 = h / 6.0;
  xo[0] = i_d + h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]);
  xo[1] = i_q + h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]);
  xo[2] = w + h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]);
  xo[3] = th + h6 * (w + 2.0 * (w1 + w2) + w3);
}

static void ob_phase_currents(const Plant *p, const double *x, double *i) {
  double te = p->n_p * x[3];
  double c = cos(te);
  double s = sin(te);
  double ia = x[0] * c - x[1] * s;
  double ib = x[0] * s + x[1] * c;
  i[0] = ia;
  i[1] = OB_EX[1] * ia + OB_EY[1] * ib;
  i[2] = OB_EX[2] * ia + OB_EY[2] * ib;
}

static void ob_settle(const Plant *p, double *x, int *modes) {
  int conducting = (modes[0] != 0) + (modes[1] != 0) + (modes[2] != 0);
  double i_d = x[0], i_q = x[1], w = x[2], th = x[3];
  if (conducting <= 1) {
    int kmax, kmin;
    modes[0] = modes[1] = modes[2] = 0;
    double spread = ob_emf_spread(p, w, th, &kmax, &kmin);
    if (spread > p->v_dc && kmax != kmin) {
      modes[kmax] = -1;
      modes[kmin] = 1;
    }
    x[0] = 0.0; x[1] = 0.0;
    return;
  }
  if (conducting == 3) return;
  int free_k = modes[0] == 0 ? 0 : (modes[1] == 0 ? 1 : 2);
  double te = p->n_p * th;
  double g_d = OB_EX[free_k] * cos(te) + OB_EY[free_k] * sin(te);
  double g_q = OB_EY[free_k] * cos(te) - OB_EX[free_k] * sin(te);
  double i_x = g_d * i_d + g_q * i_q;
  if (i_x >= OB_ZERO_A || i_x <= -OB_ZERO_A) {
    modes[free_k] = i_x > 0.0 ? 1 : -1;
    return;
  }
  double y[4] = {i_d - i_x * g_d, i_q - i_x * g_q, w, th};
  double v = ob_free_voltage(p, y, modes, free_k);
  if (v < 0.0) modes[free_k] = 1;
  else if (v > p->v_dc) modes[free_k] = -1;
  x[0] = y[0]; x[1] = y[1];
}

/* pmsm_open._guard: positive while the modes hold */
static double ob_guard(const Plant *p, const double *x, const int *modes, int event) {
  if (event < 3) {
    double cur[3];
    ob_phase_currents(p, x, cur);
    return cur[event] * modes[event];
  }
  if (event == 5) {
    int kmax, kmin;
    return p->v_dc - ob_emf_spread(p, x[2], x[3], &kmax, &kmin);
  }
  int free_k = modes[0] == 0 ? 0 : (modes[1] == 0 ? 1 : 2);
  double v = ob_free_voltage(p, x, modes, free_k);
  return event == 3 ? v : p->v_dc - v;
}

static double ob_locate(const Plant *p, const double *x, double h, double tl,
                        const int *modes, int event, double g_end) {
  double xt[4];
  double g_a = ob_guard(p, x, modes, event);
  if (g_a <= 0.0) return 0.0;
  double tol = event < 3 ? OB_CROSSING_A : OB_CROSSING_V;
  double a = 0.0, b = h, g_b = g_end;
  int side = 0;
  double t = h;
  for (int it = 0; it < OB_MAX_ITER; it++) {
    t = (a * g_b - b * g_a) / (g_b - g_a);
    ob_rk4(p, x, t, tl, modes, xt);
    double g_t = ob_guard(p, xt, modes, event);
    if (-tol < g_t && g_t < tol) break;
    if (g_t > 0.0) {
      a = t; g_a = g_t;
      if (side == 1) g_b *= 0.5;
      side = 1;
    } else {
      b = t; g_b = g_t;
      if (side == -1) g_a *= 0.5;
      side = -1;
    }
  }
  return t;
}

static int ob_events(const int *modes, int *out) {
  int nfree = (modes[0] == 0) + (modes[1] == 0) + (modes[2] == 0), n = 0;
  if (nfree == 3) {
    out[0] = 5;
    return 1;
  }
  for (int k = 0; k < 3; k++)
    if (modes[k] != 0) out[n++] = k;
  if (nfree == 1) {
    out[n++] = 3;
    out[n++] = 4;
  }
  return n;
}

static void ob_substep(const Plant *p, double *x, double h, double tl, int *modes) {
  double remaining = h, xn[4];
  int events[5];
  for (int n_event = 0; n_event < OB_MAX_EVENTS + 1; n_event++) {
    ob_rk4(p, x, remaining, tl, modes, xn);
    int first = -1;
    double t_first = remaining;
    if (n_event < OB_MAX_EVENTS) {
      int ne = ob_events(modes, events);
      for (int i = 0; i < ne; i++) {
        double g = ob_guard(p, xn, modes, events[i]);
        if (g < 0.0) {
          double t = ob_locate(p, x, remaining, tl, modes, events[i], g);
          if (first < 0 || t < t_first) {
            first = events[i]; t_first = t;
          }
        }
      }
    }
    if (first < 0) {
      memcpy(x, xn, sizeof xn);
      break;
    }
    if (t_first > 0.0) {
      ob_rk4(p, x, t_first, tl, modes, xn);
      memcpy(x, xn, sizeof xn);
    }
    remaining -= t_first;
    if (first < 3) {
      modes[first] = 0;
      ob_settle(p, x, modes);
    } else if (first == 5) {
      int kmax, kmin;
      ob_emf_spread(p, x[2], x[3], &kmax, &kmin);
      modes[kmax] = -1;
      modes[kmin] = 1;
    } else {
      int free_k = modes[0] == 0 ? 0 : (modes[1] == 0 ? 1 : 2);
      modes[free_k] = first == 3 ? 1 : -1;
    }
  }
  if (modes[0] == 0 || modes[1] == 0 || modes[2] == 0) ob_settle(p, x, modes);
}

static void ob_modes_of(const Plant *p, const double *x, int *modes) {
  double cur[3];
  ob_phase_currents(p, x, cur);
  for (int k = 0; k < 3; k++)
    modes[k] = (-OB_ZERO_A < cur[k] && cur[k] < OB_ZERO_A) ? 0 : (cur[k] > 0.0 ? 1 : -1);
}

static void pmsm_open_step(Plant *p, double *x, double tl) {
  int modes[3];
  ob_modes_of(p, x, modes);
  ob_settle(p, x, modes);
  for (int it = 0; it < p->substeps; it++) {
    ob_substep(p, x, p->h, tl, modes);
    pmsm_track(p, x[0], x[1], x[2], x[3]);
  }
}

/* (u_d, u_q) the open bridge applies at state x (pmsm_open.open_voltage) */
static void pmsm_open_voltage(const Plant *p, const double *x, double tl, double *ud,
                              double *uq) {
  int modes[3];
  double y[4] = {x[0], x[1], x[2], x[3]}, out[5];
  ob_modes_of(p, y, modes);
  ob_settle(p, y, modes);
  ob_derivative(p, y[0], y[1], y[2], y[3], tl, modes, out);
  *ud = out[3];
  *uq = out[4];
}

#endif
