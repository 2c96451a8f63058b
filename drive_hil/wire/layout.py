"""The DBC compiled to plain data: what the codecs of :mod:`drive_hil.wire.protocol` are
built from.

cantools reads the DBC (:func:`compile_dbc`). For the DBCs shipped with drive-hil the result
is also kept in ``dbc_compiled.json`` beside this module, under the SHA-256 of the DBC's
bytes, so that a node process starts without importing cantools and python-can (about a
tenth of a second on a quiet host, and most of a minute in an emulated VM). Any other DBC,
or a shipped one that was edited, is compiled by cantools when loaded: the hash decides,
never the file name. ``python -m drive_hil.wire.layout --write`` regenerates the file; a test
fails while it is stale.
"""

from __future__ import annotations

import hashlib
import json
import sys
from functools import cache
from pathlib import Path
from typing import Any, TypedDict, cast

from drive_hil.errors import ConfigError

__all__ = ["DbcLayout", "MessageLayout", "SignalLayout", "compile_dbc", "load_layout"]

#: the version of the layout's shape; a compiled file of another version is not used
FORMAT = 1
COMPILED = Path(__file__).with_name("dbc_compiled.json")
#: the shipped DBCs, by the file names of drive_hil/data/dbc
SHIPPED = ("drive.dbc", "drive_fd.dbc")


class SignalLayout(TypedDict):
    name: str
    start: int
    length: int
    little_endian: bool
    signed: bool
    is_float: bool
    scale: float
    offset: float
    minimum: float | None
    maximum: float | None
    unit: str
    #: the value table, name -> raw value (``VAL_``)
    choices: dict[str, int]
    is_multiplexer: bool
    #: the multiplexer values this signal is sent in; None for a signal in every frame
    multiplexer_ids: list[int] | None


class MessageLayout(TypedDict):
    name: str
    frame_id: int
    extended: bool
    length: int
    #: GenMsgCycleTimeUs where set, else GenMsgCycleTime; None for neither
    cycle_time_s: float | None
    multiplexed: bool
    signals: list[SignalLayout]


class DbcLayout(TypedDict):
    format: int
    sha256: str
    messages: list[MessageLayout]


def _cycle_time_s(message: Any) -> float | None:
    attrs = message.dbc.attributes if message.dbc is not None else {}
    us = attrs.get("GenMsgCycleTimeUs")
    if us is not None and us.value:
        return float(us.value) * 1e-6
    if message.cycle_time:
        return float(message.cycle_time) * 1e-3
    return None


def _number(v: Any) -> float | None:
    """A DBC range bound as cantools reads it (an int stays an int: reports show it so)."""
    return None if v is None else v if isinstance(v, int | float) else float(v)


def compile_dbc(data: bytes, source: str = "DBC") -> DbcLayout:
    """Read a DBC's bytes with cantools (strict) into a :class:`DbcLayout`."""
    import cantools  # only here: a node with a compiled layout never imports it

    try:
        db = cantools.database.load_string(data.decode("utf-8", errors="replace"),
                                           strict=True)
    except Exception as exc:  # cantools raises several types for a bad file
        raise ConfigError(f"cannot load DBC {source}: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise ConfigError(f"{source} is not a CAN database")
    messages: list[MessageLayout] = []
    for m in db.messages:
        signals: list[SignalLayout] = [{
            "name": s.name, "start": int(s.start), "length": int(s.length),
            "little_endian": s.byte_order == "little_endian", "signed": bool(s.is_signed),
            "is_float": bool(s.is_float), "scale": float(s.scale), "offset": float(s.offset),
            "minimum": _number(s.minimum), "maximum": _number(s.maximum),
            "unit": s.unit or "",
            "choices": {str(name): int(value) for value, name in (s.choices or {}).items()},
            "is_multiplexer": bool(s.is_multiplexer),
            "multiplexer_ids": (sorted(int(i) for i in s.multiplexer_ids)
                                if s.multiplexer_ids else None),
        } for s in m.signals]
        messages.append({
            "name": m.name, "frame_id": int(m.frame_id), "extended": bool(m.is_extended_frame),
            "length": int(m.length), "cycle_time_s": _cycle_time_s(m),
            "multiplexed": bool(m.is_multiplexed()), "signals": signals,
        })
    return {"format": FORMAT, "sha256": hashlib.sha256(data).hexdigest(), "messages": messages}


@cache
def _compiled() -> dict[str, DbcLayout]:
    """The shipped layouts by SHA-256; none when the file is missing or of another format."""
    try:
        doc = json.loads(COMPILED.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        return {}
    return {lay["sha256"]: cast(DbcLayout, lay) for lay in doc.get("layouts", {}).values()
            if isinstance(lay, dict) and lay.get("format") == FORMAT}


@cache
def _load(data: bytes, source: str) -> DbcLayout:
    found = _compiled().get(hashlib.sha256(data).hexdigest())
    return found if found is not None else compile_dbc(data, source)


def load_layout(path: Path) -> DbcLayout:
    """The layout of the DBC at ``path``: the shipped compiled one where the bytes match,
    else compiled by cantools now."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"DBC file not found: {path}" if not path.exists()
                          else f"cannot read DBC {path}: {exc}") from exc
    return _load(data, str(path))


def shipped_layouts(dbc_dir: Path) -> dict[str, Any]:
    """What ``dbc_compiled.json`` holds for the DBCs in ``dbc_dir`` (compiled now)."""
    return {"format": FORMAT,
            "layouts": {name: compile_dbc((dbc_dir / name).read_bytes(), name)
                        for name in SHIPPED}}


def render(doc: dict[str, Any]) -> str:
    return json.dumps(doc, indent=1, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``--write``: regenerate dbc_compiled.json; ``--check``: exit 1 where it is stale."""
    import importlib.resources

    args = sys.argv[1:] if argv is None else argv
    dbc_dir = Path(str(importlib.resources.files("drive_hil") / "data" / "dbc"))
    text = render(shipped_layouts(dbc_dir))
    if args == ["--write"]:
        COMPILED.write_text(text, encoding="utf-8")
        return 0
    if args == ["--check"]:
        current = COMPILED.read_text(encoding="utf-8") if COMPILED.exists() else ""
        if current != text:
            print(f"{COMPILED} is stale: run python -m drive_hil.wire.layout --write",
                  file=sys.stderr)
            return 1
        return 0
    print("usage: python -m drive_hil.wire.layout --write | --check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
