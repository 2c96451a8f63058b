/* drive-hil's wire in C, shared by the compiled engine (drive_hil/emulator/_rtengine.c) and
 * the compiled frame link (drive_hil/wire/_fastlink.c): the AUTOSAR E2E profile 1 CRC, the
 * DBC's codecs (the layouts come from drive_hil.wire.protocol.Codec, by signal), the E2E
 * receiver, python-can's udp_multicast datagram and SocketCAN frames, the loopback echo of
 * a node's own datagrams, duration histograms. Each function does what the Python function
 * it names does, so that a compiled and a Python node see the same frames the same way.
 * Header-only: each extension compiles its own copy (static functions).
 */
#ifndef DRIVE_HIL_CWIRE_H
#define DRIVE_HIL_CWIRE_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <arpa/inet.h>
#include <errno.h>
#include <limits.h>
#include <math.h>
#include <netinet/in.h>
#include <stdint.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define MAX_SIGS 16
#define MAX_PAYLOAD 64
#define SPOOL_FRAME 78 /* "<dIBB64s": timestamp, CAN ID, length, flags, payload */
#define ROW_MAX 16
#define FLAG_EXTENDED 1
#define FLAG_REMOTE 2
#define FLAG_ERROR 4
#define FLAG_FD 8
#define CAN_EFF_FLAG 0x80000000U
#define CAN_RTR_FLAG 0x40000000U
#define CAN_ERR_FLAG 0x20000000U
#define CAN_EFF_MASK 0x1FFFFFFFU
#define CANFD_BRS 0x01
#define E2E_MODULO 15
#define ECHO_CAP 65536 /* power of two */
#define ECHO_WINDOW_NS 30000000000LL /* a stalled node sends nothing: its echoes wait in order */

/* reject reasons counted here, in drive_hil.emulator.node.RxCounters' names */
enum { R_WRONG_LENGTH = 0, R_WRONG_CRC, R_OUT_OF_RANGE, R_E2E_SEQUENCE, R_STALE, R_FUTURE,
       R_FOREIGN_SENDER, R_STARTUP, R_COUNT };
/* R_STARTUP: a further answer to sample 0, to the start-up offers the protocol asks a
 * controller to answer; counted, never a rejection */
static const char *REASON_NAMES[R_COUNT] = {"wrong_length", "wrong_crc", "out_of_range",
                                            "e2e_sequence", "stale_command", "future_command",
                                            "foreign_sender", "startup_answers"};
enum { E2E_OK = 0, E2E_REPEATED, E2E_OKSOMELOST, E2E_WRONGSEQUENCE, E2E_WRONGCRC,
       E2E_NONEWDATA, E2E_STATES };

/* ------------------------------------------------------------------ CRC-8 SAE J1850 */
static uint8_t CRC_TABLE[256];

static void crc_init(void) {
  for (int i = 0; i < 256; i++) {
    uint8_t c = (uint8_t)i;
    for (int b = 0; b < 8; b++) c = (uint8_t)((c & 0x80) ? (c << 1) ^ 0x1D : c << 1);
    CRC_TABLE[i] = c;
  }
}

/* AUTOSAR E2E profile 1, both data-id bytes: CRC-8 (0x1D) from 0 over the id's low byte,
 * its high byte and the payload after the CRC byte (the autosar-e2e package's result). */
static uint8_t p01_crc(const uint8_t *data, int n, uint32_t data_id) {
  uint8_t c = 0;
  c = CRC_TABLE[c ^ (uint8_t)(data_id & 0xFF)];
  c = CRC_TABLE[c ^ (uint8_t)((data_id >> 8) & 0xFF)];
  for (int i = 1; i < n; i++) c = CRC_TABLE[c ^ data[i]];
  return c;
}

/* ------------------------------------------------------------------ codecs from the DBC */
typedef struct {
  int start, length, is_signed, plain; /* plain: scale 1 and offset 0 (Python: int(v)) */
  double scale, offset, lo, hi;
} Sig;

typedef struct {
  uint32_t frame_id;
  int length, nsig, counter_idx, crc_idx;
  Sig sig[MAX_SIGS];
} Msg;

