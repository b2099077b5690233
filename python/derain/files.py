"""Files written whole or not at all: through a temporary file beside the target and a rename.

A reader (a resumed run, `derain data inspect`, the server loading a model) never sees half a
checkpoint, frame or report, whatever interrupts the writer. Every writer of the package goes
through :func:`atomic_write`, so each file also gets the permissions a plain ``open`` would give
(``mkstemp``'s own are private to the writer, which made shared recordings and runs unreadable to
the rest of a team).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path


def atomic_write(path: str | os.PathLike[str], write: Callable[[str], None]) -> Path:
    """Writes ``path`` by ``write(tmp)`` into a temporary file in the same folder, then renames it
    over ``path``; on any error the temporary file is removed and ``path`` is left as it was.

    The temporary name keeps the target's suffix (``.x.png`` → ``.x.png.<random>.tmp.png``) for
    writers that choose the format by it (matplotlib)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = os.fspath(path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp{path.suffix}")
    # created as open() creates files (0o666 less the umask), never over an existing one
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def check_out_folder(path: str | os.PathLike[str], flag: str = "--out", noun: str = "folder") -> None:
    """Refuses an output folder that is a file, or lies under one, with the option named, before
    any work is done: ``mkdir`` says only ``File exists`` or ``Not a directory``, and only once the
    results are written. ``noun`` says what the folder is for ("run folder", "report folder")."""
    path = Path(path)
    for folder in (path, *path.parents):  # "." and "/" always exist
        if folder.exists():
            if not folder.is_dir():
                what = "is a file" if folder == path else f"lies under the file {folder}"
                raise ValueError(f"{flag} {path}: {what}, not a {noun}")
            return
