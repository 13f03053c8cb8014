"""Writing a :class:`~solver.body.Body` back to the TOML schema of ``docs/body.md``.

:func:`body_to_toml` is the inverse of :func:`solver.body.body_from_dict` on
:meth:`~solver.body.Body.to_dict`: loading its text gives an equal body (every name,
radio id, joint, clock group, delay, noise setting and the torso). Floats are written
with ``repr``, which round-trips exactly. Used by the simulator's wearer (the true body
of a simulated session) and by ``uwb-gateway calibrate`` (the calibrated body).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from solver.body import Body
from solver.errors import BodyError


def body_to_toml(body: Body, header: Iterable[str] = ()) -> str:
    """The body as TOML text in the ``docs/body.md`` schema.

    Args:
        body: the body.
        header: comment lines written at the top (without ``#``).
    """
    data = body.to_dict()
    lines = [f"# {h}".rstrip() for h in header]
    for key in ("name", "description", "range_sigma_m"):
        if key in data and (key != "description" or data[key]):
            lines.append(f"{key} = {_value(data[key])}")
    for table in ("anchors", "joints", "agents"):
        for item in data.get(table, []):
            lines += ["", f"[[{table}]]", *_pairs(item)]
    torso = data.get("torso")
    if torso is not None:
        lines += ["", "[torso]", *_pairs({k: v for k, v in torso.items() if k != "cuts"})]
        for cut in torso.get("cuts", []):
            lines += ["", "[[torso.cuts]]", *_pairs(cut)]
    return "\n".join(lines) + "\n"


def write_body(body: Body, path: str | Path, header: Iterable[str] = ()) -> None:
    """Write :func:`body_to_toml` to ``path`` (through a temporary file, so a reader
    never sees half a body).

    Raises:
        BodyError: the file cannot be written (the path and reason named).
    """
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    try:
        tmp.write_text(body_to_toml(body, header), encoding="utf-8")
        tmp.replace(p)
    except OSError as exc:
        raise BodyError(f"{p}: cannot write body file: {exc.strerror or exc}") from exc


def _pairs(item: Mapping[str, Any]) -> list[str]:
    return [f"{k} = {_value(v)}" for k, v in item.items() if v is not None]


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise BodyError(f"{v!r}: a body holds finite numbers only")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a body file")
