/* The compiled tick engine of drive-hil's emulator (optional; drive_hil/emulator/engine.py
 * falls back to the pure-Python engine where this module is not built).
 *
 * Everything that happens once per control period runs here: the sleep to an absolute
 * deadline, draining and classifying the commands (ID, length, E2E CRC and counter,
 * sequence), choosing the command, stepping the plant, packing and sending the sensor frames,
 * and the records (trace rows, frames) in two buffers that Python streams to the spools.
 * What happens rarely returns to Python as an event and the loop resumes where it stopped:
 * a frame that is not a command, a status period, a trip, the watchdog, full record buffers.
 *
 * The arithmetic is the Python engine's, operation for operation (the PMSM and SRM fast
 * steppers of drive_hil/emulator/plant/), and the module is compiled with -ffp-contract=off
 * so that no multiply-add is fused: both engines give the same trace to the last bit
 * (tests/test_engine.py).
 *
 * Wire formats: python-can's udp_multicast datagram (a msgpack map laid out as python-can
 * writes it; any other layout goes to Python's decoder) and SocketCAN's can_frame and
 * canfd_frame. The message layouts come from the DBC through drive_hil.wire.protocol.Codec.
 */
#include "cwire.h"

#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>

#define ROW_MAX 16

/* events returned to Python by run() */
enum { EV_DONE = 0, EV_FRAME = 1, EV_RAW = 2, EV_STATUS = 3, EV_SAFE = 4, EV_RESET = 5,
       EV_WRITE_ERROR = 6, EV_SEND_ERROR = 7, EV_CLIPPED = 8 };
/* why the safe state was entered (EV_SAFE) */
enum { SAFE_OVERCURRENT = 1, SAFE_OVERSPEED = 2, SAFE_WATCHDOG = 3, SAFE_PEER_LOST = 4,
       SAFE_INVALID = 5 };
/* where run() resumes inside a lockstep cycle */
enum { LS_START = 100, LS_OFFER, LS_WAIT, LS_TRIP, LS_AFTER_TRIP, LS_DONE };
/* where run() resumes inside a tick */
enum { PH_START = 0, PH_RECV, PH_TRIP, PH_RESET, PH_STATUS, PH_SENSORS, PH_END_OF_TICK,
       PH_FINISHED };
/* ------------------------------------------------------------------ plants */
enum { MOTOR_PMSM = 0, MOTOR_SRM = 1 };
typedef struct {
  int motor, substeps;
  double dt, h, h2, h6;
  /* PMSM */
  double n_p, r_s, l_d, l_q, psi, b, ild, ilq, ij, kt, dl;
  /* SRM */
  double n_r, r, psi_s, a0, a1, a2, a3, pa0, pa1, pa2, pa3, d1, d2, d3, sh1, sh2;
  double v_dc;
  int safe_open; /* PMSM: outputs off opens all six switches (else the zero vector) */
  /* the last period's largest |phase current| and |speed| at its substeps' ends (trips) */
  double peak_i, peak_w;
} Plant;

#include "pmsm_plant.h"

/* the SRM's derivative with the diodes (drive_hil.emulator.plant.srm.make_stepper's f) */
static void srm_f(const Plant *p, double i1, double i2, double i3, double w, double th,
                  const double *u, double *out) {
  const double ik_[3] = {i1, i2, i3}, sh_[3] = {0.0, p->sh1, p->sh2};
  double te = 0.0;
  for (int k = 0; k < 3; k++) {
    double ik = ik_[k], uk = u[k];
    double t1 = p->n_r * th - sh_[k];
    double c1 = cos(t1), s1 = sin(t1);
    double c2 = c1 * c1 - s1 * s1, s2 = 2.0 * s1 * c1;
    double c3 = c2 * c1 - s2 * s1, s3 = s2 * c1 + c2 * s1;
    double lj = p->pa0 - p->pa1 * c1 - p->pa2 * c2 - p->pa3 * c3;
    double dl = p->d1 * s1 + p->d2 * s2 + p->d3 * s3;
    /* the winding on the signed current inside a substep; the diodes: no torque from a
     * negative current, and the substep's clamp at zero (srm_step) */
    out[k] = (uk - p->r * ik - dl * w * ik) / lj;
    if (ik > 0.0) te += 0.5 * ik * ik * dl;
  }
  out[3] = (te - p->b * w - u[3]) * p->ij;
}

static void srm_step(Plant *p, double *x, const double *u) {
  double i1 = x[0], i2 = x[1], i3 = x[2], w = x[3], th = x[4];
  const double h = p->h, h2 = p->h2, h6 = p->h6;
  double k1[4], k2[4], k3[4], k4[4];
  for (int it = 0; it < p->substeps; it++) {
    srm_f(p, i1, i2, i3, w, th, u, k1);
    srm_f(p, i1 + h2 * k1[0], i2 + h2 * k1[1], i3 + h2 * k1[2], w + h2 * k1[3], th + h2 * w, u,
          k2);
    double w2 = w + h2 * k1[3];
    srm_f(p, i1 + h2 * k2[0], i2 + h2 * k2[1], i3 + h2 * k2[2], w + h2 * k2[3], th + h2 * w2,
          u, k3);
    double w3 = w + h2 * k2[3];
    srm_f(p, i1 + h * k3[0], i2 + h * k3[1], i3 + h * k3[2], w + h * k3[3], th + h * w3, u,
          k4);
    double w4 = w + h * k3[3];
    i1 += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]);
    i2 += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]);
    i3 += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]);
    th += h6 * (w + 2.0 * (w2 + w3) + w4);
    w += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]);
    i1 = i1 > 0.0 ? i1 : 0.0;
    i2 = i2 > 0.0 ? i2 : 0.0;
    i3 = i3 > 0.0 ? i3 : 0.0;
    if (i1 > p->peak_i) p->peak_i = i1;
    if (i2 > p->peak_i) p->peak_i = i2;
    if (i3 > p->peak_i) p->peak_i = i3;
    if (fabs(w) > p->peak_w) p->peak_w = fabs(w);
  }
  x[0] = i1; x[1] = i2; x[2] = i3; x[3] = w; x[4] = th;
}

/* phase currents of the state (PMSM: dq_to_abc at the electrical angle) */
static void plant_currents(const Plant *p, const double *x, double *i) {
  if (p->motor == MOTOR_PMSM) {
    double th = p->n_p * x[3];
    double c = cos(th), s = sin(th);
    double alpha = x[0] * c - x[1] * s, beta = x[0] * s + x[1] * c;
    double hb = 0.5 * SQRT3 * beta;
    i[0] = alpha;
    i[1] = -0.5 * alpha + hb;
    i[2] = -0.5 * alpha - hb;
  } else {
    i[0] = x[0]; i[1] = x[1]; i[2] = x[2];
  }
}

static inline double plant_angle(const Plant *p, const double *x) {
  return p->motor == MOTOR_PMSM ? x[3] : x[4];
}
static inline double plant_speed(const Plant *p, const double *x) {
  return p->motor == MOTOR_PMSM ? x[2] : x[3];
}
static inline int plant_inputs(const Plant *p) { return p->motor == MOTOR_PMSM ? 2 : 3; }
static inline int plant_states(const Plant *p) { return p->motor == MOTOR_PMSM ? 4 : 5; }

static void plant_outputs_off(const Plant *p, double *u) {
  if (p->motor == MOTOR_PMSM) {
    /* open: NaN marks the open bridge for the stepper; short: the zero voltage vector */
    u[0] = p->safe_open ? NAN : 0.0; u[1] = u[0];
  } else {
    u[0] = u[1] = u[2] = p->safe_open ? -p->v_dc : 0.0; /* short: zero-voltage freewheel */
  }
}

/* the inverter: drive_hil.emulator.inverter.limit_star_voltage (PMSM) and the SRM's clip */
static int plant_command(const Plant *p, double ua, double ub, double uc, double *u) {
  if (p->motor == MOTOR_PMSM) {
    double alpha = (2.0 * ua - ub - uc) / 3.0, beta = (ub - uc) * (1.0 / SQRT3);
    double mag = sqrt(alpha * alpha + beta * beta);
    double vmax = p->v_dc / SQRT3;
    if (mag > vmax) {
      double k = vmax / mag;
      u[0] = alpha * k; u[1] = beta * k;
      return 1;
    }
    u[0] = alpha; u[1] = beta;
    return 0;
  }
  double v = p->v_dc, in[3] = {ua, ub, uc};
  int sat = 0;
  for (int k = 0; k < 3; k++) {
    double c = in[k] > v ? v : in[k] < -v ? -v : in[k];
    sat |= c != in[k];
    u[k] = c;
  }
  return sat;
}

/* one trace row (the adapters' trace_row); returns its width */
static int plant_row(const Plant *p, double t, const double *x, const double *u, double tl,
                     double *row) {
  if (p->motor == MOTOR_PMSM) {
    double th = p->n_p * x[3];
    double c = cos(th), s = sin(th);
    row[0] = t; row[1] = x[0]; row[2] = x[1]; row[3] = x[2]; row[4] = x[3];
    row[5] = 1.5 * p->n_p * (p->psi * x[1] + (p->l_d - p->l_q) * x[0] * x[1]);
    row[6] = tl;
    if (isnan(u[0])) {
      pmsm_open_voltage(p, x, tl, &row[7], &row[8]);
    } else {
      row[7] = u[0] * c + u[1] * s;
      row[8] = -u[0] * s + u[1] * c;
    }
    return 9;
  }
  double te = 0.0;
  for (int k = 0; k < 3; k++) {
    double thj = p->n_r * x[4] - k * p->sh1;
    double dl = p->n_r * p->psi_s * (p->a1 * sin(thj) + 2 * p->a2 * sin(2 * thj) +
                                     3 * p->a3 * sin(3 * thj));
    te += 0.5 * (x[k] * x[k]) * dl;
  }
  row[0] = t;
  for (int k = 0; k < 5; k++) row[1 + k] = x[k];
  row[6] = te; row[7] = tl;
  row[8] = u[0]; row[9] = u[1]; row[10] = u[2];
  return 11;
}

/* ------------------------------------------------------------------ load profiles */
enum { LOAD_NONE = 0, LOAD_CONSTANT, LOAD_STEP, LOAD_RANDOM };
typedef struct {
  int kind;
  double torque, start, end, hold;
  double *table;
  Py_ssize_t n_table;
} Load;

