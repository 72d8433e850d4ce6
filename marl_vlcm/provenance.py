"""Which code a run ran: the package modules its process imported, each by a digest of its code.

A job's process records, when its run ends, every ``marl_vlcm`` module it imported (``sys.modules``) with a
digest of that module's syntax tree (:func:`module_digest`): comments, docstrings, formatting and the
package paths in import statements do not count, so a module that is moved or renamed, its importers
updated, keeps its digest. A grid then asks :func:`code_changes` whether the code a finished run ran is
still the package's: every recorded digest must be a digest of some module of the package today (under
its recorded name, or under another name after a move). Any other edit to an imported module reruns the
run; an edit to a module the run never imported does not.
"""

from __future__ import annotations

import ast
import hashlib
import sys
from pathlib import Path
from typing import Any

PACKAGE = "marl_vlcm"
CODE_RECORD = "code.json"


class _Normalise(ast.NodeTransformer):
    """Drop docstrings and the package paths of ``marl_vlcm`` imports (keeping the names imported)."""

    def visit_ImportFrom(self, node: ast.ImportFrom) -> ast.AST:
        if node.level or (node.module or "").split(".")[0] == PACKAGE:
            node.module, node.level = PACKAGE, 0
        return node

    def visit_Import(self, node: ast.Import) -> ast.AST:
        for alias in node.names:
            if alias.name.split(".")[0] == PACKAGE:
                alias.name = PACKAGE if alias.asname is None else alias.asname
        return node

    def generic_visit(self, node: ast.AST) -> ast.AST:
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr) \
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
            node.body = body[1:] or [ast.Pass()]
        return super().generic_visit(node)


def module_digest(source: str) -> str:
    """sha256 of ``source``'s syntax tree, without docstrings, comments, layout or ``marl_vlcm`` import
    paths: two sources that differ only in those have the same digest."""
    tree = _Normalise().visit(ast.parse(source))
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()


def package_root() -> Path:
    """The folder of the installed ``marl_vlcm`` package."""
    import marl_vlcm

    return Path(marl_vlcm.__file__).resolve().parent


def imported_modules() -> dict[str, str]:
    """``{module: digest}`` of every ``marl_vlcm`` module this process has imported (from source)."""
    modules = {}
    for name, module in sorted(sys.modules.items()):
        path = getattr(module, "__file__", None)
        if (name == PACKAGE or name.startswith(PACKAGE + ".")) and path and path.endswith(".py"):
            modules[name] = module_digest(Path(path).read_text())
    return modules


def code_record() -> dict[str, Any]:
    """What a run records of its code: the package version and :func:`imported_modules`."""
    import marl_vlcm

    return {"version": marl_vlcm.__version__, "modules": imported_modules()}


_DIGESTS: dict[tuple[str, int, int], str] = {}  # (file, mtime_ns, size) -> digest: each file read once per edit


def _file_digest(path: Path) -> str:
    stat = path.stat()
    key = (str(path), stat.st_mtime_ns, stat.st_size)
    if key not in _DIGESTS:
        _DIGESTS[key] = module_digest(path.read_text())
    return _DIGESTS[key]


def package_digests(root: Path | None = None) -> dict[str, str]:
    """``{module: digest}`` of every module of the package at ``root`` (default: this one), as it is now
    (a file is read again only once it changed)."""
    root = (root or package_root()).resolve()
    digests = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        digests[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = _file_digest(path)
    return digests


def source_digest(root: Path | None = None) -> str:
    """sha256 over the digests of every module of the package (:func:`package_digests`): what a grid's report
    names as the code that made it."""
    digest = hashlib.sha256()
    for name, module in package_digests(root).items():
        digest.update(f"{name}\0{module}\0".encode())
    return digest.hexdigest()


def code_changes(record: dict[str, Any], root: Path | None = None) -> list[str]:
    """The modules of a run's code ``record`` whose code the package at ``root`` (default: this one) no
    longer holds, under their name or any other (empty: the run's code is all still here)."""
    today = package_digests(root)
    everywhere = set(today.values())
    return [name for name, digest in sorted(record.get("modules", {}).items())
            if today.get(name) != digest and digest not in everywhere]


def refreshed(record: dict[str, Any], root: Path | None = None) -> dict[str, Any]:
    """``record`` with this code's digests (a run this code reproduced): each recorded module under its name
    today (a moved one under the name that holds its code); a module gone under its name and changed is
    dropped, its importers (recorded) stand for it."""
    import marl_vlcm

    today = package_digests(root)
    named = {digest: name for name, digest in today.items()}
    modules = {}
    for name, digest in record.get("modules", {}).items():
        if name in today:
            modules[name] = today[name]
        elif digest in named:
            modules[named[digest]] = digest
    return {**record, "version": marl_vlcm.__version__, "modules": dict(sorted(modules.items()))}
