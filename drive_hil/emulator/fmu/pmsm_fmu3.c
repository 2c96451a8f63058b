/* drive-hil's PMSM as an FMI 3.0 co-simulation FMU (the model: pmsm_core.h, as the FMI 2.0
 * FMU's). The functions it does not offer return fmi3Error: pmsm_fmu3_stubs.h, which
 * drive_hil/emulator/fmu/build.py writes from the FMI 3.0 headers. */
#include "fmi3Functions.h"
#include "pmsm_core.h"

const char *fmi3GetVersion(void) { return fmi3Version; }
fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean on, size_t n,
                               const fmi3String cats[]) { return fmi3OK; }

fmi3Instance fmi3InstantiateCoSimulation(
    fmi3String name, fmi3String token, fmi3String resources, fmi3Boolean visible,
    fmi3Boolean logging, fmi3Boolean event_mode, fmi3Boolean early_return,
    const fmi3ValueReference required[], size_t n_required, fmi3InstanceEnvironment env,
    fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback update) {
  if (!token || strcmp(token, DRIVE_HIL_FMU_GUID) != 0) return NULL;
  if (event_mode || early_return) return NULL; /* neither is offered */
  Model *m = calloc(1, sizeof *m);
  if (!m) return NULL;
  defaults(m);
  return m;
}

void fmi3FreeInstance(fmi3Instance c) { free(c); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean tol_defined,
                                       fmi3Float64 tol, fmi3Float64 t0,
                                       fmi3Boolean stop_defined, fmi3Float64 stop) {
  ((Model *)c)->time = t0;
  return fmi3OK;
}
fmi3Status fmi3ExitInitializationMode(fmi3Instance c) {
  start((Model *)c);
  return fmi3OK;
}
fmi3Status fmi3EnterStepMode(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3Terminate(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3Reset(fmi3Instance c) {
  defaults((Model *)c);
  return fmi3OK;
}

fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                          fmi3Float64 value[], size_t n_values) {
  Model *m = c;
  if (n_values < n) return fmi3Error;
  for (size_t i = 0; i < n; i++) {
    if (vr[i] >= N_REAL) return fmi3Error;
    value[i] = m->r[vr[i]];
  }
  return fmi3OK;
}
fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                          const fmi3Float64 value[], size_t n_values) {
  Model *m = c;
  if (n_values < n) return fmi3Error;
  for (size_t i = 0; i < n; i++) {
    if (vr[i] >= VR_THETA_M) return fmi3Error; /* outputs are not set */
    m->r[vr[i]] = value[i];
  }
  return fmi3OK;
}
fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                        fmi3Int32 value[], size_t n_values) {
  for (size_t i = 0; i < n; i++) {
    if (vr[i] != VR_SUBSTEPS || i >= n_values) return fmi3Error;
    value[i] = ((Model *)c)->substeps;
  }
  return fmi3OK;
}
fmi3Status fmi3SetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                        const fmi3Int32 value[], size_t n_values) {
  for (size_t i = 0; i < n; i++) {
    if (vr[i] != VR_SUBSTEPS || i >= n_values || value[i] < 1) return fmi3Error;
    ((Model *)c)->substeps = value[i];
  }
  return fmi3OK;
}

fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 t, fmi3Float64 h, fmi3Boolean no_prior,
                      fmi3Boolean *event_needed, fmi3Boolean *terminate,
                      fmi3Boolean *early_return, fmi3Float64 *last_time) {
  Model *m = c;
  if (!(h > 0.0)) return fmi3Error;
  advance(m, h);
  m->time = t + h;
  outputs(m);
  *event_needed = fmi3False;
  *terminate = fmi3False;
  *early_return = fmi3False;
  *last_time = m->time;
  return fmi3OK;
}

#include "pmsm_fmu3_stubs.h"
