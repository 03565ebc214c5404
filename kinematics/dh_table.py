"""DH tables as CSV: one row per DH row (a link's rows together), the table robotics papers print."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import torch

from capture.files import atomic_write, text_stream

from .dh import DHJoint, KinematicTree, Link
from .transforms import angle_scale

__all__ = ["read_dh_csv", "write_dh_csv"]

_CSV_COLUMNS = ["link", "parent", "name", "type", "convention", "theta", "d", "a", "alpha", "lower", "upper"]


def read_dh_csv(path, *, angle_unit: str = "deg", name: str | None = None,
                dtype: torch.dtype = torch.float64) -> KinematicTree:
    """A tree from a DH table: one row per DH row, columns ``name`` (required), ``type``,
    ``convention``, ``theta``, ``d``, ``a``, ``alpha``, ``lower``, ``upper`` (angles in
    ``angle_unit``; empty = default) and optionally ``link`` and ``parent`` (rows of one link
    are consecutive; without a ``link`` column the table is one serial chain)."""
    path = Path(path)
    scale = angle_scale(angle_unit, str(path))
    with text_stream(path) as stream:
        reader = csv.DictReader(stream)
        header = [h.strip() for h in (reader.fieldnames or [])]
        if "name" not in header:
            raise ValueError(f"{path}: a DH table needs a 'name' column (columns: {', '.join(header)})")
        unknown = [h for h in header if h not in _CSV_COLUMNS]
        if unknown:
            raise ValueError(f"{path}: unknown column(s) {', '.join(unknown)} (allowed: {', '.join(_CSV_COLUMNS)})")
        rows = [{k.strip(): (v or "").strip() for k, v in row.items() if k is not None} for row in reader]
    if not rows:
        raise ValueError(f"{path}: the DH table has no rows")
    chain_name = name or path.stem
    links: list[dict] = []
    for lineno, row in enumerate(rows, start=2):
        def number(key, default, unit=1.0, row=row, lineno=lineno):
            text = row.get(key, "")
            if text == "":
                return default
            try:
                return float(text) * unit
            except ValueError:
                raise ValueError(f"{path}:{lineno}: column {key!r} is not a number: {text!r}") from None
        kind = row.get("type") or "revolute"
        unit = scale if kind == "revolute" else 1.0
        joint = DHJoint(row["name"], kind, number("theta", 0.0, scale), number("d", 0.0), number("a", 0.0),
                        number("alpha", 0.0, scale), number("lower", -math.inf, unit), number("upper", math.inf, unit),
                        row.get("convention") or "standard")
        link = row.get("link") or chain_name
        if not links or links[-1]["name"] != link:
            if any(entry["name"] == link for entry in links):
                raise ValueError(f"{path}:{lineno}: rows of link {link!r} are not consecutive")
            links.append({"name": link, "parent": row.get("parent") or None, "joints": []})
        links[-1]["joints"].append(joint)
    built = [Link(entry["name"], entry["joints"], entry["parent"], points={f"{entry['name']}_tip": (0.0, 0.0, 0.0)})
             for entry in links]
    return KinematicTree(built, name=chain_name, dtype=dtype)


def write_dh_csv(tree: KinematicTree, path, *, angle_unit: str = "deg") -> Path:
    """Write the DH rows of ``tree`` as a CSV table (see :func:`read_dh_csv`). Link origins,
    points and segments do not fit a DH table: a tree with origins is a ``ValueError``."""
    scale = 1.0 / angle_scale(angle_unit, str(path))
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(_CSV_COLUMNS)
    for link in tree.links():
        if link.has_origin:
            raise ValueError(f"{tree.name}: link {link.name!r} has an origin transform, which a DH table cannot "
                             "hold; save the skeleton as TOML or JSON")
        if link.parent_frame is not None:
            raise ValueError(f"{tree.name}: link {link.name!r} hangs from a middle frame; save it as TOML or JSON")
        for j in link.joints:
            unit = scale if j.type == "revolute" else 1.0
            lim = [repr(v * unit) if math.isfinite(v) and j.type != "fixed" else "" for v in (j.lower, j.upper)]
            writer.writerow([link.name, link.parent or "", j.name, j.type, j.convention, repr(j.theta * scale),
                             repr(j.d), repr(j.a), repr(j.alpha * scale)] + lim)
    text = buffer.getvalue()
    return atomic_write(Path(path), lambda stream: stream.write(text), binary=False)
