"""The suite passes on either engine: where the compiled real-time engine ran the session,
the files that run real time and lockstep across processes run once more on the pure-Python
engine (DRIVE_HIL_ENGINE=python), as a machine without a compiler runs them. It goes after
the other host tests (tests/conftest.py), beside the VM's socketcan suite."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from drive_hil.engine_choice import requested
from drive_hil.host import netns

ROOT = Path(__file__).resolve().parent.parent
#: (tests/test_startup.py is not among them: the start-up handshake comes before the loop
#: an engine runs, in code both engines share)
FILES = ("tests/test_realtime.py", "tests/test_realtime_blame.py", "tests/test_two_process.py",
         "tests/test_run_core.py")


def _compiled_ran() -> bool:
    from drive_hil.emulator import engine

    return requested() != "python" and engine.compiled_module() is not None


@pytest.mark.netns
@pytest.mark.skipif(not netns.available(), reason="no private network namespace")
@pytest.mark.skipif(not _compiled_ran(), reason="this session ran on the Python engine already")
@pytest.mark.timeout(1800)
def test_the_cross_process_files_pass_on_the_python_engine(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs",
                        "--basetemp", str(tmp_path / "pt"), *FILES],
                       env={**os.environ, "DRIVE_HIL_ENGINE": "python"}, cwd=ROOT,
                       capture_output=True, text=True, timeout=1700)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and " failed" not in r.stdout
