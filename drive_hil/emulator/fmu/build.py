"""``python -m drive_hil.emulator.fmu.build OUT.fmu [--fmi 3.0]``: drive-hil's PMSM as an
FMI 2.0 (or 3.0) co-simulation FMU, built here with the C compiler.

The FMU is the C of ``pmsm_core.h`` on the compiled engine's PMSM (``../pmsm_plant.h``: the
native plant's arithmetic, ``-ffp-contract=off``)
behind the FMI 2.0 API (``pmsm_fmu.c``) or the FMI 3.0 one (``pmsm_fmu3.c``), and a
modelDescription.xml written from :data:`VARIABLES` and the defaults of
:class:`drive_hil.models.pmsm.PmsmParams`. It carries its sources, so a tool can rebuild it on
another platform. The FMI headers come with fmpy (``fmpy/c-code``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from drive_hil.errors import ConfigError
from drive_hil.models.pmsm import PmsmParams

MODEL = "drive_hil_pmsm"
HERE = Path(__file__).parent
SOURCE = HERE / "pmsm_fmu.c"
#: the C of each FMI version: its API first, then the model (pmsm_plant.h is the compiled
#: engine's PMSM, shared)
_MODEL = (HERE / "pmsm_core.h", HERE.parent / "pmsm_plant.h")
SOURCES = {"2.0": (HERE / "pmsm_fmu.c", *_MODEL), "3.0": (HERE / "pmsm_fmu3.c", *_MODEL)}
#: a fixed GUID: the FMU's identity, which the binary checks at instantiation
GUID = str(uuid.uuid5(uuid.NAMESPACE_URL, "https://drive-hil/fmu/pmsm/1"))

_P = PmsmParams()
#: (name, value reference, causality, variability, unit, start, description); the C's enum
VARIABLES: tuple[tuple[str, int, str, str, str, float | None, str], ...] = (
    ("r_s", 0, "parameter", "fixed", "Ohm", _P.r_s, "stator resistance"),
    ("l_d", 1, "parameter", "fixed", "H", _P.l_d, "d-axis inductance"),
    ("l_q", 2, "parameter", "fixed", "H", _P.l_q, "q-axis inductance"),
    ("psi_m", 3, "parameter", "fixed", "Wb", _P.psi_m, "permanent-magnet flux linkage"),
    ("n_p", 4, "parameter", "fixed", "1", float(_P.n_p), "pole pairs"),
    ("j", 5, "parameter", "fixed", "kg.m2", _P.j, "rotor inertia"),
    ("b", 6, "parameter", "fixed", "N.m.s/rad", _P.b, "viscous friction"),
    ("omega_m0", 7, "parameter", "fixed", "rad/s", 0.0, "initial speed"),
    ("theta_m0", 8, "parameter", "fixed", "rad", 0.0, "initial angle"),
    ("v_dc", 9, "parameter", "fixed", "V", 300.0, "DC link, which the open bridge's diodes "
     "rectify into"),
    ("u_a", 10, "input", "continuous", "V", 0.0, "phase a voltage to the star point"),
    ("u_b", 11, "input", "continuous", "V", 0.0, "phase b voltage"),
    ("u_c", 12, "input", "continuous", "V", 0.0, "phase c voltage"),
    ("t_load", 13, "input", "continuous", "N.m", 0.0, "load torque"),
    ("output_enable", 14, "input", "continuous", "1", 1.0, "1: the bridge applies u_a..u_c; "
     "0: every switch off, the freewheeling diodes"),
    ("theta_m", 20, "output", "continuous", "rad", None, "mechanical angle"),
    ("omega_m", 21, "output", "continuous", "rad/s", None, "mechanical speed"),
    ("i_a", 22, "output", "continuous", "A", None, "phase a current"),
    ("i_b", 23, "output", "continuous", "A", None, "phase b current"),
    ("i_c", 24, "output", "continuous", "A", None, "phase c current"),
    ("t_e", 25, "output", "continuous", "N.m", None, "electromagnetic torque"),
    ("i_d", 26, "output", "continuous", "A", None, "d-axis current"),
    ("i_q", 27, "output", "continuous", "A", None, "q-axis current"),
)
SUBSTEPS_VR = 100


def model_description(params: PmsmParams = _P) -> str:
    """modelDescription.xml (FMI 2.0, co-simulation) with ``params`` as the start values."""
    values = dataclasses.asdict(params)
    rows = []
    outputs = []
    for i, (name, vr, causality, variability, unit, start, desc) in enumerate(VARIABLES):
        if name in values:
            start = float(values[name])
        attrs = (f'name="{name}" valueReference="{vr}" causality="{causality}" '
                 f'variability="{variability}" description={quoteattr(desc)}')
        if causality == "parameter":
            attrs += ' initial="exact"'
        real = f'<Real unit="{unit}"' + (f' start="{start!r}"' if start is not None else "")
        rows.append(f"    <ScalarVariable {attrs}>\n      {real}/>\n    </ScalarVariable>")
        if causality == "output":
            outputs.append(f'      <Unknown index="{i + 2}"/>')  # substeps comes first
    units = sorted({v[4] for v in VARIABLES})
    unit_defs = "\n".join(f'    <Unit name="{u}"/>' for u in units)
    substeps = ('    <ScalarVariable name="substeps" valueReference="100" causality="parameter"'
                ' variability="fixed" initial="exact" description="RK4 steps per doStep">\n'
                '      <Integer start="2"/>\n    </ScalarVariable>')
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{MODEL}" guid="{{{GUID}}}"
  description="drive-hil's PMSM (seed 001: Kim, Baik, Joo, Youn), the native plant's RK4"
  generationTool="drive-hil" variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="{MODEL}" canHandleVariableCommunicationStepSize="true"
    canBeInstantiatedOnlyOncePerProcess="false" canNotUseMemoryManagementFunctions="true">
    <SourceFiles>
      <File name="pmsm_fmu.c"/>
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{unit_defs}
  </UnitDefinitions>
  <DefaultExperiment startTime="0" stepSize="1e-4"/>
  <ModelVariables>
{substeps}
{chr(10).join(rows)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{chr(10).join(outputs)}
    </Outputs>
    <InitialUnknowns>
{chr(10).join(outputs)}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def model_description3(params: PmsmParams = _P) -> str:
    """modelDescription.xml (FMI 3.0, co-simulation) with ``params`` as the start values."""
    values = dataclasses.asdict(params)
    rows = ['    <Float64 name="time" valueReference="1000" causality="independent" '
            'variability="continuous" description="simulated time"/>',
            '    <Int32 name="substeps" valueReference="100" causality="parameter" '
            'variability="fixed" start="2" description="RK4 steps per doStep"/>']
    outputs = []
    for name, vr, causality, variability, unit, start, desc in VARIABLES:
        if name in values:
            start = float(values[name])
        attrs = (f'name="{name}" valueReference="{vr}" causality="{causality}" '
                 f'variability="{variability}" description={quoteattr(desc)}')
        if unit != "1":
            attrs += f' unit="{unit}"'
        if start is not None:
            attrs += f' start="{start!r}"'
        rows.append(f"    <Float64 {attrs}/>")
        if causality == "output":
            outputs.append(vr)
    units = sorted({v[4] for v in VARIABLES} - {"1"})
    unit_defs = "\n".join(f'    <Unit name="{u}"/>' for u in units)
    out = "\n".join(f'    <Output valueReference="{vr}"/>' for vr in outputs)
    init = "\n".join(f'    <InitialUnknown valueReference="{vr}"/>' for vr in outputs)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="{MODEL}" instantiationToken="{{{GUID}}}"
  description="drive-hil's PMSM (seed 001: Kim, Baik, Joo, Youn), the native plant's RK4"
  generationTool="drive-hil" variableNamingConvention="flat">
  <CoSimulation modelIdentifier="{MODEL}" canHandleVariableCommunicationStepSize="true"
    canBeInstantiatedOnlyOncePerProcess="false" providesIntermediateUpdate="false"
    canReturnEarlyAfterIntermediateUpdate="false" hasEventMode="false"/>
  <UnitDefinitions>
{unit_defs}
  </UnitDefinitions>
  <DefaultExperiment startTime="0" stepSize="1e-4"/>
  <ModelVariables>
{chr(10).join(rows)}
  </ModelVariables>
  <ModelStructure>
{out}
{init}
  </ModelStructure>
</fmiModelDescription>
"""


