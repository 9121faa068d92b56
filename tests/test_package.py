"""The package's structure: one public surface, lazy at the top; no library module imports the command line,
no import circle, no package reaching into another's private modules, every module importable alone."""

import sys

import pytest

from common import REPO


def test_the_public_surface_is_one_import():
    import ctbundle as cb

    for name in cb.__all__:
        assert getattr(cb, name) is not None, name
    assert {"track_volume", "measure_bundle", "analyze_volume", "run_series", "make_phantom"} <= set(cb.__all__)
    import ctbundle.measure
    import ctbundle.track

    assert cb.track_volume is ctbundle.track.track_volume and "track_volume" in dir(cb)
    assert cb.measure_bundle is ctbundle.measure.measure_bundle
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        cb.nope


def test_no_library_module_imports_the_command_line():
    """The command line calls the library, never the reverse: series and the napari widget run scans through
    ctbundle.pipeline with options from ctbundle.options."""
    import ast

    root = REPO / "ctbundle"
    offenders = []
    for path in root.rglob("*.py"):
        if path.parent.name == "cli" or path.name == "__main__.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [a.name for a in node.names]
                if (node.module or "").endswith("cli") or (node.level and node.module is None and "cli" in names):
                    offenders.append(f"{path.relative_to(root)}:{node.lineno}")
            elif isinstance(node, ast.Import) and any(a.name.endswith(".cli") for a in node.names):
                offenders.append(f"{path.relative_to(root)}:{node.lineno}")
    assert not offenders, offenders


def test_import_ctbundle_loads_neither_pandas_nor_scipy():
    """The public names load their modules on first use (``ctbundle/__init__.py``), and still resolve."""
    import subprocess

    code = ("import sys, ctbundle as cb; heavy = sorted(m for m in ('pandas', 'scipy') if m in sys.modules); "
            "assert not heavy, heavy; assert cb.analyze_volume and cb.run_series and cb.make_phantom")
    subprocess.run([sys.executable, "-c", code], check=True)


def _import_graph():
    """ctbundle's modules and the ctbundle modules each imports, at any depth of its code."""
    import ast

    root = REPO
    files = {".".join(p.relative_to(root).with_suffix("").parts).removesuffix(".__init__"): p
             for p in (root / "ctbundle").rglob("*.py")}
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - max(node.level - 1, 0)] if node.level else []
                module = ".".join(base + ([node.module] if node.module else [])) if node.level else node.module or ""
                # ``from package import module`` depends on that module (the package is already being
                # imported), ``from module import name`` on the module
                subs = {f"{module}.{a.name}" for a in node.names} & set(files)
                targets |= subs if subs else {module} & set(files)
            elif isinstance(node, ast.Import):
                targets |= {a.name for a in node.names if a.name in files}
        graph[name] = targets - {name}
    return graph


def test_the_package_has_no_import_circle():
    """No module imports, even inside a function, a module that imports it back (scipy's test_import_cycles
    in spirit): the data flow runs one way, as the README's layout draws it."""
    graph = _import_graph()
    state, circles = {}, []

    def visit(node, path):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                circles.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not circles, circles


def test_no_package_reaches_into_another_packages_private_modules():
    """Across packages only public names of the package itself (``from ..io import read_volume``), never a
    ``_module`` or ``_name`` of another (``_shared`` is everyone's): each package's ``__init__`` is its door."""
    import ast

    root = REPO
    offenders = []
    for path in (root / "ctbundle").rglob("*.py"):
        parts = path.relative_to(root).with_suffix("").parts
        package = parts[:-1] if parts[-1] != "__init__" else parts
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                module = list(package[: len(package) - (node.level - 1)]) + (node.module.split(".") if node.module else [])
                if module[:2] in (list(package[:2]), ["ctbundle", "_shared"]):
                    continue
                private = [a.name for a in node.names if a.name.startswith("_")] + [p for p in module[2:] if
                                                                                    p.startswith("_")]
                if private:
                    offenders.append(f"{path.relative_to(root)}:{node.lineno} {'.'.join(module)} {private}")
    assert not offenders, offenders


def test_every_module_imports_alone():
    """Each module imported first, with no other ctbundle module loaded before it (third-party ones stay
    loaded, so this takes seconds): no module relies on another having been imported."""
    import importlib
    import pkgutil

    import ctbundle

    names = [m.name for m in pkgutil.walk_packages(ctbundle.__path__, "ctbundle.") if m.name != "ctbundle.__main__"]
    saved = {k: v for k, v in sys.modules.items() if k == "ctbundle" or k.startswith("ctbundle.")}
    failed = []
    try:
        for name in names:
            for k in [k for k in sys.modules if k == "ctbundle" or k.startswith("ctbundle.")]:
                del sys.modules[k]
            try:
                importlib.import_module(name)
            except Exception as error:  # noqa: BLE001 - every failure is listed
                failed.append(f"{name}: {type(error).__name__}: {error}")
    finally:
        for k in [k for k in sys.modules if k == "ctbundle" or k.startswith("ctbundle.")]:
            del sys.modules[k]
        sys.modules.update(saved)
    assert len(names) > 50 and not failed, failed

