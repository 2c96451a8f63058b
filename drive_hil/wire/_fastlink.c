/* The compiled frame link (optional; drive_hil/wire/fastlink.py wraps it and falls back to
 * the Python links where it is not built): drive-hil's udp_multicast and socketcan links in C,
 * with the E2E, length and range checks of the messages a node takes most (the controller's
 * sensor frames) done on receipt. The node's Python loop then handles a frame already
 * checked: one call per frame instead of a receive, a decode and a check.
 */
#include "cwire.h"

#define MAX_CHECKED 8

typedef struct {
  PyObject_HEAD
  Wire w;
  int n_checked;
  Msg checked[MAX_CHECKED];
  E2ERx e2e[MAX_CHECKED];
  int max_delta;
  uint8_t buf[4096];
} FastLink;

static void FastLink_dealloc(FastLink *l) {
  wire_free(&l->w);
  Py_TYPE(l)->tp_free((PyObject *)l);
}

static void reset_checks(FastLink *l) {
  for (int i = 0; i < l->n_checked; i++) {
    memset(&l->e2e[i], 0, sizeof l->e2e[i]);
    l->e2e[i].last = l->e2e[i].candidate = -1;
    l->e2e[i].max_delta = l->max_delta;
  }
}

/* config: the link's (fd, transport, dest, datagram pieces, filter_ids, fd_frames), and
 * checked: the layouts of the messages checked on receipt, e2e_max_delta */
static int FastLink_init(FastLink *l, PyObject *args, PyObject *kw) {
  PyObject *c, *checked;
  if (!PyArg_ParseTuple(args, "O!", &PyDict_Type, &c)) return -1;
  if (wire_config(&l->w, c) < 0 || get_int(c, "e2e_max_delta", &l->max_delta) < 0) return -1;
  checked = PyDict_GetItemString(c, "checked");
  if (!checked || !PyTuple_Check(checked) || PyTuple_GET_SIZE(checked) > MAX_CHECKED) {
    PyErr_SetString(PyExc_ValueError, "config: checked must be a tuple of at most 8 layouts");
    return -1;
  }
  l->n_checked = (int)PyTuple_GET_SIZE(checked);
  for (int i = 0; i < l->n_checked; i++)
    if (get_msg(PyTuple_GET_ITEM(checked, i), "checked", &l->checked[i]) < 0) return -1;
  reset_checks(l);
  (void)kw;
  return 0;
}

static const char *CHECK_REASONS[] = {"wrong_length", "wrong_crc", "out_of_range",
                                      "e2e_sequence"};

/* recv_checked(timeout): None when nothing came within timeout seconds (None: forever);
 * else (ts, id, data, flags, index, reason, values): index of the checked message (-1:
 * not one; -2: a datagram laid out otherwise, data holding all of it), and for a checked
 * one the verdict of drive_hil.wire.e2e.accept: reason None and the values of every
 * signal, or a reason and None. */
