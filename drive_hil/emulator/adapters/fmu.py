"""A motor handed over as an FMU (FMI 2.0 or 3.0 co-simulation), behind the PMSM's two-level
bridge, as the emulator node drives it. fmpy (the ``[fmu]`` extra) loads and steps it.
docs/fmu.md.

The FMU holds its own state. The adapter's state is what the FMU's outputs say:
(i_d, i_q, omega_m, theta_m), with the currents in the rotor frame of the machine's pole
pairs. The sensors read the FMU's phase currents, angle and speed as it gives them. One
``doStep`` covers each control period, with the command held.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import math
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drive_hil.config import Scenario
from drive_hil.emulator.inverter import limit_star_voltage
from drive_hil.emulator.plant import pmsm
from drive_hil.errors import ConfigError, PlantError
from drive_hil.models.fmu import BUILTIN, FmuParams
from drive_hil.models.pmsm import ESTIMATE_SETS
from drive_hil.models.transforms import abc_to_dq, inverse_clarke
from drive_hil.units import RPM

#: the units a mapped variable may declare (where it declares one)
UNITS = {"u_a": "V", "u_b": "V", "u_c": "V", "t_load": "N.m", "output_enable": "1",
         "theta_m": "rad", "omega_m": "rad/s", "i_a": "A", "i_b": "A", "i_c": "A",
         "t_e": "N.m"}


def fmpy_module() -> Any:
    try:
        import fmpy
        import fmpy.fmi2
        import fmpy.fmi3
    except ImportError as exc:
        raise ConfigError("motor.kind fmu needs fmpy: pip install 'drive-hil[fmu]'") from exc
    return fmpy


def fmu_path(path: str) -> Path:
    """The .fmu file: as named, or the reference FMU built once into the user's cache."""
    if path != BUILTIN:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"motor.fmu.path: no FMU file {path!r}")
        return p
    from drive_hil.emulator.fmu import build

    source = b"".join(src.read_bytes() for src in build.SOURCES["2.0"])
    source += build.model_description().encode()
    tag = hashlib.sha256(source).hexdigest()[:16]
    cache = Path.home() / ".cache" / "drive-hil" / "fmu"
    out = cache / f"{build.MODEL}-{tag}.fmu"
    if not out.is_file():
        tmp = cache / f".{out.name}.{os.getpid()}.{uuid.uuid4().hex}"  # one per builder
        try:
            build.build(tmp)
            tmp.replace(out)  # atomic: a parallel run sees the whole file or none
        except OSError as exc:  # a read-only home, a full disk
            tmp.unlink(missing_ok=True)
            raise ConfigError(f"motor.fmu.path {BUILTIN}: cannot write the reference FMU "
                              f"into {cache} ({exc.strerror or exc})") from exc
    return out


def check_mapping(md: Any, cfg: FmuParams) -> dict[str, Any]:
    """The mapped variables by role, checked against modelDescription.xml (names,
    causalities, units where given); one line naming the first wrong one."""
    if md.fmiVersion not in ("2.0", "3.0"):
        raise ConfigError(f"motor.fmu.path: FMI {md.fmiVersion} is not supported here "
                          "(FMI 2.0 and 3.0 co-simulation FMUs are)")
    if md.coSimulation is None:
        raise ConfigError("motor.fmu.path: the FMU has no co-simulation interface (model "
                          "exchange only); export it for co-simulation")
    by_name = {v.name: v for v in md.modelVariables}
    roles: dict[str, Any] = {}
    for group, causality in (("inputs", "input"), ("outputs", "output")):
        mapping = getattr(cfg, group)
        for role in mapping.__dataclass_fields__:
            name = getattr(mapping, role)
            if not name and role in ("t_e", "output_enable"):
                continue  # optional roles
            v = by_name.get(name)
            where = f"motor.fmu.{group}.{role}"
            if v is None:
                raise ConfigError(f"{where}: the FMU has no variable {name!r}")
            if v.causality != causality or v.type not in ("Real", "Float64"):
                raise ConfigError(f"{where}: {name!r} is a {v.causality} {v.type}, not a "
                                  f"{causality} Real")
            unit = getattr(v, "unit", None) or (v.declaredType.unit if v.declaredType
                                                else None)
            if unit and unit != UNITS[role]:
                raise ConfigError(f"{where}: {name!r} is in {unit}, not {UNITS[role]}")
            roles[role] = v
    for key in ("initial_speed", "substeps", "dc_link"):
        name = getattr(cfg, key)
        if name and name not in by_name:
            raise ConfigError(f"motor.fmu.{key}: the FMU has no variable {name!r}")
        if name:
            roles[key] = by_name[name]
    if cfg.set_parameters:
        for pname in ("r_s", "l_d", "l_q", "psi_m", "n_p", "j", "b"):
            v = by_name.get(pname)
            if v is not None and v.causality != "parameter":
                raise ConfigError(f"motor.fmu.{pname}: the FMU's {pname!r} is not a parameter")
            if v is not None:
                roles[f"par_{pname}"] = v
    return roles


