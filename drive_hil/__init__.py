"""drive-hil: hardware-in-the-loop electric-drive emulator over CAN.

Layers, imports going down only (docs/architecture.md):

- the wire contract, :mod:`drive_hil.wire` (DBC codecs, E2E, buses, frame links, transforms),
  with the neutral motor models both peers may share (:mod:`drive_hil.models`), the settings
  schema (:mod:`drive_hil.config`), fault kinds (:mod:`drive_hil.faults`) and timing;
- the nodes, :mod:`drive_hil.emulator` and :mod:`drive_hil.controller` (the repository's
  top-level `emulator/` and `controller/` link to them);
- orchestration: the motor registry (:mod:`drive_hil.motors`), scenarios, runner, report,
  plots, sweep and the command line; machine set-up (:mod:`drive_hil.host`) and offline
  analysis (:mod:`drive_hil.analysis`) beside it.
"""

__version__ = "0.1.0"