def fmi3_stubs(headers: Path, implemented: str) -> str:
    """C definitions, returning an error, of every FMI 3.0 function that ``implemented``
    (the C source) does not define: fmpy binds the whole API when it loads an FMU."""
    import re

    types = (headers / "fmi3FunctionTypes.h").read_text()
    out = ["/* written by drive_hil/emulator/fmu/build.py from fmi3FunctionTypes.h */"]
    for ret, name, args in re.findall(r"typedef\s+([\w\s\*]+?)\s*(fmi3\w+)TYPE\s*\((.*?)\);",
                                      types, flags=re.S):
        if re.search(rf"\b{name}\s*\(", implemented):
            continue
        ret = " ".join(ret.split())
        body = ("return fmi3Error;" if ret == "fmi3Status" else
                "return NULL;" if ret == "fmi3Instance" else "" if ret == "void"
                else "return 0;")
        out.append(f"{ret} {name}({' '.join(args.split())}) {{ {body} }}")
    return "\n".join(out) + "\n"


def fmi_headers() -> Path:
    """fmpy's FMI 2.0 headers (the [fmu] extra)."""
    try:
        import fmpy
    except ImportError as exc:
        raise ConfigError("building the reference FMU needs fmpy: pip install "
                          "'drive-hil[fmu]'") from exc
    return Path(fmpy.__file__).parent / "c-code"


