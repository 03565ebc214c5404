"""What a command may write, checked before it does any work.

Every command names its inputs and its outputs up front; :func:`check_outputs` refuses, naming
the option and the file, when an output

* is one of the inputs (the same file by resolved path, through a symlink, or a hard link), or
  a folder that holds an input the command would write over;
* is a folder where a file is written, or a file where a folder is;
* already exists and is not a file of the kind the command writes (``owned``: e.g. a checkpoint
  for ``fit --out``), so a mistyped ``--out`` never replaces someone's data.

:class:`RunLock` keeps two runs from writing one output folder at once.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from torch_gpdm.files import process_alive

__all__ = ["Output", "RunLock", "check_outputs", "is_checkpoint_file", "not_binary_output", "same_file"]


@dataclass(frozen=True)
class Output:
    """One thing a command writes.

    Attributes:
        option: how the user named it (``"--out"``), for messages.
        path: the file, or the folder with ``names`` (the files written into it).
        names: files written into the folder ``path``; empty: ``path`` is a file.
        owned: for an existing file output, whether it is one of the command's own kind
            (``None``: any existing file may be replaced).
        kind: what ``owned`` accepts, for messages (``"a checkpoint"``).
        Outputs with ``path=None`` (an option not given) are skipped.
    """

    option: str
    path: Path
    names: Sequence[str] = ()
    owned: Callable[[Path], bool] | None = None
    kind: str = ""

    @property
    def is_folder(self) -> bool:
        return bool(self.names)

    def files(self) -> list[Path]:
        return [self.path / n for n in self.names] if self.is_folder else [self.path]


def same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` are one file: the same resolved path, or the same inode (hard and
    symbolic links)."""
    try:
        if a.resolve() == b.resolve():
            return True
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def not_binary_output(path: Path) -> bool:
    """A file a text output may replace: not a checkpoint and not a C3D file (someone's model or
    data, by its first bytes)."""
    try:
        with open(path, "rb") as stream:
            head = stream.read(512)
    except OSError:
        return False
    return not head.startswith(b"PK\x03\x04") and b"\x00" not in head


def is_checkpoint_file(path: Path) -> bool:
    """A torch checkpoint (a zip archive, as ``torch.save`` writes them)."""
    try:
        with open(path, "rb") as stream:
            return stream.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def _inputs(inputs: Iterable) -> list[Path]:
    return [Path(p) for p in inputs if p is not None and str(p) != ""]


def check_outputs(outputs: Sequence[Output], inputs: Iterable) -> None:
    """``ValueError`` naming the option and file of the first output that would overwrite an
    input, has the wrong type (file / folder), or is an existing file of another kind.

    Args:
        outputs: what the command writes.
        inputs: every file the command reads (``None`` entries are skipped); a folder input
            (a capture session) counts through the files the command writes inside it.
    """
    outputs = [o for o in outputs if o.path is not None]
    sources = _inputs(inputs)
    written: list[tuple[Output, Path]] = []
    for output in outputs:
        for target in output.files():
            for other, earlier in written:
                if same_file(target, earlier):
                    raise ValueError(f"{output.option} {output.path} and {other.option} {other.path} name the same "
                                     f"file {target}; give each output its own name")
            written.append((output, target))
    for output in outputs:
        if output.is_folder:
            if output.path.exists() and not output.path.is_dir():
                raise ValueError(f"{output.option} {output.path} is a file, not a folder; name a folder for the "
                                 "outputs")
        elif output.path.is_dir():
            raise ValueError(f"{output.option} {output.path} is a folder; name the file to write")
        elif output.path.parent.exists() and not output.path.parent.is_dir():
            raise ValueError(f"{output.option} {output.path}: {output.path.parent} is a file, not a folder")
        for target in output.files():
            if output.is_folder and target.is_dir():
                raise ValueError(f"{output.option} {output.path}: {target.name} there is a folder; choose another "
                                 "output folder")
            for source in sources:
                if same_file(target, source):
                    where = "" if target == output.path else f" ({target.name} there)"
                    raise ValueError(f"{output.option} {output.path}{where} is the input {source}; the command "
                                     "never writes over its inputs: choose another output")
        if not output.is_folder and output.owned is not None and output.path.is_file() \
                and not output.owned(output.path):
            raise ValueError(f"{output.option} {output.path} exists and is not {output.kind}; remove it or choose "
                             "another name")


class RunLock:
    """An exclusive ``.lock`` file in an output folder while a command writes it: a second run on
    the same folder stops with a clear error instead of mixing its files with the first's. A
    lock left by a run that no longer exists (killed) is taken over.

    Use as a context manager: ``with RunLock(out, "--out"): ...``.
    """

    def __init__(self, folder: Path, option: str = "--out"):
        self.folder, self.option = Path(folder), option
        self.path = self.folder / ".lock"

    def _holder(self) -> int | None:
        try:
            text = self.path.read_text().strip()
        except OSError:
            return None
        return int(text) if text.isdigit() else None

    def __enter__(self) -> RunLock:
        self.created = not self.folder.exists()  # a run that fails before writing leaves no empty folder
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                handle = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder is not None and holder != os.getpid() and process_alive(holder):
                    raise ValueError(f"{self.option} {self.folder} is being written by another run (process "
                                     f"{holder}); wait for it or choose another folder") from None
                self.path.unlink(missing_ok=True)  # a killed run's lock
                continue
            with os.fdopen(handle, "w") as stream:
                stream.write(str(os.getpid()))
            return self
        raise ValueError(f"{self.option} {self.folder}: cannot take its lock {self.path}")

    def __exit__(self, *exc) -> None:
        if self._holder() == os.getpid():
            self.path.unlink(missing_ok=True)
        if self.created and self.folder.is_dir() and not any(self.folder.iterdir()):
            self.folder.rmdir()