static void put_bits(uint8_t *buf, int start, int length, uint64_t raw) {
  for (int i = 0; i < length; i++) {
    int pos = start + i;
    if ((raw >> i) & 1U)
      buf[pos >> 3] |= (uint8_t)(1U << (pos & 7));
  }
}

static uint64_t get_bits(const uint8_t *buf, int start, int length) {
  uint64_t raw = 0;
  for (int i = 0; i < length; i++) {
    int pos = start + i;
    if ((buf[pos >> 3] >> (pos & 7)) & 1U) raw |= (uint64_t)1 << i;
  }
  return raw;
}

/* Pack physical values (by signal index; the E2E signals' entries are ignored) with the
 * counter: the compiled Python codec's arithmetic (round half to even, as Python's round).
 * Returns -1 - (signal index) for a value outside the DBC range. */
static int msg_pack(const Msg *m, int counter, const double *v, uint8_t *out) {
  memset(out, 0, (size_t)m->length);
  for (int i = 0; i < m->nsig; i++) {
    const Sig *s = &m->sig[i];
    uint64_t mask = s->length >= 64 ? ~(uint64_t)0 : (((uint64_t)1 << s->length) - 1);
    if (i == m->crc_idx) continue;
    if (i == m->counter_idx) {
      put_bits(out, s->start, s->length, (uint64_t)counter & mask);
      continue;
    }
    double x = v[i];
    if (!(s->lo <= x && x <= s->hi)) return -1 - i;
    int64_t r = s->plain ? (int64_t)x : (int64_t)nearbyint((x - s->offset) / s->scale);
    put_bits(out, s->start, s->length, (uint64_t)r & mask);
  }
  out[0] = p01_crc(out, m->length, m->frame_id);
  return 0;
}

/* Check and unpack: 0 and the values of every signal, or a reject reason. */
static int msg_check(const Msg *m, const uint8_t *data, int n, double *v) {
  if (n != m->length) return R_WRONG_LENGTH + 1;
  if (data[0] != p01_crc(data, n, m->frame_id)) return R_WRONG_CRC + 1;
  for (int i = 0; i < m->nsig; i++) {
    const Sig *s = &m->sig[i];
    uint64_t raw = get_bits(data, s->start, s->length);
    double x;
    if (s->is_signed) {
      int64_t r = (int64_t)raw;
      if (raw & ((uint64_t)1 << (s->length - 1))) r -= (int64_t)1 << s->length;
      x = (double)r;
    } else {
      x = (double)raw;
    }
    if (!s->plain) x = x * s->scale + s->offset;
    if (!(s->lo <= x && x <= s->hi)) return R_OUT_OF_RANGE + 1;
    v[i] = x;
  }
  return 0;
}

/* ------------------------------------------------------------------ E2E receiver */
typedef struct {
  int last, candidate; /* -1: none */
  long long lost;
  long long counts[E2E_STATES];
  int max_delta;
} E2ERx;

static int e2e_check(E2ERx *r, int counter, int crc_valid) {
  int st;
  if (!crc_valid || counter < 0 || counter >= E2E_MODULO) {
    st = E2E_WRONGCRC;
  } else if (r->last < 0) {
    st = E2E_OK;
    r->last = counter;
  } else {
    int delta = ((counter - r->last) % E2E_MODULO + E2E_MODULO) % E2E_MODULO;
    if (delta == 0) st = E2E_REPEATED;
    else if (delta == 1) st = E2E_OK;
    else if (delta <= r->max_delta) {
      st = E2E_OKSOMELOST;
      r->lost += delta - 1;
    } else if (r->candidate >= 0 &&
               ((counter - r->candidate) % E2E_MODULO + E2E_MODULO) % E2E_MODULO == 1) {
      st = E2E_OK;
      r->lost += ((r->candidate - r->last - 1) % E2E_MODULO + E2E_MODULO) % E2E_MODULO;
    } else {
      st = E2E_WRONGSEQUENCE;
    }
    if (st == E2E_WRONGSEQUENCE) {
      r->candidate = counter;
    } else if (st != E2E_REPEATED) {
      r->last = counter;
      r->candidate = -1;
    }
  }
  r->counts[st]++;
  return st;
}