/* drive_hil.emulator.load.LoadProfile.__call__ */
static double load_at(const Load *l, double t) {
  if (l->kind == LOAD_NONE || t >= l->end) return 0.0;
  if (l->kind == LOAD_CONSTANT) return l->torque;
  if (t < l->start) return 0.0;
  if (l->kind == LOAD_STEP) return l->torque;
  Py_ssize_t i = (Py_ssize_t)((t - l->start) / l->hold);
  if (i > l->n_table - 1) i = l->n_table - 1;
  return l->table[i];
}

/* ------------------------------------------------------------------ records */
/* A ring of fixed-size records from the loop (the one producer) to the writer thread (the one
 * consumer), lock-free: each side moves only its own index. The writer streams them to the
 * spool file as they are, so the records never wait for Python and memory stays bounded. */
typedef struct {
  uint8_t *buf;
  long long cap, head, tail; /* head and tail count records; written with __atomic */
  size_t rec;
  int fd;
  long long written;
} Ring;

/* ------------------------------------------------------------------ the engine object */
typedef struct {
  PyObject_HEAD
  Wire w;
  int fd_frames;
  long long tx;
  /* messages and the signal indices the loop writes and reads, by DBC name */
  Msg cmd, enc, cur;
  int ci_counter, ci_answers, ci_va, ci_vb, ci_vc, ci_enable;
  int ei_seq, ei_angle, ei_speed, ei_status, ei_ia, ei_ib, ei_ic, ei_vdc, ei_time;
  int ui_seq, ui_ia, ui_ib, ui_ic;
  int enc_counter, cur_counter;
  uint32_t own_ids[8];
  int n_own;
  int foreign_mask;
  double angle_res, sample_time_max, v_dc_wire;
  int encoder_counts, seq_modulo, seq_low_mask, status_saturated;
  double speed_lo, speed_hi, cur_lo, cur_hi;
  /* plant and run */
  Plant plant;
  Load load;
  double x[5], u[3];
  long long n, period_ns, spin_ns, t0, due, k;
  int status_every, watchdog, reset_after, phase;
  double i_max, w_max;
  /* command selection */
  long long newest, applied, no_new;
  int heard_cmd; /* a valid command frame came during this tick (of any sample) */
  int have_newest;
  double newest_cmd[MAX_SIGS];
  long long *sent; /* publication time of each sample, by seq; 0: not published */
  unsigned char *lost_mark; /* counted lost at its tick, by seq: its late answer takes it back */
  long long wall_to_clock, late_publication_ns;
  int safe, reset_pending;
  double sim_time, last_cmd_t;
  /* counters */
  long long used, late, disabled, saturated, misses, emulator_misses, commands_lost;
  long long tick_misses, overrun_periods, overrun_events, worst_overrun_ns, rx_total;
  long long reasons[R_COUNT];
  long long first_reject_ns[R_COUNT];
  long long heard_ns;
  int safe_why;
  double safe_value;
  E2ERx e2e;
  Dur latency, lateness;
  /* CycleMonitor of the commands */
  double mon_cycle, mon_lo, mon_hi, mon_timeout, mon_last;
  int mon_have, mon_abs_min_set, mon_abs_max_set;
  double mon_abs_min, mon_abs_max;
  long long mon_count, mon_early, mon_late, mon_timeouts, mon_no_new;
  /* records: rings streamed to the spools by the writer thread */
  Ring frames, rows;
  int row_width, writer_running, writer_stop, write_errno, write_which;
  long long record_waits;
  pthread_t writer;
  /* EmulatorStatus and EmulatorTiming, sent from here every status period */
  Msg status, timing;
  int si_state, si_fault, si_time, si_missed, si_rx, state_running, state_safe, fault_none;
  int fault, status_counter, timing_counter;
  double timing_values[MAX_SIGS], sim_time_max, missed_max, rx_errors_max;
  long long lost_base, rejected_base, rx_extra, missed_on_wire;
  /* lockstep */
  int lockstep, invalid_offers, matched;
  long long command_timeout_ns, peer_timeout_ns, first_ns, offer_ns, reoffers, would_miss;
  long long n_done;
  /* the frame handed to Python (EV_FRAME / EV_RAW) */
  uint8_t pending[4096];
  int n_pending, pending_flags;
  uint32_t pending_id;
  double pending_ts;
} Engine;

static void ring_put(Engine *e, Ring *r, const void *rec) {
  long long head = r->head; /* only this thread writes head */
  while (head - __atomic_load_n(&r->tail, __ATOMIC_ACQUIRE) >= r->cap) {
    if (__atomic_load_n(&e->write_errno, __ATOMIC_ACQUIRE) || !e->writer_running) return;
    e->record_waits++; /* the disk is slower than the run: wait for the writer */
    struct timespec pause = {0, 50000};
    nanosleep(&pause, NULL);
  }
  memcpy(r->buf + (size_t)(head % r->cap) * r->rec, rec, r->rec);
  __atomic_store_n(&r->head, head + 1, __ATOMIC_RELEASE);
}

/* everything the ring holds now, to its file: 0, or -1 with the errno in *err */
static int ring_flush(Ring *r, int *err) {
  long long head = __atomic_load_n(&r->head, __ATOMIC_ACQUIRE), tail = r->tail;
  while (tail < head) {
    long long i = tail % r->cap, n = head - tail;
    if (i + n > r->cap) n = r->cap - i;
    const uint8_t *p = r->buf + (size_t)i * r->rec;
    size_t len = (size_t)n * r->rec;
    while (len) {
      ssize_t w = write(r->fd, p, len);
      if (w < 0) {
        if (errno == EINTR) continue;
        *err = errno;
        return -1;
      }
      p += w;
      len -= (size_t)w;
    }
    tail += n;
    r->written += n;
    __atomic_store_n(&r->tail, tail, __ATOMIC_RELEASE);
  }
  return 0;
}

static void *writer_main(void *arg) {
  Engine *e = arg;
  sigset_t all;
  sigfillset(&all);
  pthread_sigmask(SIG_BLOCK, &all, NULL); /* signals are the loop's to take */
  for (;;) {
    int stop = __atomic_load_n(&e->writer_stop, __ATOMIC_ACQUIRE), err = 0;
    if (ring_flush(&e->frames, &err) < 0 || ring_flush(&e->rows, &err) < 0) {
      __atomic_store_n(&e->write_which, e->frames.tail < e->frames.head ? 0 : 1,
                       __ATOMIC_RELEASE);
      __atomic_store_n(&e->write_errno, err, __ATOMIC_RELEASE);
      return NULL;
    }
    if (stop) return NULL;
    struct timespec pause = {0, 2000000};
    nanosleep(&pause, NULL);
  }
}

static void record_frame(Engine *e, double ts, uint32_t id, const uint8_t *data, int n,
                         int rx, int fd) {
  uint8_t r[SPOOL_FRAME];
  /* lockstep records on simulated time: what it sent at its sample's time, what it received
   * half a period later (drive_hil.emulator.node.EmulatorNode._emit, _classify) */
  if (e->lockstep) ts = rx ? e->sim_time + 0.5 * e->plant.dt : e->sim_time;
  memcpy(r, &ts, 8);
  memcpy(r + 8, &id, 4);
  r[12] = (uint8_t)n;
  r[13] = (uint8_t)((rx ? 1 : 0) | (fd ? 2 : 0));
  memset(r + 14, 0, 64);
  memcpy(r + 14, data, (size_t)n);
  ring_put(e, &e->frames, r);
}

/* One frame onto the bus; the loop's own frames are recorded and counted here, what Python
 * sends through send() is Python's to count and record. 0, or -1 with errno. */
static int engine_emit(Engine *e, uint32_t id, const uint8_t *data, int n, int record) {
  double ts = 0;
  if (wire_send(&e->w, id, data, n, &ts) < 0) return -1;
  if (record) {
    record_frame(e, ts, id, data, n, 0, e->w.fd_frames && n > 8);
    e->tx++;
  }
  return 0;
}

/* ------------------------------------------------------------------ receiving */
static void reject(Engine *e, int reason) {
  e->reasons[reason]++;
  if (e->first_reject_ns[reason] < 0) e->first_reject_ns[reason] = mono_ns();
}

static void monitor_frame(Engine *e, double t_s) {
  double last = e->mon_last;
  int had = e->mon_have;
  e->mon_last = t_s;
  e->mon_have = 1;
  e->mon_count++;
  if (!had) return;
  double iv = t_s - last;
  if (iv < e->mon_lo || (e->mon_abs_min_set && iv < e->mon_abs_min)) {
    e->mon_early++;
  } else if (iv > e->mon_hi || (e->mon_abs_max_set && iv > e->mon_abs_max)) {
    e->mon_late++;
    long long m = (long long)nearbyint(iv / e->mon_cycle) - 1;
    e->mon_no_new += m > 0 ? m : 0;
    if (iv > e->mon_timeout) e->mon_timeouts++;
  }
}