def preflight_start(sc: Scenario) -> None:
    """Before any node starts: the FMU loads, starts with the scenario's parameters, and
    its mapping holds (one line where it does not)."""
    FmuAdapter(sc).close()


def variables(sc: Scenario) -> list[dict[str, Any]]:
    """The FMU's variables, as modelDescription.xml declares them (the datasheet's list)."""
    fmpy = fmpy_module()
    md = _model_description(fmpy, fmu_path(sc.plant_params().path))
    return [{"name": v.name, "causality": v.causality, "type": v.type,
             "unit": getattr(v, "unit", None) or "", "description": v.description or ""}
            for v in md.modelVariables]


def _model_description(fmpy: Any, path: Path) -> Any:
    try:
        return fmpy.read_model_description(str(path))
    except Exception as exc:  # fmpy raises plain exceptions for a bad file
        why = " ".join(str(exc).split())  # one line, whatever fmpy's message
        raise ConfigError(f"motor.fmu.path: {path} is not a readable FMU ({why})") from exc


class FmuAdapter:
    """An FMU plant behind the PMSM's two-level bridge: commands become a stationary-frame
    voltage vector limited to v_dc / sqrt(3), given to the FMU as star phase voltages. Outputs
    off is the FMU's own open bridge where it has an enable input (``inputs.output_enable``,
    ``plant.safe_state = "open"``), else the zero voltage vector (``"short"``)."""

    trace_names: tuple[str, ...] = ("t", *pmsm.STATE_NAMES, "t_e", "t_load", "u_d", "u_q",
                                    "i_a", "i_b", "i_c")
    estimate_sets = ESTIMATE_SETS

    def __init__(self, sc: Scenario) -> None:
        fmpy = fmpy_module()
        self.sc = sc
        self.cfg: FmuParams = sc.plant_params()
        self.params = self.cfg.machine
        self.v_dc = sc.plant.v_dc
        self.peak = [0.0, 0.0]
        path = fmu_path(self.cfg.path)
        md = _model_description(fmpy, path)
        self.roles = check_mapping(md, self.cfg)
        try:  # fmpy raises plain exceptions for an FMU that does not load or start
            self._dir = tempfile.mkdtemp(prefix="drive-hil-fmu-")
            atexit.register(shutil.rmtree, self._dir, True)
            fmpy.extract(str(path), self._dir)
            r = self.roles
            if md.fmiVersion == "3.0":
                f = fmpy.fmi3.FMU3Slave(guid=md.guid, unzipDirectory=self._dir,
                                        modelIdentifier=md.coSimulation.modelIdentifier,
                                        instanceName="drive-hil")
                f.instantiate()
                f.enterInitializationMode(startTime=0.0)
                self._set, self._get, set_int = f.setFloat64, f.getFloat64, f.setInt32
            else:
                f = fmpy.fmi2.FMU2Slave(guid=md.guid, unzipDirectory=self._dir,
                                        modelIdentifier=md.coSimulation.modelIdentifier,
                                        instanceName="drive-hil")
                f.instantiate()
                f.setupExperiment(startTime=0.0)
                f.enterInitializationMode()
                self._set, self._get, set_int = f.setReal, f.getReal, f.setInteger
            self.fmu = f
            for key, v in r.items():
                if key.startswith("par_"):
                    self._set([v.valueReference], [float(getattr(self.params, key[4:]))])
            if "initial_speed" in r:
                self._set([r["initial_speed"].valueReference],
                          [sc.plant.initial_speed_rpm * RPM])
            if "substeps" in r:
                set_int([r["substeps"].valueReference], [sc.plant.substeps])
            if "dc_link" in r:
                self._set([r["dc_link"].valueReference], [sc.plant.v_dc])
            f.exitInitializationMode()
        except Exception as exc:
            why = " ".join(str(exc).split())
            raise ConfigError(f"motor.fmu.path: {path}: the FMU did not start ({why})") from exc
        self._in = [r[k].valueReference for k in ("u_a", "u_b", "u_c", "t_load")]
        self._enable = r["output_enable"].valueReference if "output_enable" in r else None
        if self._enable is not None:
            self._in.append(self._enable)
        self._out = [r[k].valueReference for k in ("theta_m", "omega_m", "i_a", "i_b", "i_c")]
        self._te = r["t_e"].valueReference if "t_e" in r else None
        self._t = 0.0
        self._read()

    def _read(self) -> tuple[float, ...]:
        th, w, ia, ib, ic = self._get(self._out)
        self._i_abc = (ia, ib, ic)
        self._t_e = self._get([self._te])[0] if self._te is not None else None
        i_d, i_q = abc_to_dq(ia, ib, ic, self.params.n_p * th)
        self._x = (i_d, i_q, w, th)
        return self._x

    def initial(self) -> tuple[float, ...]:
        return self._x

    def close(self) -> None:
        """Terminate and free the FMU instance."""
        with contextlib.suppress(Exception):
            self.fmu.terminate()
            self.fmu.freeInstance()

    def stepper(self) -> Callable[..., Any]:
        dt, f, inputs, peak = self.sc.run.control_period_s, self.fmu, self._in, self.peak
        put, with_enable = self._set, self._enable is not None

        def step(x: tuple[float, ...], u: tuple[float, ...]) -> tuple[float, ...]:
            # u: three phase voltages, u_alpha, u_beta, the enable, the load torque
            try:
                put(inputs, [u[0], u[1], u[2], u[6], u[5]] if with_enable
                    else [u[0], u[1], u[2], u[6]])
                # fmpy raises on an error status; FMI 3.0 also says whether the FMU must stop
                done = f.doStep(currentCommunicationPoint=self._t, communicationStepSize=dt)
            except Exception as exc:  # fmpy's FMICallException: the FMU's own failure
                raise PlantError(f"the FMU's doStep at {self._t:g} s failed: {exc}") from exc
            if isinstance(done, tuple) and done[1]:
                raise PlantError(f"the FMU asked to terminate at {self._t:g} s")
            self._t += dt
            y = self._read()
            # an FMU shows its state at the communication points only: the trips see those
            peak[0] = max(abs(v) for v in self._i_abc)
            peak[1] = abs(y[2])
            return y

        return step

    def angle_speed(self, x: tuple[float, ...]) -> tuple[float, float]:
        return x[pmsm.THETA_M], x[pmsm.OMEGA_M]

    def phase_currents(self, x: tuple[float, ...]) -> tuple[float, float, float]:
        return self._i_abc  # as the FMU gives them (x is the latest state)

    def command(self, u_a: float, u_b: float, u_c: float) -> tuple[tuple[float, ...], bool]:
        ua, ub, sat = limit_star_voltage(u_a, u_b, u_c, self.v_dc)
        # unlimited, the FMU takes the command itself (its own Clarke sees what the native
        # plant's does); limited, the star voltages of the limited vector
        phases = inverse_clarke(ua, ub) if sat else (u_a, u_b, u_c)
        return (*phases, ua, ub, 1.0), sat

    def outputs_off(self) -> tuple[float, ...]:
        # open: the FMU's own bridge, all switches off (its enable input); short: the zero
        # voltage vector with the bridge switching
        off = self._enable is not None and self.sc.plant.safe_state == "open"
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0 if off else 1.0)

    def full_input(self, u: tuple[float, ...], t_load: float) -> tuple[float, ...]:
        return (*u, t_load)

    def trace_row(self, t: float, x: tuple[float, ...], u: tuple[float, ...],
                  t_load: float) -> tuple[float, ...]:
        th = self.params.n_p * x[pmsm.THETA_M]
        c, s = math.cos(th), math.sin(th)
        t_e = self._t_e if self._t_e is not None else pmsm.torque(x[0], x[1], self.params)
        return (t, *x, t_e, t_load, u[3] * c + u[4] * s, -u[3] * s + u[4] * c, *self._i_abc)

    def open_phase(self, x: tuple[float, ...], phase: str) -> tuple[float, ...]:
        raise ConfigError("open_phase: an FMU plant's windings are its own")  # refused earlier

    def drift(self, parameter: str, factor: float) -> None:
        raise ConfigError("parameter_drift: an FMU's parameters are fixed")  # refused earlier