/* ------------------------------------------------------------------ durations */
/* drive_hil.timing.Durations' bins: 1 % wide from 100 ns, counted here, merged in Python */
#define DUR_LO 100.0
typedef struct {
  long long *counts;
  int bins;
  long long count, max;
  double inv_log_ratio;
} Dur;

static void dur_add(Dur *d, long long ns) {
  d->count++;
  if (ns > d->max) d->max = ns;
  int i = ns <= 100 ? 0 : (int)(log((double)ns * 0.01) * d->inv_log_ratio) + 1;
  d->counts[i < d->bins ? i : d->bins - 1]++;
}

/* ------------------------------------------------------------------ clocks */
static inline long long mono_ns(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static inline double wall_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_REALTIME, &t);
  return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static void ns_to_ts(long long ns, struct timespec *ts) {
  ts->tv_sec = (time_t)(ns / 1000000000LL);
  ts->tv_nsec = (long)(ns % 1000000000LL);
}


/* ------------------------------------------------------------------ the link */
typedef struct {
  int fd, udp, fd_frames;
  struct sockaddr_in dest;
  uint8_t head[64], id_key[64], flags_std[128], data_key[64], tail_classic[96], tail_fd[96];
  int n_head, n_id_key, n_flags_std, n_data_key, n_tail_classic, n_tail_fd;
  uint32_t *filter_ids; /* NULL: every frame */
  int n_filter;
  /* own datagrams sent, for the loopback echo: hashes and send times in send order */
  uint64_t *echo_hash;
  long long *echo_ns;
  long long echo_head, echo_tail;
  long long own_echoes, bad_frames;
  /* spin this long on a non-blocking receive before sleeping in select (run.busy_poll_us):
   * no wake-up latency in a lockstep round trip, at the cost of CPU */
  long long busy_poll_ns;
} Wire;

typedef struct {
  double ts;
  uint32_t id;
  int flags, len;
  const uint8_t *data;
} RxFrame;

static uint64_t fnv1a(const uint8_t *d, size_t n) {
  uint64_t h = 1469598103934665603ULL;
  for (size_t i = 0; i < n; i++) {
    h ^= d[i];
    h *= 1099511628211ULL;
  }
  return h;
}

static void echo_expire(Wire *w, long long now) {
  while (w->echo_head < w->echo_tail &&
         (w->echo_tail - w->echo_head >= ECHO_CAP ||
          now - w->echo_ns[w->echo_head & (ECHO_CAP - 1)] > ECHO_WINDOW_NS))
    w->echo_head++;
}

static void echo_remember(Wire *w, const uint8_t *d, size_t n) {
  long long now = mono_ns();
  echo_expire(w, now);
  w->echo_hash[w->echo_tail & (ECHO_CAP - 1)] = fnv1a(d, n);
  w->echo_ns[w->echo_tail & (ECHO_CAP - 1)] = now;
  w->echo_tail++;
}

/* The kernel loops every datagram back to its sender, in send order: an own datagram is one
 * byte-equal to one sent within the window (bounded by time, not by count). */
static int echo_take(Wire *w, const uint8_t *d, size_t n) {
  uint64_t h = fnv1a(d, n);
  for (long long i = w->echo_head; i < w->echo_tail; i++) {
    if (w->echo_hash[i & (ECHO_CAP - 1)] == h) {
      w->echo_head = i + 1; /* older ones were lost on the way back: forget them */
      return 1;
    }
  }
  return 0;
}

static int put_msgpack_uint(uint8_t *b, unsigned v) {
  if (v < 128) { b[0] = (uint8_t)v; return 1; }
  if (v < 256) { b[0] = 0xCC; b[1] = (uint8_t)v; return 2; }
  b[0] = 0xCD; b[1] = (uint8_t)(v >> 8); b[2] = (uint8_t)v; return 3;
}

/* One frame onto the bus (drive_hil.wire.mcast.McastLink.send, SocketcanLink.send); its
 * time stamp in *ts. 0, or -1 with errno. */