/* A command of this axis, as the Python engine takes it in its receive loop for tick k. */
static void take_command(Engine *e, double ts, const uint8_t *data, int n) {
  double v[MAX_SIGS];
  long long read_ns = mono_ns();
  e->rx_total++;
  e->heard_ns = read_ns;
  record_frame(e, ts, e->cmd.frame_id, data, n, 1, 0);
  int bad = msg_check(&e->cmd, data, n, v);
  if (bad) {
    if (bad - 1 == R_WRONG_CRC) e2e_check(&e->e2e, 0, 0);
    reject(e, bad - 1);
    return;
  }
  int st = e2e_check(&e->e2e, (int)v[e->ci_counter], 1);
  if (st == E2E_REPEATED || st == E2E_WRONGSEQUENCE) {
    reject(e, R_E2E_SEQUENCE);
    return;
  }
  long long rx_ns = (long long)nearbyint(ts * 1e9) + e->wall_to_clock;
  if (!(read_ns - 1000000000LL < rx_ns && rx_ns <= read_ns)) rx_ns = read_ns;
  monitor_frame(e, (double)rx_ns * 1e-9);
  e->heard_cmd = 1;
  long long k = e->k, mod = e->seq_modulo;
  long long d = seq_delta((long long)v[e->ci_answers], (k - 1) % mod, mod);
  if (d > 0) {
    reject(e, R_FUTURE);
    return;
  }
  long long answered = k - 1 + d;
  if (answered < 0) {
    reject(e, R_STALE);
    return;
  }
  long long sent_ns = e->sent[answered % mod];
  int fresh = answered > e->newest || !e->have_newest;
  /* the latency of the first answer to a published sample only: a repeated answer, or one
   * to a sample the rig never published, has no send time to count from */
  if (sent_ns > 0 && fresh) {
    dur_add(&e->latency, rx_ns - sent_ns > 0 ? rx_ns - sent_ns : 0);
    long long published_late = sent_ns - (e->t0 + answered * e->period_ns);
    long long due_ns = e->t0 + (answered + 1) * e->period_ns +
                       (published_late > e->late_publication_ns ? published_late : 0);
    if (rx_ns > due_ns) e->late++;
  }
  if (fresh && e->lost_mark[answered % mod]) { /* late, not lost: counted late above */
    e->lost_mark[answered % mod] = 0;
    e->commands_lost--;
  }
  if (fresh) {
    e->newest = answered;
    memcpy(e->newest_cmd, v, sizeof v);
    e->have_newest = 1;
  } else {
    reject(e, answered == 0 ? R_STARTUP : R_STALE);
  }
}

/* Lockstep: a command, taken as drive_hil.emulator.node.EmulatorNode._receive_command does
 * for the sample of cycle k; 1 when it is the valid answer (its values in newest_cmd). */
static int take_answer(Engine *e, double ts, const uint8_t *data, int n) {
  double v[MAX_SIGS];
  e->rx_total++;
  e->heard_ns = mono_ns();
  record_frame(e, ts, e->cmd.frame_id, data, n, 1, 0);
  int bad = msg_check(&e->cmd, data, n, v);
  if (bad) {
    if (bad - 1 == R_WRONG_CRC) e2e_check(&e->e2e, 0, 0);
    reject(e, bad - 1);
    return 0;
  }
  int st = e2e_check(&e->e2e, (int)v[e->ci_counter], 1);
  if (st == E2E_REPEATED || st == E2E_WRONGSEQUENCE) {
    reject(e, R_E2E_SEQUENCE);
    return 0;
  }
  long long d = seq_delta((long long)v[e->ci_answers], e->k % e->seq_modulo, e->seq_modulo);
  if (d == 0) {
    memcpy(e->newest_cmd, v, sizeof v);
    return 1;
  }
  reject(e, d > 0 ? R_FUTURE : e->k + d == 0 ? R_STARTUP : R_STALE);
  return 0;
}

static int is_own_id(Engine *e, uint32_t id) {
  for (int i = 0; i < e->n_own; i++)
    if (e->own_ids[i] == id) return 1;
  return 0;
}

/* Receive until `until_ns`: commands are taken here; any other frame is handed to Python
 * (returns EV_FRAME or EV_RAW). -1: nothing for Python; -2: a signal; -3: an error. */
static int drain(Engine *e, long long until_ns) {
  uint8_t buf[4096];
  RxFrame f = {0};
  for (;;) {
    int r = wire_next(&e->w, buf, sizeof buf, until_ns, &f);
    if (r == 0) return -1;
    if (r == -2) return -2;
    if (r < 0) return -3;
    if (r == 2) { /* laid out otherwise: Python's msgpack decoder decides */
      memcpy(e->pending, buf, (size_t)f.len);
      e->n_pending = f.len;
      e->pending_ts = f.ts;
      return EV_RAW;
    }
    if (f.id == e->cmd.frame_id && !(f.flags & e->foreign_mask)) {
      if (!e->lockstep) {
        take_command(e, f.ts, f.data, f.len);
        continue;
      }
      if (take_answer(e, f.ts, f.data, f.len)) return EV_DONE; /* the answer came */
      continue;
    }
    if (is_own_id(e, f.id) && !(f.flags & e->foreign_mask)) {
      /* this emulator's IDs, not its own datagram: another emulator on the axis */
      reject(e, R_FOREIGN_SENDER);
      continue;
    }
    e->heard_ns = mono_ns(); /* as the node's classifier: any frame but its own */
    memcpy(e->pending, f.data, (size_t)f.len);
    e->n_pending = f.len;
    e->pending_id = f.id;
    e->pending_flags = f.flags;
    e->pending_ts = f.ts;
    return EV_FRAME;
  }
}

/* ------------------------------------------------------------------ the tick */
static void advance(Engine *e, long long period_index) {
  double u[3], full[4], row[ROW_MAX];
  double t = (double)period_index * e->plant.dt;
  if (e->safe) plant_outputs_off(&e->plant, u);
  else memcpy(u, e->u, sizeof u);
  double tl = load_at(&e->load, t);
  plant_row(&e->plant, t, e->x, u, tl, row);
  ring_put(e, &e->rows, row);
  int ni = plant_inputs(&e->plant);
  for (int i = 0; i < ni; i++) full[i] = u[i];
  full[ni] = tl;
  e->plant.peak_i = e->plant.peak_w = 0.0;
  if (e->plant.motor == MOTOR_SRM) srm_step(&e->plant, e->x, full);
  else if (isnan(full[0])) pmsm_open_step(&e->plant, e->x, tl);
  else pmsm_step(&e->plant, e->x, full);
}

static void apply_command(Engine *e, const double *cmd) {
  e->last_cmd_t = e->sim_time;
  e->used++;
  if (!cmd[e->ci_enable]) {
    e->disabled++;
    plant_outputs_off(&e->plant, e->u);
    return;
  }
  e->saturated += plant_command(&e->plant, cmd[e->ci_va], cmd[e->ci_vb], cmd[e->ci_vc], e->u);
}

static double clampd(double v, double lo, double hi) { return v < lo ? lo : v > hi ? hi : v; }

/* The sample of tick k: the encoder truncated to its count, the wire's ranges never clipped
 * silently (EncoderStatus SATURATED). Returns -1 with errno on a send error, 1 when the wire
 * clipped (bit 1: speed, bit 2: a current), else 0. */
static int send_sensors(Engine *e, long long seq, double t, int *clipped) {
  double v[MAX_SIGS], cur[3];
  uint8_t out[MAX_PAYLOAD];
  const Plant *p = &e->plant;
  double theta = plant_angle(p, e->x), omega = plant_speed(p, e->x);
  plant_currents(p, e->x, cur);
  double m = fmod(theta, 2.0 * M_PI);
  if (m) {
    if (m < 0) m += 2.0 * M_PI;
  } else {
    m = copysign(0.0, 2.0 * M_PI);
  }
  long long counts = ((long long)(m / e->angle_res)) % e->encoder_counts;
  double speed = clampd(omega, e->speed_lo, e->speed_hi);
  double ca = clampd(cur[0], e->cur_lo, e->cur_hi), cb = clampd(cur[1], e->cur_lo, e->cur_hi);
  double cc = clampd(cur[2], e->cur_lo, e->cur_hi);
  int status = 0;
  *clipped = 0;
  if (speed != omega) *clipped |= 1;
  if (ca != cur[0] || cb != cur[1] || cc != cur[2]) *clipped |= 2;
  if (*clipped) status = e->status_saturated;
  memset(v, 0, sizeof v);
  v[e->ei_seq] = (double)seq;
  v[e->ei_angle] = (double)counts * e->angle_res;
  v[e->ei_speed] = speed;
  v[e->ei_status] = (double)status;
  if (e->fd_frames) {
    v[e->ei_ia] = ca; v[e->ei_ib] = cb; v[e->ei_ic] = cc;
    v[e->ei_vdc] = e->v_dc_wire;
    v[e->ei_time] = t < e->sample_time_max ? t : e->sample_time_max;
    if (msg_pack(&e->enc, e->enc_counter, v, out) < 0) { errno = ERANGE; return -1; }
    e->enc_counter = (e->enc_counter + 1) % E2E_MODULO;
    return engine_emit(e, e->enc.frame_id, out, e->enc.length, 1);
  }
  if (msg_pack(&e->enc, e->enc_counter, v, out) < 0) { errno = ERANGE; return -1; }
  e->enc_counter = (e->enc_counter + 1) % E2E_MODULO;
  if (engine_emit(e, e->enc.frame_id, out, e->enc.length, 1) < 0) return -1;
  memset(v, 0, sizeof v);
  v[e->ui_seq] = (double)(seq & e->seq_low_mask);
  v[e->ui_ia] = ca; v[e->ui_ib] = cb; v[e->ui_ic] = cc;
  if (msg_pack(&e->cur, e->cur_counter, v, out) < 0) { errno = ERANGE; return -1; }
  e->cur_counter = (e->cur_counter + 1) % E2E_MODULO;
  return engine_emit(e, e->cur.frame_id, out, e->cur.length, 1);
}

/* EmulatorStatus and EmulatorTiming (drive_hil.emulator.node.EmulatorNode._send_status):
 * the DBC's counters saturate and never count down */
static int send_status(Engine *e, double t, int state) {
  double v[MAX_SIGS];
  uint8_t out[MAX_PAYLOAD];
  long long lost = e->lost_base + e->commands_lost;
  long long rejected = e->rejected_base + e->rx_extra + e->reasons[R_WRONG_LENGTH] +
                       e->reasons[R_WRONG_CRC] + e->reasons[R_OUT_OF_RANGE] +
                       e->reasons[R_E2E_SEQUENCE] + e->reasons[R_FUTURE];
  long long missed = lost < (long long)e->missed_max ? lost : (long long)e->missed_max;
  if (missed > e->missed_on_wire) e->missed_on_wire = missed;
  memset(v, 0, sizeof v);
  v[e->si_state] = (double)state;
  v[e->si_fault] = (double)e->fault;
  v[e->si_time] = t < e->sim_time_max ? t : e->sim_time_max;
  v[e->si_missed] = (double)e->missed_on_wire;
  v[e->si_rx] = (double)rejected < e->rx_errors_max ? (double)rejected : e->rx_errors_max;
  if (msg_pack(&e->status, e->status_counter, v, out) < 0) { errno = ERANGE; return -1; }
  e->status_counter = (e->status_counter + 1) % E2E_MODULO;
  if (engine_emit(e, e->status.frame_id, out, e->status.length, 1) < 0) return -1;
  if (msg_pack(&e->timing, e->timing_counter, e->timing_values, out) < 0) {
    errno = ERANGE;
    return -1;
  }
  e->timing_counter = (e->timing_counter + 1) % E2E_MODULO;
  return engine_emit(e, e->timing.frame_id, out, e->timing.length, 1);
}

