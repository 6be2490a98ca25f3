"""Questioner programs: what they look like, how they are found, how they are checked.

A questioner is **one Python source file** (docs/design.md §3.1). It travels as text and runs on
the teacher's side, in-process (trusted) or in the sandbox (foreign). Its shape::

    \"\"\"What it does, its parameters (docstring).\"\"\"
    import numpy as np
    from owdl_mesh import qkit

    NAME = "entropy"              # short name, [a-z0-9_-]
    ACCEPTS = ("probs",)          # answer kinds it can work with, best first
    USES_REPLAY = False           # True if it calls teacher.replay()
    PARAMS = {"candidates": 0}    # optional: parameter names and defaults (scalars)

    def run(teacher, rng):
        ...
        return {"history": [ids...], "replay": [ids...]}

``run`` gets a *teacher handle* (see :class:`owdl_mesh.transfer.runner.TeacherHandle`) and a
seeded ``numpy.random.Generator``; it returns a **selection** of ids, never raw samples —
the host builds the reply from its own record, so every answer that leaves is one the
teacher really gave.

Allowed imports: :data:`ALLOWED_IMPORTS`. The static check here (syntax, imports, entry
point, literal metadata) gives friendly early errors; it is *not* the security boundary —
the sandbox is.

References a user may give (:func:`load_questioner`):

- a built-in name (a file in ``protocols/``, shipped as ``owdl_mesh.protocols``): ``entropy``;
- a file path: ``./my_questioner.py``;
- ``module`` or ``module:attr``: the source file of an importable module (``attr`` names a
  submodule or a ``QuestionerProgram`` attribute);
- an entry point name in the group ``owdl_mesh.questioners`` (value: a module path).
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.metadata
import importlib.resources
import importlib.util
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from owdl_mesh.errors import KindUnavailable, QuestionerCheckError, QuestionerLoadError
from owdl_mesh.spec import KINDS, MAX_SOURCE_BYTES

__all__ = [
    "ALLOWED_IMPORTS", "ENTRY_POINT_GROUP", "MAX_SOURCE_BYTES", "QuestionerProgram",
    "load_questioner", "builtin_questioners", "check_source", "parse_source",
]

#: Modules a questioner may import (and their submodules for ``numpy`` only via attributes).
ALLOWED_IMPORTS: frozenset[str] = frozenset({"numpy", "math", "owdl_mesh.qkit"})
ENTRY_POINT_GROUP = "owdl_mesh.questioners"
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_\-]{0,63}$")
#: What a parameter may be: msgpack scalars, bytes (bin) included (card feature ``params-bin``).
_PARAM_TYPES = (int, float, str, bool, bytes)


@dataclass(frozen=True)
class QuestionerProgram:
    """A questioner's source and the metadata read from it without running it."""

    name: str
    source: str
    accepts: tuple[str, ...]
    uses_replay: bool
    params: dict[str, Any] = field(default_factory=dict)
    origin: str = "<memory>"

    @property
    def sha256(self) -> str:
        """The sha256 of the source's UTF-8 bytes (lowercase hex): what ledgers record."""
        return hashlib.sha256(self.source.encode("utf-8")).hexdigest()

    @classmethod
    def from_source(cls, source: str, origin: str = "<memory>") -> QuestionerProgram:
        """Parse and statically check ``source``; raise QuestionerCheckError if it is unfit."""
        meta = check_source(source, origin)
        return cls(source=source, origin=origin, **meta)

    def pick_kind(self, offered: frozenset[str] | set[str]) -> str:
        """The best kind this questioner accepts among ``offered``; KindUnavailable if none."""
        for k in self.accepts:
            if k in offered:
                return k
        raise KindUnavailable(
            f"questioner {self.name!r} needs answers of kind {' or '.join(self.accepts)}, "
            f"but the teacher offers only {', '.join(k for k in KINDS if k in offered) or 'nothing'}")

    def resolve_params(self, given: dict[str, Any] | None) -> dict[str, Any]:
        """Defaults from ``PARAMS`` updated by ``given``; unknown names or types rejected."""
        out = dict(self.params)
        for k, v in (given or {}).items():
            if k not in self.params:
                raise QuestionerCheckError(
                    f"questioner {self.name!r} has no parameter {k!r} "
                    f"(known: {', '.join(sorted(self.params)) or 'none'})")
            if not isinstance(v, _PARAM_TYPES):
                raise QuestionerCheckError(f"parameter {k!r} must be a scalar (got {type(v).__name__})")
            out[k] = v
        return out


