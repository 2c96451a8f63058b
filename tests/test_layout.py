"""The DBC compiled to plain data: the shipped file is current, the hash decides, and an
edited DBC is compiled afresh."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from drive_hil.wire import layout
from drive_hil.wire.protocol import Protocol, default_dbc_path

ROOT = Path(__file__).resolve().parent.parent


def test_the_shipped_compiled_layouts_are_those_of_the_shipped_dbcs() -> None:
    """Fails while dbc_compiled.json is stale (python -m drive_hil.wire.layout --write)."""
    expected = layout.render(layout.shipped_layouts(default_dbc_path().parent))
    assert layout.COMPILED.read_text(encoding="utf-8") == expected


def test_an_edited_dbc_is_compiled_from_its_own_bytes(tmp_path: Path) -> None:
    text = default_dbc_path().read_text()
    old = ' SG_ Current_a : 16|16@1- (0.002,0) [-65.536|65.534] "A" CTRL'
    assert old in text
    edited = tmp_path / "edited.dbc"
    edited.write_text(text.replace(old, old.replace("(0.002,0)", "(0.004,0)")
                                          .replace("[-65.536|65.534]", "[-131.072|131.068]")))
    assert Protocol(dbc=edited).currents.signal("Current_a")["scale"] == 0.004
    assert Protocol().currents.signal("Current_a")["scale"] == 0.002


def test_a_node_process_loads_the_contract_without_cantools_or_python_can() -> None:
    code = ("import sys; from drive_hil.wire.protocol import Protocol; Protocol(0); "
            "Protocol(0, frame_format='fd'); "
            "print(sorted(m for m in ('cantools', 'can') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120, check=True).stdout
    assert out.strip() == "[]"