static PyObject *event(int code, PyObject *payload) {
  if (!payload) return NULL;
  return Py_BuildValue("(iN)", code, payload);
}

/* Lockstep (drive_hil.emulator.engine.PythonEngine.lockstep, step for step): for each cycle
 * k publish sample k, wait for its answer (offered again after command_timeout; PEER_LOST
 * after peer_timeout of silence; COMMAND_INVALID after watchdog offers answered by nothing
 * valid), then integrate one period with the command held. */
static PyObject *run_lockstep(Engine *e) {
  for (;;) {
    switch (e->phase) {
    case LS_START: {
      long long k = e->k;
      if (k >= e->n) {
        e->n_done = e->n;
        e->phase = LS_DONE;
        continue;
      }
      if (PyErr_CheckSignals() < 0) return NULL;
      if (__atomic_load_n(&e->write_errno, __ATOMIC_ACQUIRE)) {
        int err = e->write_errno;
        return event(EV_WRITE_ERROR, Py_BuildValue("(iis)", err, e->write_which,
                                                    strerror(err)));
      }
      double t = (double)k * e->plant.dt;
      e->sim_time = t;
      if (!k) {
        e->phase = LS_TRIP;
        continue;
      }
      if (k % e->status_every == 0 && send_status(e, t, e->state_running) < 0)
        return event(EV_SEND_ERROR, Py_BuildValue("(is)", errno, strerror(errno)));
      int clipped;
      if (send_sensors(e, k % e->seq_modulo, t, &clipped) < 0)
        return event(EV_SEND_ERROR, Py_BuildValue("(is)", errno, strerror(errno)));
      e->first_ns = mono_ns();
      e->invalid_offers = 0;
      e->phase = LS_OFFER;
      if (clipped) return event(EV_CLIPPED, Py_BuildValue("(id)", clipped, t));
    }
      /* fall through */
    case LS_OFFER:
      e->offer_ns = mono_ns();
      e->phase = LS_WAIT;
      /* fall through */
    case LS_WAIT: {
      int r = drain(e, e->offer_ns + e->command_timeout_ns);
      if (r == EV_FRAME)
        return event(EV_FRAME, Py_BuildValue("(dIy#id)", e->pending_ts, e->pending_id,
                                             (const char *)e->pending, (Py_ssize_t)e->n_pending,
                                             e->pending_flags, e->sim_time));
      if (r == EV_RAW)
        return event(EV_RAW, Py_BuildValue("(dy#d)", e->pending_ts, (const char *)e->pending,
                                           (Py_ssize_t)e->n_pending, e->sim_time));
      if (r == -2) {
        if (PyErr_CheckSignals() < 0) return NULL;
        continue;
      }
      if (r == -3) return PyErr_SetFromErrno(PyExc_OSError);
      long long now = mono_ns();
      if (r == EV_DONE) { /* the answer */
        long long lat = now - e->first_ns;
        dur_add(&e->latency, lat);
        if (lat > e->period_ns) e->would_miss++; /* what a real-time run would miss */
        apply_command(e, e->newest_cmd);
        e->phase = LS_TRIP;
        continue;
      }
      if (now - e->heard_ns >= e->peer_timeout_ns) {
        e->commands_lost++;
        e->safe = 1;
        e->phase = LS_TRIP;
        return event(EV_SAFE, Py_BuildValue("(id)", SAFE_PEER_LOST, 0.0));
      }
      if (e->heard_ns > e->offer_ns) { /* it answered, but nothing valid for this sample */
        e->invalid_offers++;
        if (e->invalid_offers >= e->watchdog) {
          e->commands_lost++;
          e->safe = 1;
          e->phase = LS_TRIP;
          return event(EV_SAFE, Py_BuildValue("(id)", SAFE_INVALID, (double)e->invalid_offers));
        }
      }
      e->reoffers++;
      int clipped;
      if (send_sensors(e, e->k % e->seq_modulo, e->sim_time, &clipped) < 0)
        return event(EV_SEND_ERROR, Py_BuildValue("(is)", errno, strerror(errno)));
      e->phase = LS_OFFER;
      if (clipped) return event(EV_CLIPPED, Py_BuildValue("(id)", clipped, e->sim_time));
      continue;
    }
    case LS_TRIP:
      e->phase = LS_AFTER_TRIP;
      if (!e->safe) {
        double cur[3];
        plant_currents(&e->plant, e->x, cur);
        double ip = fabs(cur[0]);
        if (fabs(cur[1]) > ip) ip = fabs(cur[1]);
        if (fabs(cur[2]) > ip) ip = fabs(cur[2]);
        double sp = fabs(plant_speed(&e->plant, e->x));
        /* and inside the period before the sample (its substeps' ends) */
        if (e->plant.peak_i > ip) ip = e->plant.peak_i;
        if (e->plant.peak_w > sp) sp = e->plant.peak_w;
        if (ip > e->i_max || sp > e->w_max) {
          e->safe = 1;
          int why = ip > e->i_max ? SAFE_OVERCURRENT : SAFE_OVERSPEED;
          return event(EV_SAFE, Py_BuildValue("(id)", why, why == SAFE_OVERCURRENT ? ip : sp));
        }
      }
      /* fall through */
    case LS_AFTER_TRIP:
      if (e->safe) { /* lockstep: the run ends here */
        e->n_done = e->k;
        e->phase = LS_DONE;
        continue;
      }
      advance(e, e->k);
      e->k++;
      e->phase = LS_START;
      continue;
    case LS_DONE:
    default:
      return event(EV_DONE, Py_BuildValue("(L)", e->n_done));
    }
  }
}

/* run(): ticks until something needs Python. Returns (event, payload). */
static PyObject *Engine_run(Engine *e, PyObject *Py_UNUSED(ignored)) {
  if (e->lockstep) return run_lockstep(e);
  for (;;) {
    switch (e->phase) {
    case PH_START:
      if (e->k > e->n) { e->phase = PH_FINISHED; continue; }
      if (PyErr_CheckSignals() < 0) return NULL; /* a signal between two sleeps */
      if (__atomic_load_n(&e->write_errno, __ATOMIC_ACQUIRE)) {
        int err = e->write_errno;
        return event(EV_WRITE_ERROR, Py_BuildValue("(iis)", err, e->write_which,
                                                    strerror(err)));
      }
      e->due += e->period_ns;
      e->heard_cmd = 0;
      e->phase = PH_RECV;
      /* fall through */
    case PH_RECV: {
      /* until tick k take commands as they come, and drain the bus even when this tick is
       * late: a late emulator must not leave commands unread */
      int r = drain(e, e->due - e->spin_ns);
      if (r == EV_FRAME) {
        return event(EV_FRAME, Py_BuildValue("(dIy#id)", e->pending_ts, e->pending_id,
                                             (const char *)e->pending, (Py_ssize_t)e->n_pending,
                                             e->pending_flags, e->sim_time));
      }
      if (r == EV_RAW) {
        return event(EV_RAW, Py_BuildValue("(dy#d)", e->pending_ts, (const char *)e->pending,
                                           (Py_ssize_t)e->n_pending, e->sim_time));
      }
      if (r == -2) {
        if (PyErr_CheckSignals() < 0) return NULL;
        continue;
      }
      if (r == -3) return PyErr_SetFromErrno(PyExc_OSError);
      if (e->spin_ns)
        while (mono_ns() < e->due) {
        }
      long long late = mono_ns() - e->due;
      dur_add(&e->lateness, late > 0 ? late : 0);
      long long k = e->k, mod = e->seq_modulo;
      if (late > e->period_ns) {
        /* the rig's overrun: the ticks whose deadlines passed unserved are integrated with
         * the held command and recorded, so that simulated time stays on wall time; their
         * samples are never published, so nothing about them is the controller's */
        long long m = late / e->period_ns;
        if (k + m > e->n) m = e->n - k;
        e->tick_misses++;
        e->overrun_events++;
        e->overrun_periods += late / e->period_ns;
        if (late > e->worst_overrun_ns) e->worst_overrun_ns = late;
        for (long long j = 0; j < m; j++) {
          e->sim_time = (double)(k - 1 + j) * e->plant.dt;
          advance(e, k - 1 + j);
          e->sent[(k + j) % mod] = 0;
        }
        k += m;
        e->k = k;
        e->due += m * e->period_ns;
      }
      e->sim_time = (double)(k - 1) * e->plant.dt;
      advance(e, k - 1);
      double t = (double)k * e->plant.dt;
      e->sim_time = t;
      if (k == e->n) {
        e->k = k + 1;
        e->phase = PH_FINISHED;
        continue;
      }
      /* the command for k..k+1: the newest valid one (zero-order hold otherwise) */
      long long prev_sent = e->sent[(k - 1) % mod];
      int rig_late = prev_sent == 0 ||
                     prev_sent > e->t0 + (k - 1) * e->period_ns + e->late_publication_ns;
      if (e->newest != k - 1) {
        if (rig_late) e->emulator_misses++;
        else e->misses++;
      }
      if (e->have_newest && e->newest > e->applied) {
        apply_command(e, e->newest_cmd);
        e->applied = e->newest;
        e->no_new = 0;
      } else if (!rig_late || !e->heard_cmd) {
        /* only a sample the rig published on time can be the controller's miss; a period
         * the rig was late in that brought no command at all still counts for the watchdog
         * (a silent controller is silent however late the rig is) */
        e->no_new++;
        if (!rig_late) {
          e->commands_lost++;
          e->lost_mark[(k - 1) % mod] = 1;
        }
        if (e->no_new >= e->watchdog && !e->safe) {
          e->safe = 1;
          e->safe_why = SAFE_WATCHDOG;
          e->safe_value = (double)e->watchdog;
          e->phase = PH_TRIP; /* resumes at the trip check (a no-op in the safe state) */
          return event(EV_SAFE, Py_BuildValue("(id)", SAFE_WATCHDOG, t));
        }
      }
      e->phase = PH_TRIP;
      continue;
    }
    case PH_TRIP: { /* the trip, a reset, the status period */
      double t = e->sim_time, cur[3];
      long long k = e->k;
      if (!e->safe) {
        plant_currents(&e->plant, e->x, cur);
        double ip = fabs(cur[0]);
        if (fabs(cur[1]) > ip) ip = fabs(cur[1]);
        if (fabs(cur[2]) > ip) ip = fabs(cur[2]);
        double sp = fabs(plant_speed(&e->plant, e->x));
        /* and inside the period before the sample (its substeps' ends) */
        if (e->plant.peak_i > ip) ip = e->plant.peak_i;
        if (e->plant.peak_w > sp) sp = e->plant.peak_w;
        if (ip > e->i_max || sp > e->w_max) {
          e->safe = 1;
          int why = ip > e->i_max ? SAFE_OVERCURRENT : SAFE_OVERSPEED;
          e->phase = PH_RESET;
          return event(EV_SAFE, Py_BuildValue("(id)", why, why == SAFE_OVERCURRENT ? ip : sp));
        }
      }
      e->phase = PH_RESET;
      (void)t; (void)k;
    }
      /* fall through */
    case PH_RESET:
      if (e->reset_pending) {
        e->reset_pending = 0;
        if (e->safe) {
          e->safe = 0;
          e->no_new = -e->reset_after; /* the controller needs a moment to answer again */
          /* never resurrect the command held when the fault came: zero voltage, and only
           * commands newer than now */
          plant_outputs_off(&e->plant, e->u);
          e->applied = e->newest;
          e->fault = e->fault_none;
          e->phase = PH_STATUS;
          return event(EV_RESET, Py_BuildValue("(d)", e->sim_time));
        }
      }
      e->phase = PH_STATUS;
      /* fall through */
    case PH_STATUS:
      e->phase = PH_SENSORS;
      if (e->k % e->status_every == 0 &&
          send_status(e, e->sim_time, e->safe ? e->state_safe : e->state_running) < 0)
        return event(EV_SEND_ERROR, Py_BuildValue("(is)", errno, strerror(errno)));
      /* fall through */
    case PH_SENSORS: {
      int clipped;
      long long k = e->k;
      if (send_sensors(e, k % e->seq_modulo, e->sim_time, &clipped) < 0) {
        e->phase = PH_END_OF_TICK;
        return event(EV_SEND_ERROR, Py_BuildValue("(is)", errno, strerror(errno)));
      }
      e->sent[k % e->seq_modulo] = mono_ns();
      e->lost_mark[k % e->seq_modulo] = 0;
      e->phase = PH_END_OF_TICK;
      if (clipped) return event(EV_CLIPPED, Py_BuildValue("(id)", clipped, e->sim_time));
    }
      /* fall through */
    case PH_END_OF_TICK:
      e->k++;
      e->phase = PH_START;
      continue;
    case PH_FINISHED:
    default:
      return event(EV_DONE, Py_BuildValue("(L)", e->k - 1));
    }
  }
}