def _literal(node: ast.AST, what: str, origin: str) -> Any:
    try:
        return ast.literal_eval(node)
    except (ValueError, SyntaxError):
        raise QuestionerCheckError(f"{origin}: {what} must be a literal value") from None


def parse_source(source: str, origin: str = "<memory>") -> ast.Module:
    """The program's syntax tree, or :class:`QuestionerCheckError` naming the syntax error.

    Runners call it on the host before a program runs: in a locked-down sandbox child,
    Python's own syntax-error path reaches for the file and the child is killed. The tree
    is compiled too, not only parsed: ``return`` outside a function, ``break`` outside a
    loop, ``nonlocal`` at module level and their kind are errors of the compiler's symbol
    pass, which :func:`ast.parse` never runs (they reached the child and were reported as
    ``sandbox.violation``).
    """
    try:
        tree = ast.parse(source, filename=origin)
        compile(tree, origin, "exec", dont_inherit=True)
    except SyntaxError as exc:
        raise QuestionerCheckError(f"{origin}:{exc.lineno}: syntax error: {exc.msg}") from None
    return tree


def check_source(source: str, origin: str = "<memory>") -> dict[str, Any]:
    """Static checks of a questioner; returns its metadata (name, accepts, uses_replay, params).

    Checks: size, syntax, imports only from :data:`ALLOWED_IMPORTS` (no relative or star
    imports), a top-level ``def run(teacher, rng)``, and literal ``NAME``/``ACCEPTS``/
    ``USES_REPLAY``/``PARAMS``. Raises :class:`QuestionerCheckError` naming the problem.
    """
    if not isinstance(source, str):
        raise QuestionerCheckError(f"{origin}: questioner source must be text")
    if len(source.encode("utf-8")) > MAX_SOURCE_BYTES:
        raise QuestionerCheckError(f"{origin}: source is larger than {MAX_SOURCE_BYTES} bytes")
    tree = parse_source(source, origin)
    _check_imports(tree, origin)
    meta: dict[str, Any] = {}
    run_def = None
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == "run":
            run_def = node
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name) \
                and node.targets[0].id in ("NAME", "ACCEPTS", "USES_REPLAY", "PARAMS"):
            meta[node.targets[0].id] = _literal(node.value, node.targets[0].id, origin)
    if run_def is None:
        raise QuestionerCheckError(f"{origin}: missing entry function `def run(teacher, rng)`")
    if len(run_def.args.args) != 2 or run_def.args.vararg or run_def.args.kwonlyargs:
        raise QuestionerCheckError(f"{origin}:{run_def.lineno}: `run` must take exactly (teacher, rng)")
    name = meta.get("NAME")
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise QuestionerCheckError(f"{origin}: NAME must be a short lowercase name (got {name!r})")
    accepts = meta.get("ACCEPTS")
    if isinstance(accepts, str):
        accepts = (accepts,)
    if not isinstance(accepts, (tuple, list)) or not accepts or any(k not in KINDS for k in accepts):
        raise QuestionerCheckError(
            f"{origin}: ACCEPTS must list answer kinds from {KINDS} (got {meta.get('ACCEPTS')!r})")
    uses_replay = meta.get("USES_REPLAY", False)
    if not isinstance(uses_replay, bool):
        raise QuestionerCheckError(f"{origin}: USES_REPLAY must be True or False")
    params = meta.get("PARAMS", {})
    if not isinstance(params, dict) or not all(
            isinstance(k, str) and isinstance(v, _PARAM_TYPES) for k, v in params.items()):
        raise QuestionerCheckError(f"{origin}: PARAMS must map names to scalar defaults")
    return {"name": name, "accepts": tuple(accepts), "uses_replay": uses_replay, "params": params}