static PyObject *recv_impl(FastLink *l, PyObject *args, int check) {
  PyObject *timeout = Py_None;
  if (!PyArg_ParseTuple(args, "|O", &timeout)) return NULL;
  long long until;
  if (timeout == Py_None) {
    until = LLONG_MAX;
  } else {
    double t = PyFloat_AsDouble(timeout);
    if (PyErr_Occurred()) return NULL;
    until = mono_ns() + (t > 0 ? (long long)(t * 1e9) : 0);
  }
  RxFrame f = {0};
  for (;;) {
    int r = wire_next(&l->w, l->buf, sizeof l->buf, until, &f);
    if (r == 0) Py_RETURN_NONE;
    if (r == -2) {
      if (PyErr_CheckSignals() < 0) return NULL;
      continue;
    }
    if (r < 0) return PyErr_SetFromErrno(PyExc_OSError);
    if (r == 2)
      return Py_BuildValue("(dIy#iiOO)", f.ts, 0U, (const char *)f.data, (Py_ssize_t)f.len, 0,
                           -2, Py_None, Py_None);
    int idx = -1;
    if (check && !(f.flags & (FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR)))
      for (int i = 0; i < l->n_checked; i++)
        if (l->checked[i].frame_id == f.id) {
          idx = i;
          break;
        }
    if (idx < 0)
      return Py_BuildValue("(dIy#iiOO)", f.ts, f.id, (const char *)f.data, (Py_ssize_t)f.len,
                           f.flags, -1, Py_None, Py_None);
    double v[MAX_SIGS];
    const Msg *m = &l->checked[idx];
    int bad = msg_check(m, f.data, f.len, v);
    int reason = -1;
    if (bad) {
      if (bad - 1 == R_WRONG_CRC) e2e_check(&l->e2e[idx], 0, 0);
      reason = bad - 1;
    } else {
      int st = e2e_check(&l->e2e[idx], (int)v[m->counter_idx], 1);
      if (st == E2E_REPEATED || st == E2E_WRONGSEQUENCE) reason = R_E2E_SEQUENCE;
    }
    PyObject *values;
    if (reason >= 0) {
      values = Py_None;
      Py_INCREF(values);
    } else {
      values = PyTuple_New(m->nsig);
      if (!values) return NULL;
      for (int i = 0; i < m->nsig; i++) PyTuple_SET_ITEM(values, i, PyFloat_FromDouble(v[i]));
    }
    if (reason >= 0)
      return Py_BuildValue("(dIy#iisN)", f.ts, f.id, (const char *)f.data, (Py_ssize_t)f.len,
                           f.flags, idx, CHECK_REASONS[reason], values);
    return Py_BuildValue("(dIy#iiON)", f.ts, f.id, (const char *)f.data, (Py_ssize_t)f.len,
                         f.flags, idx, Py_None, values);
  }
}

static PyObject *FastLink_recv_checked(FastLink *l, PyObject *args) { return recv_impl(l, args, 1); }
static PyObject *FastLink_recv_raw(FastLink *l, PyObject *args) { return recv_impl(l, args, 0); }

static PyObject *FastLink_send(FastLink *l, PyObject *args) {
  unsigned int id;
  const char *data;
  Py_ssize_t n;
  if (!PyArg_ParseTuple(args, "Iy#", &id, &data, &n)) return NULL;
  if (n > MAX_PAYLOAD) {
    PyErr_SetString(PyExc_ValueError, "send: payload longer than 64 bytes");
    return NULL;
  }
  if (wire_send(&l->w, id, (const uint8_t *)data, (int)n, NULL) < 0)
    return PyErr_SetFromErrno(PyExc_OSError);
  Py_RETURN_NONE;
}

/* pack_send(index, counter, values): a checked message's layout packed with its E2E
 * protection and sent (the command on the controller's hot path) */
static PyObject *FastLink_pack_send(FastLink *l, PyObject *args) {
  int idx, counter;
  PyObject *vals;
  if (!PyArg_ParseTuple(args, "iiO!", &idx, &counter, &PyTuple_Type, &vals)) return NULL;
  if (idx < 0 || idx >= l->n_checked) {
    PyErr_SetString(PyExc_IndexError, "pack_send: no such message");
    return NULL;
  }
  const Msg *m = &l->checked[idx];
  if (PyTuple_GET_SIZE(vals) != m->nsig) {
    PyErr_SetString(PyExc_ValueError, "pack_send: one value per signal");
    return NULL;
  }
  double v[MAX_SIGS] = {0};
  uint8_t out[MAX_PAYLOAD];
  for (int i = 0; i < m->nsig; i++) v[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(vals, i));
  if (PyErr_Occurred()) return NULL;
  int r = msg_pack(m, counter, v, out);
  if (r < 0) {
    PyErr_Format(PyExc_ValueError, "signal %d outside the DBC range", -1 - r);
    return NULL;
  }
  if (wire_send(&l->w, m->frame_id, out, m->length, NULL) < 0)
    return PyErr_SetFromErrno(PyExc_OSError);
  return PyBytes_FromStringAndSize((const char *)out, m->length);
}

static PyObject *FastLink_remember(FastLink *l, PyObject *args) {
  const char *data;
  Py_ssize_t n;
  if (!PyArg_ParseTuple(args, "y#", &data, &n)) return NULL;
  echo_remember(&l->w, (const uint8_t *)data, (size_t)n);
  Py_RETURN_NONE;
}