static int wire_send(Wire *w, uint32_t id, const uint8_t *data, int n, double *ts_out) {
  double ts = wall_s();
  int fd = w->fd_frames && n > 8;
  ssize_t r;
  if (w->udp) {
    uint8_t buf[512];
    int p = 0;
    memcpy(buf, w->head, (size_t)w->n_head); p += w->n_head;
    uint64_t bits;
    memcpy(&bits, &ts, 8);
    for (int i = 7; i >= 0; i--) buf[p++] = (uint8_t)(bits >> (8 * i));
    memcpy(buf + p, w->id_key, (size_t)w->n_id_key); p += w->n_id_key;
    p += put_msgpack_uint(buf + p, id);
    memcpy(buf + p, w->flags_std, (size_t)w->n_flags_std); p += w->n_flags_std;
    p += put_msgpack_uint(buf + p, (unsigned)n);
    memcpy(buf + p, w->data_key, (size_t)w->n_data_key); p += w->n_data_key;
    buf[p++] = (uint8_t)n;
    memcpy(buf + p, data, (size_t)n); p += n;
    if (fd) { memcpy(buf + p, w->tail_fd, (size_t)w->n_tail_fd); p += w->n_tail_fd; }
    else { memcpy(buf + p, w->tail_classic, (size_t)w->n_tail_classic); p += w->n_tail_classic; }
    echo_remember(w, buf, (size_t)p);
    do {
      r = sendto(w->fd, buf, (size_t)p, 0, (struct sockaddr *)&w->dest, sizeof w->dest);
    } while (r < 0 && errno == EINTR);
  } else {
    uint8_t buf[72];
    size_t len;
    memset(buf, 0, sizeof buf);
    memcpy(buf, &id, 4);
    buf[4] = (uint8_t)n;
    if (n > 8) { buf[5] = CANFD_BRS; memcpy(buf + 8, data, (size_t)n); len = 72; }
    else { memcpy(buf + 8, data, (size_t)n); len = 16; }
    long long give_up = mono_ns() + 50000000LL;
    for (;;) { /* a full transmit queue drains: wait for it, within 50 ms */
      r = write(w->fd, buf, len);
      if (r >= 0 || (errno != EINTR && errno != EAGAIN && errno != ENOBUFS)) break;
      if (errno == EINTR) continue;
      if (mono_ns() > give_up) break;
      struct timespec pause = {0, 100000};
      nanosleep(&pause, NULL);
    }
  }
  if (ts_out) *ts_out = ts;
  return r < 0 ? -1 : 0;
}

/* python-can's datagram as python-can writes it (drive_hil.wire.mcast._unpack_standard);
 * 0 when it is laid out otherwise (then Python's msgpack decoder decides) */
static int parse_datagram(const Wire *w, const uint8_t *d, int n, RxFrame *f) {
  int p = w->n_head + 8;
  if (n < p + w->n_id_key + 1 || memcmp(d, w->head, (size_t)w->n_head) != 0 ||
      memcmp(d + p, w->id_key, (size_t)w->n_id_key) != 0)
    return 0;
  p += w->n_id_key;
  uint32_t cid;
  uint8_t b = d[p];
  if (b < 0x80) { cid = b; p += 1; }
  else if (b == 0xCD && p + 2 < n) { cid = ((uint32_t)d[p + 1] << 8) | d[p + 2]; p += 3; }
  else if (b == 0xCC && p + 1 < n) { cid = d[p + 1]; p += 2; }
  else return 0;
  if (cid > 0x7FF || p + w->n_flags_std + 1 + w->n_data_key + 1 > n ||
      memcmp(d + p, w->flags_std, (size_t)w->n_flags_std) != 0)
    return 0;
  p += w->n_flags_std;
  int dlc = d[p++];
  if (memcmp(d + p, w->data_key, (size_t)w->n_data_key) != 0) return 0;
  p += w->n_data_key;
  int m = d[p++];
  if (dlc != m || p + m > n) return 0;
  const uint8_t *payload = d + p;
  p += m;
  int rest = n - p;
  if (rest == w->n_tail_classic && memcmp(d + p, w->tail_classic, (size_t)rest) == 0 && m <= 8)
    f->flags = 0;
  else if (rest == w->n_tail_fd && memcmp(d + p, w->tail_fd, (size_t)rest) == 0 && m <= 64)
    f->flags = FLAG_FD;
  else
    return 0;
  f->id = cid;
  f->data = payload;
  f->len = m;
  return 1;
}

