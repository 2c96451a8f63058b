"""The optional compiled parts: the real-time engine (drive_hil/emulator/_rtengine.c) and
the frame link the controller uses (drive_hil/wire/_fastlink.c).

Everything else is declared in pyproject.toml. The extension is optional: where no C compiler
is found, ``pip install`` still succeeds and drive-hil runs its pure-Python engine (``drive-hil
doctor`` and every report say which engine ran). ``-ffp-contract=off``: no fused multiply-add,
so the compiled plant gives the Python plant's results to the last bit.
"""

from setuptools import Extension, setup

FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=gnu11", "-Wall",
         "-Wno-unused-parameter", "-Wno-unused-function"]


def compiled(name: str, source: str) -> Extension:
    # drive_hil/wire/cwire.h: the wire in C, shared by both extensions
    return Extension(name, sources=[source],
                     include_dirs=["drive_hil/wire", "drive_hil/emulator"],
                     depends=["drive_hil/wire/cwire.h", "drive_hil/emulator/pmsm_plant.h"],
                     extra_compile_args=FLAGS,
                     libraries=["m"], optional=True)


setup(
    ext_modules=[
        compiled("drive_hil.emulator._rtengine", "drive_hil/emulator/_rtengine.c"),
        compiled("drive_hil.wire._fastlink", "drive_hil/wire/_fastlink.c"),
    ]
)
