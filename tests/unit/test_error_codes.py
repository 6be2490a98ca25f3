"""The error tree is part of the API: every class in ``errors.__all__`` and its docstring
tree, and every stable code in docs/protocol.md's table (§6) owned by exactly one class."""

from __future__ import annotations

import re
from pathlib import Path

from owdl_mesh import errors

PROTOCOL = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def error_classes() -> dict[str, type[errors.OwdlError]]:
    """The classes of ``owdl_mesh/errors.py`` itself, by name."""
    return {name: obj for name, obj in vars(errors).items()
            if isinstance(obj, type) and issubclass(obj, errors.OwdlError)
            and obj.__module__ == errors.__name__}


def own_codes() -> dict[str, list[str]]:
    """Code → the classes that define it themselves (not inherit it)."""
    out: dict[str, list[str]] = {}
    for name, cls in error_classes().items():
        if "code" in cls.__dict__:
            out.setdefault(cls.__dict__["code"], []).append(name)
    return out


def table_codes() -> set[str]:
    """The codes of the table in protocol.md §6; a ``family.*`` row lists its members'
    last parts in its text (``check``, ``kind``, …)."""
    text = PROTOCOL.read_text()
    section = text[text.index("## 6. Error codes"):]
    section = section[:section.index("\n## ", 1)]
    codes: set[str] = set()
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 2 or not cells[0].startswith("`"):
            continue
        for code in re.findall(r"`([a-z_.*]+)`", cells[0]):
            if code.endswith(".*"):
                family = code[:-2]
                codes |= {f"{family}.{part}" for part in re.findall(r"`([a-z_]+)`", cells[1])}
            else:
                codes.add(code)
    return codes


def test_every_error_class_is_exported_and_in_the_docstring_tree():
    names = set(error_classes())
    assert names <= set(errors.__all__)
    assert errors.__doc__ is not None
    tree = {m.group(1) for m in re.finditer(r"[─└├]── (\w+)\s+\[", errors.__doc__)}
    tree.add("OwdlError")
    assert names == tree, f"in the module, not the tree: {sorted(names - tree)}; " \
                          f"in the tree, not the module: {sorted(tree - names)}"


def test_the_docstring_tree_gives_each_class_its_own_code():
    assert errors.__doc__ is not None
    for m in re.finditer(r"(\w+)\s+\[([a-z_.]+)\]", errors.__doc__):
        name, code = m.groups()
        assert error_classes()[name].code == code, name


def test_each_code_belongs_to_one_class():
    twice = {code: names for code, names in own_codes().items() if len(names) > 1}
    assert not twice


def test_every_code_in_the_protocol_table_is_one_class_and_every_class_is_in_it():
    table, classes = table_codes(), set(own_codes())
    assert table - classes == set(), "codes in docs/protocol.md §6 that no class raises"
    assert classes - table == set(), "error classes whose code docs/protocol.md §6 does not list"
    for code in table:
        assert type(errors.error_for_code(code, "m")).code == code or code == "remote"
