"""CMU motion capture: ASF skeleton degrees of freedom and AMC joint-angle files."""

from __future__ import annotations

import logging
import re

import numpy as np

from .motion import MotionData
from .paths import existing_file, read_text

logger = logging.getLogger(__name__)

CMU_FRAME_RATE = 120.0  # Hz; the CMU database records at 120 fps (the AMC file does not say)


def read_asf_dofs(path) -> dict[str, list[str]]:
    """Degrees of freedom per bone from an ASF skeleton, in ``:bonedata`` order.

    Returns:
        ``{"root": ["tx", "ty", "tz", "rx", "ry", "rz"], "lfemur": ["rx", "ry", "rz"], ...}``;
        bones without a ``dof`` line (e.g. ``lhipjoint``) map to ``[]``.
    """
    path = existing_file(path)
    text = read_text(path)
    root = re.search(r"^\s*:root\b(.*?)^\s*:", text, re.DOTALL | re.MULTILINE)
    order = re.search(r"^\s*order\s+([^\n]+)", root.group(1), re.MULTILINE) if root else None
    dofs = {"root": [t.lower() for t in order.group(1).split()] if order else []}
    bonedata = re.search(r"^\s*:bonedata\b(.*?)(^\s*:|\Z)", text, re.DOTALL | re.MULTILINE)
    if bonedata is None:
        raise ValueError(f"{path}: no :bonedata section; is this an ASF skeleton?")
    for block in re.findall(r"^\s*begin\b(.*?)^\s*end\b", bonedata.group(1), re.DOTALL | re.MULTILINE):
        name = re.search(r"^\s*name\s+(\S+)", block, re.MULTILINE)
        if name is None:
            raise ValueError(f"{path}: a :bonedata block has no name")
        dof = re.search(r"^\s*dof\s+([^\n]+)", block, re.MULTILINE)
        dofs[name.group(1)] = dof.group(1).split() if dof else []
    return dofs


def load_amc(path, asf=None, *, frame_rate: float = CMU_FRAME_RATE) -> MotionData:
    """Parse a CMU AMC motion file (joint angles per frame).

    Args:
        path: the ``.amc`` file (``:FULLY-SPECIFIED``, ``:DEGREES`` header, then ``<frame number>``
            lines each followed by ``<bone> <values...>`` lines).
        asf: optional ``.asf`` skeleton; its ``dof`` lines name the channels (``root_tx``,
            ``lfemur_rx``, ...). Without it channels are ``<bone>_0 .. <bone>_k``.
        frame_rate: Hz; CMU captures at 120.
    Returns:
        MotionData, channels in the bone order of the first frame. Frame numbers in the file are
        1-based; ``frame_index`` is 0-based. A jump in the numbering starts a new sequence.
    """
    path = existing_file(path)
    numbers: list[int] = []
    frames: list[dict[str, list[float]]] = []
    units = "deg"
    for lineno, raw in enumerate(read_text(path).splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith(":"):
            units = "rad" if line.upper().startswith(":RADIANS") else units
            continue
        parts = line.split()
        if len(parts) == 1 and parts[0].isdigit():
            numbers.append(int(parts[0]))
            frames.append({})
            continue
        if not frames:
            raise ValueError(f"{path}: line {lineno}: bone data before the first frame number")
        try:
            frames[-1][parts[0]] = [float(v) for v in parts[1:]]
        except ValueError:
            raise ValueError(f"{path}: line {lineno}: non-numeric value in {line!r}") from None
    if not frames:
        raise ValueError(f"{path}: no frames found; is this an AMC file?")

    bones = list(frames[0])
    widths = [len(frames[0][b]) for b in bones]
    rows = np.empty((len(frames), sum(widths)))
    for k, (num, fr) in enumerate(zip(numbers, frames)):
        if list(fr) != bones or [len(fr[b]) for b in bones] != widths:
            raise ValueError(
                f"{path}: frame {num} has bones/values {[(b, len(v)) for b, v in fr.items()]}, "
                f"unlike the first frame {list(zip(bones, widths))}"
            )
        rows[k] = [v for b in bones for v in fr[b]]
    channels = _amc_channels(bones, widths, read_asf_dofs(asf) if asf is not None else None, path)

    fidx = np.asarray(numbers, dtype=np.int64) - 1
    breaks = np.flatnonzero(np.diff(fidx) != 1) + 1
    if breaks.size:
        logger.warning("%s: frame numbering jumps at %d place(s); split into sequences",
                       path, breaks.size)
    bounds = [0, *breaks.tolist(), len(fidx)]
    return MotionData(
        sequences=[rows[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
        channels=channels,
        source=str(path),
        frame_rate=frame_rate,
        frame_index=[fidx[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
        meta={"bones": bones, "angle_units": units, "asf": None if asf is None else str(asf)},
    )


def _amc_channels(bones, widths, dofs, path) -> list[str]:
    if dofs is None:
        return [f"{b}_{k}" for b, w in zip(bones, widths) for k in range(w)]
    names = []
    for b, w in zip(bones, widths):
        if b not in dofs:
            raise ValueError(f"{path}: bone {b!r} is not in the ASF skeleton")
        if len(dofs[b]) != w:
            raise ValueError(
                f"{path}: bone {b!r} has {w} values per frame but the ASF gives dof {dofs[b]}"
            )
        names += [f"{b}_{d}" for d in dofs[b]]
    return names