def _check_imports(tree: ast.Module, origin: str) -> None:
    """Raise :class:`QuestionerCheckError` at the first import, anywhere in ``tree``, that is
    relative, a star, or of a module (or name) outside :data:`ALLOWED_IMPORTS`."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name not in ALLOWED_IMPORTS:
                    raise QuestionerCheckError(
                        f"{origin}:{node.lineno}: import of {alias.name!r} is not allowed "
                        f"(allowed: {', '.join(sorted(ALLOWED_IMPORTS))})")
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                raise QuestionerCheckError(f"{origin}:{node.lineno}: relative imports are not allowed")
            names = [f"{mod}.{a.name}" for a in node.names]
            if any(a.name == "*" for a in node.names):
                raise QuestionerCheckError(f"{origin}:{node.lineno}: star imports are not allowed")
            if mod not in ALLOWED_IMPORTS and not all(n in ALLOWED_IMPORTS for n in names):
                raise QuestionerCheckError(
                    f"{origin}:{node.lineno}: import from {mod!r} is not allowed "
                    f"(allowed: {', '.join(sorted(ALLOWED_IMPORTS))})")


def builtin_questioners() -> dict[str, Path]:
    """Built-in questioner files by name (the ``protocols/`` folder, installed as a package)."""
    root = importlib.resources.files("owdl_mesh.protocols")
    out: dict[str, Path] = {}
    for entry in root.iterdir():
        n = entry.name
        if n.endswith(".py") and not n.startswith("_"):
            out[n[:-3]] = Path(str(entry))
    return dict(sorted(out.items()))


def _read(path: Path, origin: str) -> QuestionerProgram:
    try:
        if path.stat().st_size > MAX_SOURCE_BYTES:
            raise QuestionerLoadError(f"{origin}: file is larger than {MAX_SOURCE_BYTES} bytes")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise QuestionerLoadError(f"cannot read questioner {origin}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise QuestionerLoadError(f"questioner {origin} is not UTF-8 text") from None
    return QuestionerProgram.from_source(text, origin=origin)


def _module_source(modname: str, origin: str) -> QuestionerProgram:
    try:
        spec = importlib.util.find_spec(modname)
    except (ImportError, ValueError) as exc:
        raise QuestionerLoadError(f"cannot find module {modname!r} for questioner {origin}: {exc}") from None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        raise QuestionerLoadError(f"questioner {origin}: module {modname!r} has no Python source file")
    return _read(Path(spec.origin), origin)


def load_questioner(ref: str | Path | QuestionerProgram) -> QuestionerProgram:
    """Find a questioner by reference (see the module docstring) without executing it.

    Resolution order: an existing file path; a built-in name; an entry point name;
    ``module[:attr]``. Raises :class:`QuestionerLoadError` saying what was tried.
    """
    if isinstance(ref, QuestionerProgram):
        return ref
    text = str(ref)
    p = Path(text)
    if text.endswith(".py") or "/" in text or p.is_file():
        if not p.is_file():
            raise QuestionerLoadError(f"questioner file {text!r} does not exist")
        return _read(p, str(p))
    builtins = builtin_questioners()
    if text in builtins:
        return _read(builtins[text], f"builtin:{text}")
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == text:
            modname, _, attr = ep.value.partition(":")
            return _load_module_ref(modname, attr, f"entry point {text!r} ({ep.value})")
    if re.match(r"^[A-Za-z_][\w.]*(:[A-Za-z_]\w*)?$", text) and ("." in text or ":" in text):
        modname, _, attr = text.partition(":")
        return _load_module_ref(modname, attr, text)
    raise QuestionerLoadError(
        f"unknown questioner {text!r}: not a file, not a built-in "
        f"({', '.join(builtins) or 'none'}), not an entry point in {ENTRY_POINT_GROUP!r}, "
        f"not module:attr")


def _load_module_ref(modname: str, attr: str, origin: str) -> QuestionerProgram:
    if not attr:
        return _module_source(modname, origin)
    sub = f"{modname}.{attr}"
    try:
        if importlib.util.find_spec(sub) is not None:
            return _module_source(sub, origin)
    except (ImportError, ValueError):
        pass
    # An attribute: the module is a trusted, installed package, so importing it is allowed.
    try:
        obj = getattr(importlib.import_module(modname), attr)
    except (ImportError, AttributeError) as exc:
        raise QuestionerLoadError(f"cannot load questioner {origin}: {exc}") from None
    if isinstance(obj, QuestionerProgram):
        return obj
    if isinstance(obj, (str, Path)) and Path(obj).is_file():
        return _read(Path(obj), origin)
    raise QuestionerLoadError(
        f"questioner {origin}: {attr!r} is neither a submodule, a QuestionerProgram nor a file path")
