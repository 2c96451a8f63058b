"""The optional compiled real-time engine (drive_hil/emulator/_rtengine.c).

Everything else is declared in pyproject.toml. The extension is optional: where no C compiler
is found, ``pip install`` still succeeds and drive-hil runs its pure-Python engine (``drive-hil
doctor`` and every report say which engine ran). ``-ffp-contract=off``: no fused multiply-add,
so the compiled plant gives the Python plant's results to the last bit.
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "drive_hil.emulator._rtengine",
            sources=["drive_hil/emulator/_rtengine.c"],
            extra_compile_args=["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=gnu11",
                                "-Wall", "-Wno-unused-parameter"],
            libraries=["m"],
            optional=True,
        )
    ]
)