/* ------------------------------------------------------------------ Python glue */
static void Engine_dealloc(Engine *e) {
  if (e->writer_running) {
    __atomic_store_n(&e->writer_stop, 1, __ATOMIC_RELEASE);
    pthread_join(e->writer, NULL);
  }
  PyMem_Free(e->frames.buf);
  PyMem_Free(e->rows.buf);
  PyMem_Free(e->sent);
  PyMem_Free(e->lost_mark);
  wire_free(&e->w);
  PyMem_Free(e->load.table);
  PyMem_Free(e->latency.counts);
  PyMem_Free(e->lateness.counts);
  Py_TYPE(e)->tp_free((PyObject *)e);
}

static int Engine_init(Engine *e, PyObject *args, PyObject *kw) {
  PyObject *c;
  if (!PyArg_ParseTuple(args, "O!", &PyDict_Type, &c)) return -1;
  long long frames_cap, rows_cap;
  int bins;
  const char *motor = NULL;
  PyObject *o;
  if (wire_config(&e->w, c) < 0) return -1;
  o = PyDict_GetItemString(c, "own_ids");
  if (!o || !PyTuple_Check(o) || PyTuple_GET_SIZE(o) > 8) {
    PyErr_SetString(PyExc_ValueError, "engine config: own_ids must be a tuple of at most 8");
    return -1;
  }
  e->n_own = (int)PyTuple_GET_SIZE(o);
  for (int i = 0; i < e->n_own; i++)
    e->own_ids[i] = (uint32_t)PyLong_AsUnsignedLong(PyTuple_GET_ITEM(o, i));
  e->fd_frames = e->w.fd_frames;
  if (get_int(c, "foreign_mask", &e->foreign_mask) < 0 ||
      get_msg_key(c, "command", &e->cmd) < 0 || get_msg_key(c, "encoder", &e->enc) < 0 ||
      get_int(c, "ci_answers", &e->ci_answers) < 0 || get_int(c, "ci_va", &e->ci_va) < 0 ||
      get_int(c, "ci_vb", &e->ci_vb) < 0 || get_int(c, "ci_vc", &e->ci_vc) < 0 ||
      get_int(c, "ci_enable", &e->ci_enable) < 0 || get_int(c, "ei_seq", &e->ei_seq) < 0 ||
      get_int(c, "ei_angle", &e->ei_angle) < 0 || get_int(c, "ei_speed", &e->ei_speed) < 0 ||
      get_int(c, "ei_status", &e->ei_status) < 0)
    return -1;
  e->ci_counter = e->cmd.counter_idx;
  if (e->fd_frames) {
    if (get_int(c, "ei_ia", &e->ei_ia) < 0 || get_int(c, "ei_ib", &e->ei_ib) < 0 ||
        get_int(c, "ei_ic", &e->ei_ic) < 0 || get_int(c, "ei_vdc", &e->ei_vdc) < 0 ||
        get_int(c, "ei_time", &e->ei_time) < 0 || get_double(c, "v_dc_wire", &e->v_dc_wire) < 0 ||
        get_double(c, "sample_time_max", &e->sample_time_max) < 0)
      return -1;
  } else {
    if (get_msg_key(c, "currents", &e->cur) < 0 || get_int(c, "ui_seq", &e->ui_seq) < 0 ||
        get_int(c, "ui_ia", &e->ui_ia) < 0 || get_int(c, "ui_ib", &e->ui_ib) < 0 ||
        get_int(c, "ui_ic", &e->ui_ic) < 0)
      return -1;
  }
  if (get_double(c, "angle_res", &e->angle_res) < 0 ||
      get_int(c, "encoder_counts", &e->encoder_counts) < 0 ||
      get_int(c, "seq_modulo", &e->seq_modulo) < 0 ||
      get_int(c, "seq_low_mask", &e->seq_low_mask) < 0 ||
      get_int(c, "status_saturated", &e->status_saturated) < 0 ||
      get_double(c, "speed_lo", &e->speed_lo) < 0 || get_double(c, "speed_hi", &e->speed_hi) < 0 ||
      get_double(c, "cur_lo", &e->cur_lo) < 0 || get_double(c, "cur_hi", &e->cur_hi) < 0 ||
      get_int(c, "enc_counter", &e->enc_counter) < 0 ||
      get_int(c, "cur_counter", &e->cur_counter) < 0)
    return -1;
  /* plant */
  Plant *p = &e->plant;
  o = PyDict_GetItemString(c, "motor");
  if (!o || !(motor = PyUnicode_AsUTF8(o))) {
    if (!PyErr_Occurred()) PyErr_SetString(PyExc_KeyError, "engine config lacks motor");
    return -1;
  }
  if (get_double(c, "dt", &p->dt) < 0 || get_int(c, "substeps", &p->substeps) < 0 ||
      get_double(c, "v_dc", &p->v_dc) < 0 || get_int(c, "safe_open", &p->safe_open) < 0)
    return -1;
  if (p->substeps < 1) {
    PyErr_SetString(PyExc_ValueError, "engine config: substeps must be >= 1");
    return -1;
  }
  p->h = p->dt / p->substeps;
  p->h2 = 0.5 * p->h;
  p->h6 = p->h / 6.0;
  o = PyDict_GetItemString(c, "params");
  if (!o) {
    PyErr_SetString(PyExc_KeyError, "engine config lacks params");
    return -1;
  }
  if (strcmp(motor, "pmsm") == 0) {
    double j;
    p->motor = MOTOR_PMSM;
    if (!PyArg_ParseTuple(o, "ddddddd", &p->n_p, &p->r_s, &p->l_d, &p->l_q, &p->psi, &p->b, &j))
      return -1;
    p->ild = 1.0 / p->l_d; p->ilq = 1.0 / p->l_q; p->ij = 1.0 / j;
    p->kt = 1.5 * p->n_p; p->dl = p->l_d - p->l_q;
    e->row_width = 9;
  } else if (strcmp(motor, "srm") == 0) {
    double j, shift;
    p->motor = MOTOR_SRM;
    if (!PyArg_ParseTuple(o, "dddddddddd", &p->n_r, &p->r, &p->psi_s, &p->a0, &p->a1, &p->a2,
                          &p->a3, &p->b, &j, &shift))
      return -1;
    p->pa0 = p->a0 * p->psi_s; p->pa1 = p->a1 * p->psi_s;
    p->pa2 = p->a2 * p->psi_s; p->pa3 = p->a3 * p->psi_s;
    p->d1 = p->n_r * p->pa1; p->d2 = 2.0 * p->n_r * p->pa2; p->d3 = 3.0 * p->n_r * p->pa3;
    p->ij = 1.0 / j; p->sh1 = shift; p->sh2 = 2.0 * shift;
    e->row_width = 11;
  } else {
    PyErr_Format(PyExc_ValueError, "the compiled engine has no plant %s", motor);
    return -1;
  }
  /* load */
  o = PyDict_GetItemString(c, "load");
  PyObject *table;
  if (!o || !PyArg_ParseTuple(o, "iddddO", &e->load.kind, &e->load.torque, &e->load.start,
                              &e->load.end, &e->load.hold, &table)) {
    if (!PyErr_Occurred()) PyErr_SetString(PyExc_KeyError, "engine config lacks load");
    return -1;
  }
  if (!PyBytes_Check(table)) {
    PyErr_SetString(PyExc_TypeError, "engine config: the load table must be float64 bytes");
    return -1;
  }
  e->load.n_table = PyBytes_GET_SIZE(table) / 8;
  e->load.table = PyMem_Malloc((size_t)(e->load.n_table + 1) * sizeof(double));
  memcpy(e->load.table, PyBytes_AS_STRING(table), (size_t)e->load.n_table * 8);
  if (e->load.kind == LOAD_RANDOM && e->load.n_table < 1) {
    PyErr_SetString(PyExc_ValueError, "engine config: a random load needs its table");
    return -1;
  }
  /* run */
  double mon_abs_min, mon_abs_max, rel_tol, timeout_cycles;
  if (get_ll(c, "n", &e->n) < 0 || get_ll(c, "period_ns", &e->period_ns) < 0 ||
      get_ll(c, "spin_ns", &e->spin_ns) < 0 || get_int(c, "status_every", &e->status_every) < 0 ||
      get_int(c, "watchdog", &e->watchdog) < 0 || get_int(c, "reset_after", &e->reset_after) < 0 ||
      get_double(c, "i_max", &e->i_max) < 0 || get_double(c, "w_max", &e->w_max) < 0 ||
      get_ll(c, "frames_cap", &frames_cap) < 0 || get_ll(c, "rows_cap", &rows_cap) < 0 ||
      get_int(c, "frames_fd", &e->frames.fd) < 0 || get_int(c, "rows_fd", &e->rows.fd) < 0 ||
      get_int(c, "dur_bins", &bins) < 0 || get_double(c, "dur_inv_log_ratio",
                                                      &e->latency.inv_log_ratio) < 0 ||
      get_double(c, "mon_rel_tolerance", &rel_tol) < 0 ||
      get_double(c, "mon_abs_min", &mon_abs_min) < 0 ||
      get_double(c, "mon_abs_max", &mon_abs_max) < 0 ||
      get_double(c, "mon_timeout_cycles", &timeout_cycles) < 0 ||
      get_int(c, "e2e_max_delta", &e->e2e.max_delta) < 0 ||
      get_int(c, "e2e_last", &e->e2e.last) < 0 ||
      get_int(c, "e2e_candidate", &e->e2e.candidate) < 0)
    return -1;
  if (e->period_ns <= 0 || e->status_every < 1 || frames_cap < 64 || rows_cap < 16) {
    PyErr_SetString(PyExc_ValueError, "engine config: bad period, status or buffer sizes");
    return -1;
  }
  e->mon_cycle = p->dt;
  e->mon_lo = (1.0 - rel_tol) * p->dt;
  e->mon_hi = (1.0 + rel_tol) * p->dt;
  e->mon_timeout = timeout_cycles * p->dt;
  e->mon_abs_min_set = mon_abs_min >= 0;
  e->mon_abs_min = mon_abs_min;
  e->mon_abs_max_set = mon_abs_max >= 0;
  e->mon_abs_max = mon_abs_max;
  e->lateness.inv_log_ratio = e->latency.inv_log_ratio;
  e->latency.bins = e->lateness.bins = bins;
  e->latency.counts = PyMem_Calloc((size_t)bins, sizeof(long long));
  e->lateness.counts = PyMem_Calloc((size_t)bins, sizeof(long long));
  e->frames.cap = frames_cap;
  e->frames.rec = SPOOL_FRAME;
  e->rows.cap = rows_cap;
  e->rows.rec = (size_t)e->row_width * sizeof(double);
  e->frames.buf = PyMem_Malloc((size_t)frames_cap * e->frames.rec);
  e->rows.buf = PyMem_Malloc((size_t)rows_cap * e->rows.rec);
  e->sent = PyMem_Calloc((size_t)e->seq_modulo, sizeof(long long));
  e->lost_mark = PyMem_Calloc((size_t)e->seq_modulo, 1);
  if (!e->frames.buf || !e->rows.buf || !e->sent || !e->lost_mark || !e->latency.counts ||
      !e->lateness.counts) {
    PyErr_NoMemory();
    return -1;
  }
  for (int i = 0; i < R_COUNT; i++) e->first_reject_ns[i] = -1;
  e->late_publication_ns = e->period_ns / 2;
  PyObject *tv;
  if (get_msg_key(c, "status", &e->status) < 0 || get_msg_key(c, "timing", &e->timing) < 0 ||
      get_int(c, "si_state", &e->si_state) < 0 || get_int(c, "si_fault", &e->si_fault) < 0 ||
      get_int(c, "si_time", &e->si_time) < 0 || get_int(c, "si_missed", &e->si_missed) < 0 ||
      get_int(c, "si_rx", &e->si_rx) < 0 || get_int(c, "state_running", &e->state_running) < 0 ||
      get_int(c, "state_safe", &e->state_safe) < 0 || get_int(c, "fault_none", &e->fault_none) < 0 ||
      get_int(c, "fault", &e->fault) < 0 || get_int(c, "status_counter", &e->status_counter) < 0 ||
      get_int(c, "timing_counter", &e->timing_counter) < 0 ||
      get_double(c, "sim_time_max", &e->sim_time_max) < 0 ||
      get_double(c, "missed_max", &e->missed_max) < 0 ||
      get_double(c, "rx_errors_max", &e->rx_errors_max) < 0 ||
      get_ll(c, "lost_base", &e->lost_base) < 0 || get_ll(c, "rejected_base", &e->rejected_base) < 0 ||
      get_ll(c, "missed_on_wire", &e->missed_on_wire) < 0)
    return -1;
  double cmd_timeout, peer_timeout;
  if (get_int(c, "lockstep", &e->lockstep) < 0 ||
      get_double(c, "command_timeout_s", &cmd_timeout) < 0 ||
      get_double(c, "peer_timeout_s", &peer_timeout) < 0)
    return -1;
  e->command_timeout_ns = (long long)nearbyint(cmd_timeout * 1e9);
  e->peer_timeout_ns = (long long)(peer_timeout * 1e9);
  tv = PyDict_GetItemString(c, "timing_values");
  if (!tv || !PyTuple_Check(tv) || PyTuple_GET_SIZE(tv) != e->timing.nsig) {
    PyErr_SetString(PyExc_ValueError, "engine config: timing_values, one per signal");
    return -1;
  }
  for (int i = 0; i < e->timing.nsig; i++)
    e->timing_values[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(tv, i));
  if (PyErr_Occurred()) return -1;
  e->phase = PH_FINISHED; /* start() arms it */
  (void)kw;
  return 0;
}