static PyObject *FastLink_set_filter_ids(FastLink *l, PyObject *args) {
  PyObject *ids;
  if (!PyArg_ParseTuple(args, "O", &ids)) return NULL;
  PyMem_Free(l->w.filter_ids);
  l->w.filter_ids = NULL;
  l->w.n_filter = 0;
  if (ids == Py_None) Py_RETURN_NONE;
  PyObject *seq = PySequence_Fast(ids, "filter ids must be a sequence");
  if (!seq) return NULL;
  int n = (int)PySequence_Fast_GET_SIZE(seq);
  l->w.filter_ids = PyMem_Calloc((size_t)n + 1, sizeof(uint32_t));
  for (int i = 0; i < n; i++)
    l->w.filter_ids[i] = (uint32_t)PyLong_AsUnsignedLong(PySequence_Fast_GET_ITEM(seq, i));
  l->w.n_filter = n;
  Py_DECREF(seq);
  if (PyErr_Occurred()) return NULL;
  Py_RETURN_NONE;
}

static PyObject *FastLink_reset_checks(FastLink *l, PyObject *Py_UNUSED(ignored)) {
  reset_checks(l);
  Py_RETURN_NONE;
}

/* e2e(): per checked message (OK, REPEATED, OKSOMELOST, WRONGSEQUENCE, WRONGCRC,
 * NONEWDATA, lost) */
static PyObject *FastLink_e2e(FastLink *l, PyObject *Py_UNUSED(ignored)) {
  PyObject *out = PyTuple_New(l->n_checked);
  if (!out) return NULL;
  for (int i = 0; i < l->n_checked; i++) {
    E2ERx *r = &l->e2e[i];
    PyTuple_SET_ITEM(out, i, Py_BuildValue("(LLLLLLL)", r->counts[0], r->counts[1],
                                           r->counts[2], r->counts[3], r->counts[4],
                                           r->counts[5], r->lost));
  }
  return out;
}

static PyObject *FastLink_stats(FastLink *l, PyObject *Py_UNUSED(ignored)) {
  return Py_BuildValue("{s:L,s:L}", "own_echoes", l->w.own_echoes, "bad_frames",
                       l->w.bad_frames);
}

static PyMethodDef FastLink_methods[] = {
    {"recv_checked", (PyCFunction)FastLink_recv_checked, METH_VARARGS,
     "The next frame, the checked messages checked."},
    {"recv_raw", (PyCFunction)FastLink_recv_raw, METH_VARARGS, "The next frame, unchecked."},
    {"send", (PyCFunction)FastLink_send, METH_VARARGS, "Send a frame."},
    {"pack_send", (PyCFunction)FastLink_pack_send, METH_VARARGS, "Pack and send a message."},
    {"remember", (PyCFunction)FastLink_remember, METH_VARARGS, "A datagram sent before."},
    {"set_filter_ids", (PyCFunction)FastLink_set_filter_ids, METH_VARARGS, "Receive filter."},
    {"reset_checks", (PyCFunction)FastLink_reset_checks, METH_NOARGS, "Fresh E2E receivers."},
    {"e2e", (PyCFunction)FastLink_e2e, METH_NOARGS, "The E2E receivers' counts."},
    {"stats", (PyCFunction)FastLink_stats, METH_NOARGS, "Echoes and bad frames dropped."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject FastLinkType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "drive_hil.wire._fastlink.FastLink",
    .tp_basicsize = sizeof(FastLink),
    .tp_dealloc = (destructor)FastLink_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "drive-hil's lean frame link in C, with receive-side checks.",
    .tp_methods = FastLink_methods,
    .tp_init = (initproc)FastLink_init,
    .tp_new = PyType_GenericNew,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "drive_hil.wire._fastlink",
                                    "The compiled frame link.", -1, NULL};

PyMODINIT_FUNC PyInit__fastlink(void) {
  crc_init();
  if (PyType_Ready(&FastLinkType) < 0) return NULL;
  PyObject *m = PyModule_Create(&module);
  if (!m) return NULL;
  Py_INCREF(&FastLinkType);
  if (PyModule_AddObject(m, "FastLink", (PyObject *)&FastLinkType) < 0) {
    Py_DECREF(&FastLinkType);
    Py_DECREF(m);
    return NULL;
  }
  return m;
}
