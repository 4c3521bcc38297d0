"""Generate the Cython declarations (``.pxd``) of the compiled modules from their sources.

The hot-path modules (:data:`common.accel.COMPILED_MODULES`) are plain Python. Their type
information is written once, in the ``.py``; this module derives the ``.pxd`` beside each
source that Cython reads as its "augmenting" declarations (``setup.py`` runs it before
compiling; the generated files are not kept in git). Conventions in the sources:

* A **record** is a class decorated ``@cython.dataclasses.dataclass``: its annotated class
  attributes are its fields (``readonly`` C attributes when compiled; a stdlib dataclass
  when not). ``float`` becomes ``double``, ``bool`` ``bint``, a tuple or a tuple alias
  ``tuple``, another compiled class that class, ``X | None`` of a compiled class ``X``;
  a written-out ``tuple[float, ...]`` (``tuple[float, float]``, not an alias) a C tuple
  ``(double, double)``; anything else (``Int``, unions, ``Any``) a Python object.
* A **compiled class** is decorated ``@cython.cclass``: its annotated class attributes
  without a value are its ``public`` C attributes (same mapping; ``cython.double[::1]``
  and other ``cython.*`` types are taken as written, and stay private, as do C tuples);
  annotated ones with a value stay class attributes.
* A function or method decorated ``@cython.ccall`` becomes ``cpdef``: arguments annotated
  ``float`` become ``double``, with a compiled class that class, with a builtin container
  (``list``, ``tuple``, ``dict``, ``str``, ``bytes``) that type, others stay objects;
  the return type follows the attribute mapping. Annotate integers
  with ``common.records.Int`` (a Python int) in these signatures: a bare ``int``
  would mean a C integer to Cython.
* ``from common.x import A`` of a compiled module's class or ``ccall`` function becomes a
  ``cimport``, so the compiled modules call each other in C.

Usage (for maintainers): ``python -m tools.pxdgen [--check]`` writes (or, with
``--check``, compares) every ``.pxd``; ``python -m tools.pxdgen --show common.sim`` prints one.
Standard library only: ``setup.py`` imports it before anything is installed.
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

HEADER = (
    "# Generated from {source} by tools/pxdgen.py: Cython declarations of the compiled\n"
    "# hot path (docs/compiled.md). Edit the .py, never this file.\n"
)
_PY_TO_C = {"float": "double", "bool": "bint", "str": "str", "list": "list", "dict": "dict"}
# Cython's pure-Python names of C types that are spelled differently in a .pxd.
_CYTHON_NAMES = {
    "longlong": "long long",
    "ulonglong": "unsigned long long",
    "ulong": "unsigned long",
}


def _cython_type(ann: str) -> str:
    """``cython.longlong[::1]`` -> ``long long[::1]`` and the like."""
    name = ann.removeprefix("cython.")
    base, bracket, rest = name.partition("[")
    return _CYTHON_NAMES.get(base, base) + bracket + rest


@dataclass
class Func:
    """A ``@cython.ccall`` function or method."""

    name: str
    args: list[tuple[str, str | None, bool]]  # name, annotation, has default
    returns: str | None
    is_method: bool = False


@dataclass
class Cls:
    """A record (``readonly`` fields) or a compiled class (``public`` attributes)."""

    name: str
    record: bool
    bases: list[str]
    attrs: list[tuple[str, str]] = field(default_factory=list)  # name, annotation
    methods: list[Func] = field(default_factory=list)


@dataclass
class Module:
    """What one source declares for Cython."""

    name: str
    path: str
    classes: list[Cls] = field(default_factory=list)
    functions: list[Func] = field(default_factory=list)
    imports: list[tuple[str, str]] = field(default_factory=list)  # module, name
    tuple_aliases: set[str] = field(default_factory=set)

    def declared(self) -> set[str]:
        """Names another module may cimport."""
        return {c.name for c in self.classes} | {f.name for f in self.functions}


def _decorator_names(node: ast.ClassDef | ast.FunctionDef) -> set[str]:
    out = set()
    for d in node.decorator_list:
        target = d.func if isinstance(d, ast.Call) else d
        out.add(ast.unparse(target))
    return out


def _func(node: ast.FunctionDef, is_method: bool) -> Func:
    a = node.args
    if a.vararg or a.kwarg or a.kwonlyargs or a.posonlyargs:
        raise SyntaxError(f"{node.name}: a ccall function takes plain positional arguments")
    n_defaults = len(a.defaults)
    args = []
    for i, arg in enumerate(a.args):
        ann = ast.unparse(arg.annotation) if arg.annotation is not None else None
        args.append((arg.arg, ann, i >= len(a.args) - n_defaults))
    returns = ast.unparse(node.returns) if node.returns is not None else None
    return Func(node.name, args, returns, is_method)


def _is_tuple_type(node: ast.expr) -> bool:
    if isinstance(node, ast.Name):
        return node.id == "tuple"
    return isinstance(node, ast.Subscript) and _is_tuple_type(node.value)


def parse_module(name: str, path: str) -> Module:
    """Read what a source declares (records, compiled classes, ccall functions, imports)."""
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read(), path)
    mod = Module(name, path)
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mod.imports += [(node.module, a.name) for a in node.names if a.asname is None]
        elif isinstance(node, ast.Assign) and len(node.targets) == 1:
            target = node.targets[0]
            if isinstance(target, ast.Name) and _is_tuple_type(node.value):
                mod.tuple_aliases.add(target.id)
        elif isinstance(node, ast.FunctionDef) and "cython.ccall" in _decorator_names(node):
            mod.functions.append(_func(node, False))
        elif isinstance(node, ast.ClassDef):
            decorators = _decorator_names(node)
            record = "cython.dataclasses.dataclass" in decorators
            if not record and "cython.cclass" not in decorators:
                continue
            cls = Cls(node.name, record, [ast.unparse(b) for b in node.bases])
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
                    if record or item.value is None:
                        cls.attrs.append((item.target.id, ast.unparse(item.annotation)))
                elif isinstance(item, ast.FunctionDef) and "cython.ccall" in _decorator_names(item):
                    cls.methods.append(_func(item, True))
            mod.classes.append(cls)
    return mod


class _Types:
    """Maps annotations of one module to Cython types."""

    def __init__(self, mod: Module, classes: set[str], tuple_aliases: set[str]) -> None:
        self.mod = mod
        self.classes = classes  # compiled classes visible in this module
        self.tuple_aliases = tuple_aliases  # tuple aliases visible in this module

    def _optional_class(self, ann: str) -> str | None:
        parts = [p.strip() for p in ann.split("|")]
        if len(parts) == 2 and "None" in parts:
            other = parts[0] if parts[1] == "None" else parts[1]
            if other in self.classes:
                return other
        return None

    @staticmethod
    def _ctuple(ann: str) -> str | None:
        if ann.startswith("tuple[") and ann.endswith("]"):
            items = [s.strip() for s in ann[len("tuple[") : -1].split(",")]
            if items and all(i == "float" for i in items):
                return "(" + ", ".join("double" for _ in items) + ")"
        return None

    def attr(self, ann: str) -> str:
        """C type of an attribute or return annotation."""
        ann = ann.strip().strip("'\"")
        ctuple = self._ctuple(ann)
        if ctuple is not None:
            return ctuple
        if ann.startswith("cython."):
            return _cython_type(ann)
        if ann in _PY_TO_C:
            return _PY_TO_C[ann]
        if ann in self.classes:
            return ann
        optional = self._optional_class(ann)
        if optional is not None:
            return optional
        if ann in self.tuple_aliases or ann == "tuple" or ann.startswith("tuple["):
            return "tuple"
        if ann.startswith("list["):
            return "list"
        if ann == "int":
            raise SyntaxError(f"{self.mod.path}: annotate integers with Int, not int ({ann})")
        return "object"

    def ret(self, ann: str | None) -> str:
        """C return type of a ccall function."""
        if ann is None:
            return "object"
        ann = ann.strip()
        if ann.startswith("tuple[") and self._ctuple(ann) is None:
            # Cython would read it as a C tuple of those types: say what is meant.
            raise SyntaxError(
                f"{self.mod.path}: return annotation {ann}: write tuple, or all items float"
            )
        return self.attr(ann)

    def arg(self, ann: str | None) -> str:
        """Typed argument prefix (``'double '``), or ``''`` for a Python object."""
        if ann is None:
            return ""
        ann = ann.strip()
        if ann.startswith("cython."):
            return _cython_type(ann) + " "
        if ann == "float":
            return "double "
        if ann == "bool":
            return "bint "
        if ann in ("list", "tuple", "dict", "str", "bytes"):  # Cython types these itself
            return ann + " "
        if ann in self.classes:
            return ann + " "
        if ann == "int":
            raise SyntaxError(f"{self.mod.path}: annotate integers with Int, not int ({ann})")
        return ""


def _signature(f: Func, types: _Types) -> str:
    args = []
    for i, (name, ann, has_default) in enumerate(f.args):
        if f.is_method and i == 0:
            args.append(name)
            continue
        args.append(f"{types.arg(ann)}{name}{'=*' if has_default else ''}")
    return f"cpdef {types.ret(f.returns)} {f.name}({', '.join(args)})"


def render(mod: Module, modules: Mapping[str, Module], aliases: Mapping[str, Module]) -> str:
    """The ``.pxd`` text of one module (``aliases``: other modules it may import aliases from)."""
    cimports: dict[str, list[str]] = {}
    visible = {c.name for c in mod.classes}
    tuple_aliases = set(mod.tuple_aliases)
    for src, name in mod.imports:
        other = modules.get(src)
        if other is not None and name in other.declared():
            cimports.setdefault(src, []).append(name)
            if name in {c.name for c in other.classes}:
                visible.add(name)
        source = modules.get(src) or aliases.get(src)
        if source is not None and name in source.tuple_aliases:
            tuple_aliases.add(name)
    types = _Types(mod, visible, tuple_aliases)
    lines = [HEADER.format(source=os.path.basename(mod.path)), "cimport cython"]
    for src, names in cimports.items():
        lines.append(f"from {src} cimport {', '.join(names)}")
    inherited: dict[str, set[str]] = {}
    for cls in mod.classes:
        lines.append("")
        bases = [b for b in cls.bases if b in visible]
        lines.append(f"cdef class {cls.name}{'(' + ', '.join(bases) + ')' if bases else ''}:")
        body = []
        for n, a in cls.attrs:
            ctype = types.attr(a)
            # C-only types (memoryviews, C tuples) stay private to the compiled class.
            c_only = "[" in ctype or ctype.startswith("(")
            visibility = "readonly " if cls.record else ("" if c_only else "public ")
            body.append(f"    cdef {visibility}{ctype} {n}")
        done = set().union(*(inherited.get(b, set()) for b in bases))
        for m in cls.methods:
            if m.name not in done:  # an override keeps the base declaration
                body.append("    " + _signature(m, types))
        inherited[cls.name] = done | {m.name for m in cls.methods}
        lines += body or ["    pass"]
    if mod.functions:
        lines.append("")
    lines += [_signature(f, types) for f in mod.functions]
    return "\n".join(lines) + "\n"


# Plain modules whose type aliases the compiled ones import (``Pair`` and the like).
ALIAS_MODULES = ("common.records",)


def generate(sources: Mapping[str, str], root: str | None = None) -> dict[str, str]:
    """``{module: pxd text}`` for ``{module: source path}``.

    Args:
        sources: The compiled modules' sources.
        root: The project's root, where :data:`ALIAS_MODULES` are read from (if given).
    """
    modules = {name: parse_module(name, path) for name, path in sources.items()}
    aliases = {}
    if root is not None:
        for m, path in project_sources(root, ALIAS_MODULES).items():
            aliases[m] = parse_module(m, path)
    return {name: render(mod, modules, aliases) for name, mod in modules.items()}


def _read(path: str) -> str:
    with open(path, encoding="utf-8") as f:
        return f.read()


def pxd_path(py_path: str) -> str:
    """Where the declarations of a source go (beside it)."""
    return py_path[: -len(".py")] + ".pxd"


def write_all(sources: Mapping[str, str], root: str) -> list[str]:
    """Write every ``.pxd`` whose text changed; returns the paths written."""
    written = []
    for name, text in generate(sources, root).items():
        path = pxd_path(sources[name])
        if not os.path.exists(path) or _read(path) != text:
            with open(path, "w", encoding="utf-8") as f:
                f.write(text)
            written.append(path)
    return written


def project_sources(root: str, modules: Iterable[str]) -> dict[str, str]:
    """Source paths of dotted module names under ``root``."""
    return {m: os.path.join(root, *m.split(".")) + ".py" for m in modules}


def main(argv: list[str] | None = None) -> int:
    """Write, check or show the generated declarations; 1 if ``--check`` finds a change."""
    p = argparse.ArgumentParser(prog="python -m tools.pxdgen", description=__doc__.split("\n")[0])
    p.add_argument("--check", action="store_true", help="compare, do not write")
    p.add_argument("--show", metavar="MODULE", help="print the declarations of one module")
    args = p.parse_args(argv)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, root)
    from common.accel import COMPILED_MODULES  # noqa: PLC0415

    sources = project_sources(root, COMPILED_MODULES)
    if args.show:
        print(generate(sources, root)[args.show], end="")
        return 0
    if args.check:
        stale = []
        for name, text in generate(sources, root).items():
            path = pxd_path(sources[name])
            if not os.path.exists(path) or _read(path) != text:
                stale.append(path)
        for path in stale:
            print(f"out of date: {path}")
        return 1 if stale else 0
    for path in write_all(sources, root):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