/* start(x, u, first_command_values, t0_ns, sample0_sent_ns): arm the loop at tick 1 */
static PyObject *Engine_start(Engine *e, PyObject *args) {
  PyObject *x, *u, *cmd;
  long long t0, sent0;
  if (!PyArg_ParseTuple(args, "OOOLL", &x, &u, &cmd, &t0, &sent0)) return NULL;
  int ns = plant_states(&e->plant), ni = plant_inputs(&e->plant);
  if (!PyTuple_Check(x) || PyTuple_GET_SIZE(x) != ns || !PyTuple_Check(u) ||
      PyTuple_GET_SIZE(u) != ni || !PyTuple_Check(cmd) || PyTuple_GET_SIZE(cmd) != e->cmd.nsig) {
    PyErr_SetString(PyExc_ValueError, "start: state, input or command of the wrong size");
    return NULL;
  }
  for (int i = 0; i < ns; i++) e->x[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(x, i));
  for (int i = 0; i < ni; i++) e->u[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(u, i));
  for (int i = 0; i < e->cmd.nsig; i++) e->newest_cmd[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(cmd, i));
  if (PyErr_Occurred()) return NULL;
  e->have_newest = 1;
  e->newest = 0; /* the handshake answered sample 0 */
  e->applied = -1; /* so that tick 1 applies it as the answer to sample 0 */
  e->no_new = 0;
  e->t0 = t0;
  e->due = t0;
  e->k = e->lockstep ? 0 : 1;
  e->sent[0] = sent0;
  e->wall_to_clock = mono_ns() - (long long)nearbyint(wall_s() * 1e9);
  e->heard_ns = mono_ns();
  e->phase = e->lockstep ? LS_START : PH_START;
  if (!e->writer_running) {
    int r = pthread_create(&e->writer, NULL, writer_main, e);
    if (r) {
      errno = r;
      return PyErr_SetFromErrno(PyExc_OSError);
    }
    e->writer_running = 1;
  }
  Py_RETURN_NONE;
}

static PyObject *Engine_send(Engine *e, PyObject *args) {
  unsigned int id;
  const char *data;
  Py_ssize_t n;
  if (!PyArg_ParseTuple(args, "Iy#", &id, &data, &n)) return NULL;
  if (n > MAX_PAYLOAD) {
    PyErr_SetString(PyExc_ValueError, "send: payload longer than 64 bytes");
    return NULL;
  }
  if (engine_emit(e, id, (const uint8_t *)data, (int)n, 0) < 0)
    return PyErr_SetFromErrno(PyExc_OSError);
  Py_RETURN_NONE;
}

/* close_records(): the writer thread writes what is left and ends; returns (frames written,
 * rows written, errno or 0, 0 frames / 1 rows for the file that failed) */
static PyObject *Engine_close_records(Engine *e, PyObject *Py_UNUSED(ignored)) {
  if (e->writer_running) {
    __atomic_store_n(&e->writer_stop, 1, __ATOMIC_RELEASE);
    Py_BEGIN_ALLOW_THREADS
    pthread_join(e->writer, NULL);
    Py_END_ALLOW_THREADS
    e->writer_running = 0;
  }
  return Py_BuildValue("(LLii)", e->frames.written, e->rows.written, e->write_errno,
                       e->write_which);
}

/* send_status(t, state, fault): EmulatorStatus and EmulatorTiming now (the node entered or
 * left its safe state); the fault code stays for the periodic ones */
static PyObject *Engine_send_status(Engine *e, PyObject *args) {
  double t;
  int state, fault;
  if (!PyArg_ParseTuple(args, "dii", &t, &state, &fault)) return NULL;
  e->fault = fault;
  if (send_status(e, t, state) < 0) return PyErr_SetFromErrno(PyExc_OSError);
  Py_RETURN_NONE;
}