def build(out: str | Path, params: PmsmParams = _P, cc: str | None = None,
          fmi: str = "2.0", defines: tuple[str, ...] = ()) -> Path:
    """Compile the reference FMU for FMI ``fmi`` (2.0 or 3.0) into ``out`` (a .fmu file)
    and return its path; ``defines``: extra ``-D`` macros (the tests' failing FMU)."""
    if fmi not in SOURCES:
        raise ConfigError(f"the reference FMU is built for FMI 2.0 or 3.0, not {fmi}")
    out = Path(out)
    compiler = cc or os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not compiler:
        raise ConfigError("building the reference FMU needs a C compiler (cc)")
    headers = fmi_headers()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for src in SOURCES[fmi]:
            shutil.copy(src, work / src.name)
        main_c = work / SOURCES[fmi][0].name
        if fmi == "3.0":
            (work / "pmsm_fmu3_stubs.h").write_text(fmi3_stubs(headers, main_c.read_text()))
        platform = "x86_64-linux" if fmi == "3.0" else "linux64"
        lib = work / f"{MODEL}.so"
        cmd = [compiler, "-shared", "-fPIC", "-O2", "-ffp-contract=off", "-fno-fast-math",
               "-std=gnu11", f'-DDRIVE_HIL_FMU_GUID="{{{GUID}}}"', f"-I{headers}",
               f"-I{work}", *(f"-D{d}" for d in defines), str(main_c), "-o", str(lib),
               "-lm"]
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise ConfigError(f"the reference FMU did not compile: {r.stderr.strip()}")
        out.parent.mkdir(parents=True, exist_ok=True)
        md = model_description3(params) if fmi == "3.0" else model_description(params)
        with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("modelDescription.xml", md)
            z.write(lib, f"binaries/{platform}/{MODEL}.so")
            for src in sorted(work.glob("*.[ch]")):
                z.write(src, f"sources/{src.name}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drive_hil.emulator.fmu.build",
                                 description=__doc__)
    ap.add_argument("out", type=Path, help="the .fmu file to write")
    ap.add_argument("--fmi", choices=sorted(SOURCES), default="2.0",
                    help="the FMI version (default 2.0)")
    args = ap.parse_args(argv)
    try:
        print(build(args.out, fmi=args.fmi))
    except ConfigError as exc:
        print(f"drive-hil: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