/* Wait until the socket is readable or `until_ns`: 1 readable, 0 timed out, -2 a signal,
 * -1 an error. select, not poll: poll rounds up to whole milliseconds. */
static int wire_wait(Wire *w, long long until_ns) {
  for (;;) {
    long long rem = until_ns - mono_ns();
    if (rem <= 0) return 0;
    fd_set rd;
    FD_ZERO(&rd);
    FD_SET(w->fd, &rd);
    struct timeval tv = {(time_t)(rem / 1000000000LL),
                         (suseconds_t)((rem % 1000000000LL) / 1000)};
    if (tv.tv_sec == 0 && tv.tv_usec == 0) tv.tv_usec = 1;
    int r = select(w->fd + 1, &rd, NULL, NULL, &tv);
    if (r > 0) return 1;
    if (r == 0) continue; /* select rounds: look at the clock again */
    if (errno == EINTR) return -2;
    return -1;
  }
}

/* One datagram or CAN frame if one is waiting: its length + 1, 0 none, -2 a signal, -1 an
 * error; *ts the kernel's receive stamp (SO_TIMESTAMPNS), else the time now. */
static int wire_read(Wire *w, uint8_t *buf, int cap, double *ts) {
  struct iovec iov = {buf, (size_t)cap};
  char anc[64];
  struct msghdr mh;
  memset(&mh, 0, sizeof mh);
  mh.msg_iov = &iov;
  mh.msg_iovlen = 1;
  mh.msg_control = anc;
  mh.msg_controllen = sizeof anc;
  ssize_t n = recvmsg(w->fd, &mh, MSG_DONTWAIT);
  if (n < 0) {
    if (errno == EAGAIN || errno == EWOULDBLOCK) return 0;
    if (errno == EINTR) return -2;
    return -1;
  }
  *ts = -1.0;
  for (struct cmsghdr *c = CMSG_FIRSTHDR(&mh); c; c = CMSG_NXTHDR(&mh, c)) {
    if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SO_TIMESTAMPNS) {
      struct timespec t;
      memcpy(&t, CMSG_DATA(c), sizeof t);
      *ts = (double)(t.tv_sec + t.tv_nsec * 1e-9);
    }
  }
  if (*ts < 0) *ts = wall_s();
  return (int)n + 1; /* + 1: a zero-length datagram is still one */
}

static int wire_passes(const Wire *w, const RxFrame *f) {
  if (!w->filter_ids) return 1;
  if (f->flags & FLAG_EXTENDED) return 0;
  for (int i = 0; i < w->n_filter; i++)
    if (w->filter_ids[i] == f->id) return 1;
  return 0;
}

/* The next frame before `until_ns`: own echoes dropped, frames outside the filter skipped.
 * Returns 1 with *f (its data inside buf), 2 for a datagram laid out otherwise (all of buf,
 * length in f->len, for Python's decoder), 0 timed out, -2 a signal, -1 an error. */
static int wire_next_unlocked(Wire *w, uint8_t *buf, int cap, long long until_ns,
                              RxFrame *f);

/* wire_next without the GIL: other Python threads (a node in the same process, a logger) run
 * while this one waits or spins; it touches no Python object */
static int wire_next(Wire *w, uint8_t *buf, int cap, long long until_ns, RxFrame *f) {
  int r;
  Py_BEGIN_ALLOW_THREADS
  r = wire_next_unlocked(w, buf, cap, until_ns, f);
  Py_END_ALLOW_THREADS
  return r;
}