/* set_rx_extra(n): what the node rejected itself (frames it classified in Python), for
 * EmulatorStatus.RxErrors */
static PyObject *Engine_set_rx_extra(Engine *e, PyObject *args) {
  long long n;
  if (!PyArg_ParseTuple(args, "L", &n)) return NULL;
  e->rx_extra = n;
  Py_RETURN_NONE;
}

static PyObject *dur_tuple(Dur *d) {
  PyObject *counts = PyList_New(d->bins);
  if (!counts) return NULL;
  for (int i = 0; i < d->bins; i++) PyList_SET_ITEM(counts, i, PyLong_FromLongLong(d->counts[i]));
  return Py_BuildValue("(LLN)", d->count, d->max, counts);
}

static PyObject *Engine_stats(Engine *e, PyObject *Py_UNUSED(ignored)) {
  PyObject *reasons = PyDict_New(), *first = PyDict_New();
  if (!reasons || !first) return NULL;
  for (int i = 0; i < R_COUNT; i++) {
    PyObject *v = PyLong_FromLongLong(e->reasons[i]);
    PyDict_SetItemString(reasons, REASON_NAMES[i], v);
    Py_DECREF(v);
    if (e->first_reject_ns[i] >= 0) {
      v = PyLong_FromLongLong(e->first_reject_ns[i]);
      PyDict_SetItemString(first, REASON_NAMES[i], v);
      Py_DECREF(v);
    }
  }
  PyObject *e2e = Py_BuildValue("(LLLLLLLii)", e->e2e.counts[0], e->e2e.counts[1],
                                e->e2e.counts[2], e->e2e.counts[3], e->e2e.counts[4],
                                e->e2e.counts[5], e->e2e.lost, e->e2e.last, e->e2e.candidate);
  PyObject *mon = Py_BuildValue("{s:L,s:L,s:L,s:L,s:L}", "frames", e->mon_count, "early",
                                e->mon_early, "late", e->mon_late, "timeouts", e->mon_timeouts,
                                "no_new_data", e->mon_no_new);
  return Py_BuildValue(
      "{s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:L,s:N,s:N,s:N,s:N,"
      "s:d,s:L,s:i,s:L,s:L,s:L,s:L,s:i}",
      "used", e->used, "late", e->late, "disabled", e->disabled, "saturated", e->saturated,
      "misses", e->misses, "emulator_misses", e->emulator_misses, "commands_lost",
      e->commands_lost, "tick_misses", e->tick_misses, "overrun_periods", e->overrun_periods,
      "overrun_events", e->overrun_events, "worst_overrun_ns", e->worst_overrun_ns, "rx_total",
      e->rx_total, "tx", e->tx, "own_echoes", e->w.own_echoes, "bad_frames", e->w.bad_frames,
      "heard_ns", e->heard_ns, "reasons", reasons, "first_reject_ns", first, "e2e", e2e,
      "monitor", mon, "last_cmd_t", e->last_cmd_t, "k", e->k, "safe", e->safe, "no_new",
      e->no_new, "record_waits", e->record_waits, "reoffers", e->reoffers, "would_miss",
      e->would_miss, "invalid_offers", e->invalid_offers);
}

/* durations(): (latency, tick lateness), each (count, max, bin counts): at the end only */
static PyObject *Engine_durations(Engine *e, PyObject *Py_UNUSED(ignored)) {
  return Py_BuildValue("(NN)", dur_tuple(&e->latency), dur_tuple(&e->lateness));
}

static PyObject *Engine_state(Engine *e, PyObject *Py_UNUSED(ignored)) {
  int ns = plant_states(&e->plant), ni = plant_inputs(&e->plant);
  PyObject *x = PyTuple_New(ns), *u = PyTuple_New(ni);
  for (int i = 0; i < ns; i++) PyTuple_SET_ITEM(x, i, PyFloat_FromDouble(e->x[i]));
  for (int i = 0; i < ni; i++) PyTuple_SET_ITEM(u, i, PyFloat_FromDouble(e->u[i]));
  return Py_BuildValue("(NNd)", x, u, e->sim_time);
}

/* feed(ts, data): a command that Python's decoder took from a datagram laid out otherwise */
static PyObject *Engine_feed(Engine *e, PyObject *args) {
  double ts;
  const char *data;
  Py_ssize_t n;
  if (!PyArg_ParseTuple(args, "dy#", &ts, &data, &n)) return NULL;
  take_command(e, ts, (const uint8_t *)data, (int)(n > MAX_PAYLOAD ? MAX_PAYLOAD : n));
  Py_RETURN_NONE;
}

/* remember(datagram): one this node sent before the loop started, for the echo */
static PyObject *Engine_remember(Engine *e, PyObject *args) {
  const char *data;
  Py_ssize_t n;
  if (!PyArg_ParseTuple(args, "y#", &data, &n)) return NULL;
  echo_remember(&e->w, (const uint8_t *)data, (size_t)n);
  Py_RETURN_NONE;
}

static PyObject *Engine_request_reset(Engine *e, PyObject *Py_UNUSED(ignored)) {
  e->reset_pending = 1;
  Py_RETURN_NONE;
}

static PyObject *Engine_counters(Engine *e, PyObject *Py_UNUSED(ignored)) {
  return Py_BuildValue("(iiiiL)", e->enc_counter, e->cur_counter, e->status_counter,
                       e->timing_counter, e->missed_on_wire);
}

static PyMethodDef Engine_methods[] = {
    {"run", (PyCFunction)Engine_run, METH_NOARGS, "Tick until an event needs Python."},
    {"start", (PyCFunction)Engine_start, METH_VARARGS, "Arm the loop at tick 1."},
    {"send", (PyCFunction)Engine_send, METH_VARARGS, "Send a frame (not recorded here)."},
    {"close_records", (PyCFunction)Engine_close_records, METH_NOARGS, "Flush and stop."},
    {"send_status", (PyCFunction)Engine_send_status, METH_VARARGS, "Status frames now."},
    {"set_rx_extra", (PyCFunction)Engine_set_rx_extra, METH_VARARGS, "Python's rejects."},
    {"stats", (PyCFunction)Engine_stats, METH_NOARGS, "The counters."},
    {"state", (PyCFunction)Engine_state, METH_NOARGS, "(x, u, sim_time)."},
    {"durations", (PyCFunction)Engine_durations, METH_NOARGS, "Latency and lateness."},
    {"feed", (PyCFunction)Engine_feed, METH_VARARGS, "A command decoded in Python."},
    {"remember", (PyCFunction)Engine_remember, METH_VARARGS, "A datagram sent before."},
    {"request_reset", (PyCFunction)Engine_request_reset, METH_NOARGS, "A RESET_FAULT came."},
    {"counters", (PyCFunction)Engine_counters, METH_NOARGS, "The sensor frames' E2E counters."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject EngineType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "drive_hil.emulator._rtengine.Engine",
    .tp_basicsize = sizeof(Engine),
    .tp_dealloc = (destructor)Engine_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The compiled real-time tick engine of one emulator run.",
    .tp_methods = Engine_methods,
    .tp_init = (initproc)Engine_init,
    .tp_new = PyType_GenericNew,
};

/* ------------------------------------------------------------------ floors */
static int floor_sched(int fifo) {
  prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
  if (!fifo) return 0;
  struct sched_param sp = {.sched_priority = 50};
  return sched_setscheduler(0, SCHED_FIFO, &sp) == 0 ? 1 : 0;
}

static void floor_unsched(int was) {
  if (was) {
    struct sched_param sp = {.sched_priority = 0};
    sched_setscheduler(0, SCHED_OTHER, &sp);
  }
}

/* timer_floor(rate_hz, n, fifo): a bare absolute-deadline clock_nanosleep loop (cyclictest's
 * measurement). Returns (late ticks, worst lateness ns, fifo in effect). */
static PyObject *timer_floor(PyObject *self, PyObject *args) {
  double rate;
  long long n;
  int fifo;
  if (!PyArg_ParseTuple(args, "dLp", &rate, &n, &fifo)) return NULL;
  if (!(rate > 0) || n < 1) {
    PyErr_SetString(PyExc_ValueError, "timer_floor: rate and n must be positive");
    return NULL;
  }
  long long period = (long long)(1e9 / rate), late_n = 0, worst = 0;
  int on = floor_sched(fifo);
  long long due = mono_ns();
  for (long long i = 0; i < n; i++) {
    struct timespec ts;
    due += period;
    ns_to_ts(due, &ts);
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
      if (PyErr_CheckSignals() < 0) { floor_unsched(on); return NULL; }
    }
    long long late = mono_ns() - due;
    if (late > worst) worst = late;
    if (late > period) late_n++;
  }
  floor_unsched(on);
  return Py_BuildValue("(LLi)", late_n, worst, on);
}

