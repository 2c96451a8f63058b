"""FMU plants: a motor model handed over as a Functional Mock-up Unit (FMI 2.0 or
3.0 co-simulation), stepped through fmpy (the optional extra ``[fmu]``); and drive-hil's own
PMSM as a reference FMU (:mod:`drive_hil.emulator.fmu.build`). docs/fmu.md."""