static int wire_next_unlocked(Wire *w, uint8_t *buf, int cap, long long until_ns,
                              RxFrame *f) {
  long long spin_until = w->busy_poll_ns > 0 ? mono_ns() + w->busy_poll_ns : 0;
  if (spin_until > until_ns) spin_until = until_ns;
  for (;;) {
    int got = wire_read(w, buf, cap, &f->ts);
    if (got == -2 || got == -1) return got;
    if (got == 0 && spin_until && mono_ns() < spin_until) continue;
    if (got == 0) {
      int r = wire_wait(w, until_ns);
      if (r <= 0) return r;
      continue;
    }
    int n = got - 1;
    if (w->udp) {
      if (echo_take(w, buf, (size_t)n)) {
        w->own_echoes++;
        continue;
      }
      if (!parse_datagram(w, buf, n, f)) {
        f->len = n;
        f->data = buf;
        return 2;
      }
    } else {
      if (n != 16 && n != 72) {
        w->bad_frames++;
        continue;
      }
      uint32_t raw_id;
      memcpy(&raw_id, buf, 4);
      int len = buf[4], cap_len = n == 72 ? 64 : 8;
      f->len = len > cap_len ? cap_len : len;
      f->flags = (n == 72 ? FLAG_FD : 0) | (raw_id & CAN_EFF_FLAG ? FLAG_EXTENDED : 0) |
                 (raw_id & CAN_RTR_FLAG ? FLAG_REMOTE : 0) |
                 (raw_id & CAN_ERR_FLAG ? FLAG_ERROR : 0);
      f->id = raw_id & CAN_EFF_MASK;
      f->data = buf + 8;
    }
    if (!wire_passes(w, f)) continue;
    return 1;
  }
}

static inline long long seq_delta(long long newer, long long older, long long modulo) {
  long long d = ((newer - older) % modulo + modulo) % modulo;
  return d >= modulo / 2 ? d - modulo : d;
}

/* ------------------------------------------------------------------ configuration */
static int get_bytes(PyObject *d, const char *key, uint8_t *out, int cap, int *n) {
  PyObject *o = PyDict_GetItemString(d, key);
  if (!o || !PyBytes_Check(o) || PyBytes_GET_SIZE(o) > cap) {
    PyErr_Format(PyExc_ValueError, "config: %s must be bytes of at most %d", key, cap);
    return -1;
  }
  memcpy(out, PyBytes_AS_STRING(o), (size_t)PyBytes_GET_SIZE(o));
  *n = (int)PyBytes_GET_SIZE(o);
  return 0;
}

static int get_double(PyObject *d, const char *key, double *out) {
  PyObject *o = PyDict_GetItemString(d, key);
  if (!o) {
    PyErr_Format(PyExc_KeyError, "config lacks %s", key);
    return -1;
  }
  *out = PyFloat_AsDouble(o);
  return PyErr_Occurred() ? -1 : 0;
}

static int get_ll(PyObject *d, const char *key, long long *out) {
  PyObject *o = PyDict_GetItemString(d, key);
  if (!o) {
    PyErr_Format(PyExc_KeyError, "config lacks %s", key);
    return -1;
  }
  *out = PyLong_AsLongLong(o);
  return PyErr_Occurred() ? -1 : 0;
}

static int get_int(PyObject *d, const char *key, int *out) {
  long long v;
  if (get_ll(d, key, &v) < 0) return -1;
  *out = (int)v;
  return 0;
}

/* (frame_id, length, counter index, crc index, ((start, length, signed, scale, offset, lo,
 * hi), ...)): drive_hil.wire.protocol.Codec's layouts */
static int get_msg(PyObject *o, const char *key, Msg *m) {
  PyObject *sigs;
  if (!o || !PyArg_ParseTuple(o, "IiiiO", &m->frame_id, &m->length, &m->counter_idx,
                              &m->crc_idx, &sigs)) {
    if (!PyErr_Occurred()) PyErr_Format(PyExc_KeyError, "config lacks %s", key);
    return -1;
  }
  if (!PyTuple_Check(sigs) || PyTuple_GET_SIZE(sigs) > MAX_SIGS || m->length > MAX_PAYLOAD) {
    PyErr_Format(PyExc_ValueError, "config: %s has too many signals", key);
    return -1;
  }
  m->nsig = (int)PyTuple_GET_SIZE(sigs);
  for (int i = 0; i < m->nsig; i++) {
    Sig *s = &m->sig[i];
    if (!PyArg_ParseTuple(PyTuple_GET_ITEM(sigs, i), "iipdddd", &s->start, &s->length,
                          &s->is_signed, &s->scale, &s->offset, &s->lo, &s->hi))
      return -1;
    s->plain = s->scale == 1.0 && s->offset == 0.0;
    if (s->start < 0 || s->length < 1 || s->length > 63 || s->start + s->length > 8 * m->length) {
      PyErr_Format(PyExc_ValueError, "config: %s signal %d does not fit", key, i);
      return -1;
    }
  }
  return 0;
}