static int mcast_socket(const char *group, int port) {
  int s = socket(AF_INET, SOCK_DGRAM, 0), one = 1;
  if (s < 0) return -1;
  setsockopt(s, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
  struct sockaddr_in a = {.sin_family = AF_INET, .sin_port = htons((uint16_t)port),
                          .sin_addr.s_addr = htonl(INADDR_ANY)};
  if (bind(s, (void *)&a, sizeof a) < 0) { close(s); return -1; }
  struct ip_mreq m;
  m.imr_multiaddr.s_addr = inet_addr(group);
  m.imr_interface.s_addr = htonl(INADDR_ANY);
  if (setsockopt(s, IPPROTO_IP, IP_ADD_MEMBERSHIP, &m, sizeof m) < 0) { close(s); return -1; }
  unsigned char ttl = 0;
  setsockopt(s, IPPROTO_IP, IP_MULTICAST_TTL, &ttl, sizeof ttl);
  return s;
}

/* io_floor(group, port, rate_hz, n, fifo): the emulator's I/O each tick in C (drain the
 * answers without blocking, send two 100-byte sensor datagrams) against a forked partner
 * that answers every second datagram (../shared/tools/rtio.c's measurement). Returns (late
 * ticks, worst lateness ns, answers, fifo in effect). */
static PyObject *io_floor(PyObject *self, PyObject *args) {
  const char *group;
  int port, fifo;
  double rate;
  long long n;
  if (!PyArg_ParseTuple(args, "sidLp", &group, &port, &rate, &n, &fifo)) return NULL;
  if (!(rate > 0) || n < 1) {
    PyErr_SetString(PyExc_ValueError, "io_floor: rate and n must be positive");
    return NULL;
  }
  struct sockaddr_in emu = {.sin_family = AF_INET, .sin_port = htons((uint16_t)port)}, ctl = emu;
  ctl.sin_port = htons((uint16_t)(port + 1));
  emu.sin_addr.s_addr = ctl.sin_addr.s_addr = inet_addr(group);
  int s = mcast_socket(group, port);
  if (s < 0) return PyErr_SetFromErrno(PyExc_OSError);
  pid_t pid = fork();
  if (pid < 0) { close(s); return PyErr_SetFromErrno(PyExc_OSError); }
  char buf[256] = {0};
  if (pid == 0) {
    int c = mcast_socket(group, port + 1);
    long long k = 0;
    prctl(PR_SET_PDEATHSIG, SIGKILL);
    struct timeval tv = {2, 0};
    if (c >= 0) setsockopt(c, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    while (c >= 0 && k < 2 * n) {
      if (recv(c, buf, sizeof buf, 0) <= 0) break;
      if (buf[0] == 'q') break;
      if (++k % 2 == 0) sendto(c, buf, 100, 0, (void *)&emu, sizeof emu);
    }
    _exit(0);
  }
  struct timespec w = {0, 100000000};
  nanosleep(&w, NULL);
  int on = floor_sched(fifo);
  long long period = (long long)(1e9 / rate), late_n = 0, got = 0, worst = 0;
  long long due = mono_ns();
  for (long long i = 0; i < n; i++) {
    while (recv(s, buf, sizeof buf, MSG_DONTWAIT) > 0) got++;
    buf[0] = 's';
    sendto(s, buf, 100, 0, (void *)&ctl, sizeof ctl);
    sendto(s, buf, 100, 0, (void *)&ctl, sizeof ctl);
    struct timespec ts;
    due += period;
    ns_to_ts(due, &ts);
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
    }
    long long late = mono_ns() - due;
    if (late > worst) worst = late;
    if (late > period) late_n++;
  }
  floor_unsched(on);
  buf[0] = 'q';
  sendto(s, buf, 100, 0, (void *)&ctl, sizeof ctl);
  waitpid(pid, NULL, 0);
  close(s);
  return Py_BuildValue("(LLLi)", late_n, worst, got, on);
}

/* plant_step(motor, params, dt, substeps, x, u): one control period of the compiled plant
 * (the engine's parameters in the engine's order), for the tests against the Python
 * derivatives and steppers */
static PyObject *plant_step(PyObject *self, PyObject *args) {
  const char *motor;
  PyObject *params, *x, *u;
  double dt;
  int substeps;
  double v_dc = 0.0;
  int want_peaks = 0;
  if (!PyArg_ParseTuple(args, "sOdiOO|dp", &motor, &params, &dt, &substeps, &x, &u, &v_dc,
                        &want_peaks))
    return NULL;
  Plant p;
  memset(&p, 0, sizeof p);
  p.v_dc = v_dc;
  p.dt = dt;
  p.substeps = substeps < 1 ? 1 : substeps;
  p.h = dt / p.substeps;
  p.h2 = 0.5 * p.h;
  p.h6 = p.h / 6.0;
  double j, shift;
  if (strcmp(motor, "pmsm") == 0) {
    p.motor = MOTOR_PMSM;
    if (!PyArg_ParseTuple(params, "ddddddd", &p.n_p, &p.r_s, &p.l_d, &p.l_q, &p.psi, &p.b, &j))
      return NULL;
    p.ild = 1.0 / p.l_d; p.ilq = 1.0 / p.l_q; p.ij = 1.0 / j;
    p.kt = 1.5 * p.n_p; p.dl = p.l_d - p.l_q;
  } else {
    p.motor = MOTOR_SRM;
    if (!PyArg_ParseTuple(params, "dddddddddd", &p.n_r, &p.r, &p.psi_s, &p.a0, &p.a1, &p.a2,
                          &p.a3, &p.b, &j, &shift))
      return NULL;
    p.pa0 = p.a0 * p.psi_s; p.pa1 = p.a1 * p.psi_s; p.pa2 = p.a2 * p.psi_s;
    p.pa3 = p.a3 * p.psi_s;
    p.d1 = p.n_r * p.pa1; p.d2 = 2.0 * p.n_r * p.pa2; p.d3 = 3.0 * p.n_r * p.pa3;
    p.ij = 1.0 / j; p.sh1 = shift; p.sh2 = 2.0 * shift;
  }
  int ns = plant_states(&p), ni = plant_inputs(&p) + 1;
  double xs[5], us[4];
  if (!PyTuple_Check(x) || PyTuple_GET_SIZE(x) != ns || !PyTuple_Check(u) ||
      PyTuple_GET_SIZE(u) != ni) {
    PyErr_SetString(PyExc_ValueError, "plant_step: state or input of the wrong size");
    return NULL;
  }
  for (int i = 0; i < ns; i++) xs[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(x, i));
  for (int i = 0; i < ni; i++) us[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(u, i));
  if (PyErr_Occurred()) return NULL;
  if (p.motor == MOTOR_SRM) srm_step(&p, xs, us);
  else if (isnan(us[0])) pmsm_open_step(&p, xs, us[2]); /* the open bridge */
  else pmsm_step(&p, xs, us);
  PyObject *out = PyTuple_New(ns);
  for (int i = 0; i < ns; i++) PyTuple_SET_ITEM(out, i, PyFloat_FromDouble(xs[i]));
  if (want_peaks) return Py_BuildValue("(Ndd)", out, p.peak_i, p.peak_w);
  return out;
}

/* codec_pack(layout, counter, values) and codec_check(layout, data): the C codecs on a
 * Codec's layout (drive_hil.wire.fastlink.layout), for the tests against the Python ones */
static PyObject *codec_pack(PyObject *self, PyObject *args) {
  PyObject *layout, *vals;
  int counter;
  Msg m;
  if (!PyArg_ParseTuple(args, "OiO!", &layout, &counter, &PyTuple_Type, &vals)) return NULL;
  if (get_msg(layout, "layout", &m) < 0) return NULL;
  if (PyTuple_GET_SIZE(vals) != m.nsig) {
    PyErr_SetString(PyExc_ValueError, "codec_pack: one value per signal");
    return NULL;
  }
  double v[MAX_SIGS] = {0};
  uint8_t out[MAX_PAYLOAD];
  for (int i = 0; i < m.nsig; i++) v[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(vals, i));
  if (PyErr_Occurred()) return NULL;
  int r = msg_pack(&m, counter, v, out);
  if (r < 0) {
    PyErr_Format(PyExc_ValueError, "signal %d outside the DBC range", -1 - r);
    return NULL;
  }
  return PyBytes_FromStringAndSize((const char *)out, m.length);
}

static PyObject *codec_check(PyObject *self, PyObject *args) {
  PyObject *layout;
  const char *data;
  Py_ssize_t n;
  Msg m;
  if (!PyArg_ParseTuple(args, "Oy#", &layout, &data, &n)) return NULL;
  if (get_msg(layout, "layout", &m) < 0) return NULL;
  double v[MAX_SIGS];
  int r = msg_check(&m, (const uint8_t *)data, (int)(n > MAX_PAYLOAD ? MAX_PAYLOAD + 1 : n), v);
  if (r) return Py_BuildValue("(sO)", REASON_NAMES[r - 1], Py_None);
  PyObject *t = PyTuple_New(m.nsig);
  for (int i = 0; i < m.nsig; i++) PyTuple_SET_ITEM(t, i, PyFloat_FromDouble(v[i]));
  return Py_BuildValue("(sN)", "ok", t);
}

static PyMethodDef module_methods[] = {
    {"plant_step", plant_step, METH_VARARGS, "One period of the compiled plant (tests)."},
    {"codec_pack", codec_pack, METH_VARARGS, "The C codec's pack (tests)."},
    {"codec_check", codec_check, METH_VARARGS, "The C codec's check (tests)."},
    {"timer_floor", timer_floor, METH_VARARGS, "A bare clock_nanosleep tick loop."},
    {"io_floor", io_floor, METH_VARARGS, "The emulator's I/O per tick in C, with a partner."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "drive_hil.emulator._rtengine",
                                    "The compiled real-time tick engine.", -1, module_methods};

PyMODINIT_FUNC PyInit__rtengine(void) {
  crc_init();
  if (PyType_Ready(&EngineType) < 0) return NULL;
  PyObject *m = PyModule_Create(&module);
  if (!m) return NULL;
  Py_INCREF(&EngineType);
  if (PyModule_AddObject(m, "Engine", (PyObject *)&EngineType) < 0) {
    Py_DECREF(&EngineType);
    Py_DECREF(m);
    return NULL;
  }
  PyModule_AddIntConstant(m, "EV_DONE", EV_DONE);
  PyModule_AddIntConstant(m, "EV_FRAME", EV_FRAME);
  PyModule_AddIntConstant(m, "EV_RAW", EV_RAW);
  PyModule_AddIntConstant(m, "EV_STATUS", EV_STATUS);
  PyModule_AddIntConstant(m, "EV_SAFE", EV_SAFE);
  PyModule_AddIntConstant(m, "EV_RESET", EV_RESET);
  PyModule_AddIntConstant(m, "EV_WRITE_ERROR", EV_WRITE_ERROR);
  PyModule_AddIntConstant(m, "EV_SEND_ERROR", EV_SEND_ERROR);
  PyModule_AddIntConstant(m, "EV_CLIPPED", EV_CLIPPED);
  PyModule_AddIntConstant(m, "SAFE_OVERCURRENT", SAFE_OVERCURRENT);
  PyModule_AddIntConstant(m, "SAFE_OVERSPEED", SAFE_OVERSPEED);
  PyModule_AddIntConstant(m, "SAFE_WATCHDOG", SAFE_WATCHDOG);
  PyModule_AddIntConstant(m, "SAFE_PEER_LOST", SAFE_PEER_LOST);
  PyModule_AddIntConstant(m, "SAFE_INVALID", SAFE_INVALID);
  return m;
}
