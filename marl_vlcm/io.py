"""Small I/O helpers shared by jobs: atomic writes so that a killed job never leaves half a file, stale
temp files of killed writers removed, a full disk reported with the path it was writing, and JSON and
safetensors files read so that a damaged one is named."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

_TEMP = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)(?P<pid>\d+)(?:\.[^.]*)?$")


def temp_path(path: Path) -> Path:
    """The temporary sibling that :func:`atomic_path` writes before renaming it onto ``path``."""
    return path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")


def no_space(path: str | os.PathLike, exc: BaseException) -> OSError:
    """An ``OSError(ENOSPC)`` that names ``path`` (torch's and other writers' messages name neither)."""
    return OSError(errno.ENOSPC, f"no space left on device while writing {path} ({exc}); free some space "
                                 "and rerun: the previous file, if any, is intact")


def is_no_space(exc: BaseException) -> bool:
    """Whether ``exc`` is a full disk (``ENOSPC``/``EDQUOT``, or a C++ writer's stream error saying so)."""
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(exc).lower()
    return "no space left" in text or "os error 28" in text


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.
    Temp files that killed writers left for ``path`` are removed first; a full disk raises an
    ``OSError(ENOSPC)`` naming ``path``."""
    path = Path(path)
    remove_stale_temps(path.parent, path.name)
    tmp = temp_path(path)
    try:
        try:
            yield tmp
            os.replace(tmp, path)
        except Exception as exc:
            if is_no_space(exc):
                raise no_space(path, exc) from exc
            raise
    finally:
        tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(directory: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Delete the temp files (and temp directories) that :func:`atomic_path` and ``save_critic`` name
    ``.<name>.tmp<pid>...`` / ``.<name>.old<pid>`` in ``directory``, for target ``name`` (``None``: any),
    whose writing process is gone. Returns what was removed."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    removed = []
    for entry in directory.iterdir():
        match = _TEMP.match(entry.name)
        if not match or (name is not None and match["name"] != name):
            continue
        pid = int(match["pid"])
        if pid == os.getpid() or _alive(pid):
            continue
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


class GarbledFileError(ValueError):
    """A JSON file that does not parse (the message names it)."""


def read_json(path: str | os.PathLike) -> Any:
    """The JSON document in ``path``; a file that is not valid JSON raises :class:`GarbledFileError` naming it
    (the decoder's own message names only a line and column)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError alike
        raise GarbledFileError(f"{path} is not valid JSON ({exc}): the file is damaged or was edited; restore or "
                         "rewrite it") from exc


def read_safetensors(path: str | os.PathLike) -> dict[str, Any]:
    """The tensors of a safetensors file; a missing or damaged file raises an error naming it (safetensors'
    own messages, e.g. "Error while deserializing header", name no file)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no safetensors file at {path}")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{path} is not a readable safetensors file ({exc}): the file is damaged or truncated; "
                         "restore it or write the checkpoint again") from exc


def read_text(path: str | os.PathLike) -> str:
    """The text of ``path``, or of ``path.gz`` (gzip) where only that exists: kept run folders store their
    large CSV tables compressed."""
    import gzip

    path = Path(path)
    if not path.exists() and path.with_name(path.name + ".gz").exists():
        return gzip.decompress(path.with_name(path.name + ".gz").read_bytes()).decode()
    return path.read_text()


def text_exists(path: str | os.PathLike) -> bool:
    """Whether :func:`read_text` finds ``path``: the file, or its ``.gz``."""
    path = Path(path)
    return path.is_file() or path.with_name(path.name + ".gz").is_file()


def sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