static int get_msg_key(PyObject *d, const char *key, Msg *m) {
  return get_msg(PyDict_GetItemString(d, key), key, m);
}

/* the link's part of a config: fd, transport, dest and the datagram's pieces, filter_ids */
static int wire_config(Wire *w, PyObject *c) {
  PyObject *o;
  const char *transport;
  if (get_int(c, "fd", &w->fd) < 0 || get_int(c, "fd_frames", &w->fd_frames) < 0) return -1;
  o = PyDict_GetItemString(c, "transport");
  if (!o || !(transport = PyUnicode_AsUTF8(o))) {
    if (!PyErr_Occurred()) PyErr_SetString(PyExc_KeyError, "config lacks transport");
    return -1;
  }
  w->udp = strcmp(transport, "udp") == 0;
  if (w->udp) {
    const char *group;
    int port;
    o = PyDict_GetItemString(c, "dest");
    if (!o || !PyArg_ParseTuple(o, "si", &group, &port)) {
      if (!PyErr_Occurred()) PyErr_SetString(PyExc_KeyError, "config lacks dest");
      return -1;
    }
    memset(&w->dest, 0, sizeof w->dest);
    w->dest.sin_family = AF_INET;
    w->dest.sin_port = htons((uint16_t)port);
    w->dest.sin_addr.s_addr = inet_addr(group);
    if (get_bytes(c, "mp_head", w->head, sizeof w->head, &w->n_head) < 0 ||
        get_bytes(c, "mp_id", w->id_key, sizeof w->id_key, &w->n_id_key) < 0 ||
        get_bytes(c, "mp_flags", w->flags_std, sizeof w->flags_std, &w->n_flags_std) < 0 ||
        get_bytes(c, "mp_data", w->data_key, sizeof w->data_key, &w->n_data_key) < 0 ||
        get_bytes(c, "mp_tail_classic", w->tail_classic, sizeof w->tail_classic,
                  &w->n_tail_classic) < 0 ||
        get_bytes(c, "mp_tail_fd", w->tail_fd, sizeof w->tail_fd, &w->n_tail_fd) < 0)
      return -1;
  }
  o = PyDict_GetItemString(c, "busy_poll_s");
  if (o) {
    double b = PyFloat_AsDouble(o);
    if (PyErr_Occurred()) return -1;
    w->busy_poll_ns = (long long)(b * 1e9);
  }
  w->echo_hash = PyMem_Calloc(ECHO_CAP, sizeof(uint64_t));
  w->echo_ns = PyMem_Calloc(ECHO_CAP, sizeof(long long));
  if (!w->echo_hash || !w->echo_ns) {
    PyErr_NoMemory();
    return -1;
  }
  o = PyDict_GetItemString(c, "filter_ids");
  if (o && o != Py_None) {
    PyObject *seq = PySequence_Fast(o, "filter_ids must be a sequence");
    if (!seq) return -1;
    w->n_filter = (int)PySequence_Fast_GET_SIZE(seq);
    w->filter_ids = PyMem_Calloc((size_t)(w->n_filter + 1), sizeof(uint32_t));
    for (int i = 0; i < w->n_filter; i++)
      w->filter_ids[i] = (uint32_t)PyLong_AsUnsignedLong(PySequence_Fast_GET_ITEM(seq, i));
    Py_DECREF(seq);
    if (PyErr_Occurred()) return -1;
  }
  return 0;
}

static void wire_free(Wire *w) {
  PyMem_Free(w->filter_ids);
  PyMem_Free(w->echo_hash);
  PyMem_Free(w->echo_ns);
  w->filter_ids = NULL;
  w->echo_hash = NULL;
  w->echo_ns = NULL;
}

#endif
