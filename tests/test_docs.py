"""Every example in the public functions' docstrings runs and gives what it says (doctests)."""

import doctest
import importlib

import pytest

# the modules of ctbundle's public surface (ctbundle.__all__) and of the stages behind it
MODULES = ["ctbundle.io._volume", "ctbundle.phantoms._paper", "ctbundle.track._volume", "ctbundle.measure._bundle",
           "ctbundle.measure._inclination", "ctbundle.measure._migration", "ctbundle.analyze", "ctbundle.model._elastic",
           "ctbundle.model._comparison", "ctbundle.series._batch", "ctbundle.radiogram._side_view",
           "ctbundle.segment._labels", "ctbundle.report._html", "ctbundle.napari._layers", "ctbundle.phantoms._tube",
           "ctbundle.validation._benchmarks", "ctbundle.simulation._sweep",
           "ctbundle.phantoms._simulated", "ctbundle.validation._simulated"]
SLOW = {"ctbundle.series._batch"}  # its example runs a series of two scans on a Dask cluster (about 11 s)


@pytest.mark.parametrize("name", [pytest.param(m, marks=pytest.mark.slow) if m in SLOW else m for m in MODULES])
def test_the_docstring_examples_run(name, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # examples that write files write them in temporary folders
    module = importlib.import_module(name)
    failures, tried = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                                      report=True)
    assert tried > 0, f"{name} has no examples"
    assert failures == 0, f"{failures} of {tried} examples in {name} failed (printed above)"


def test_every_public_function_has_parameters_returns_and_an_example():
    import inspect

    import ctbundle as cb

    missing = []
    for name in cb.__all__:
        obj = getattr(cb, name)
        if not inspect.isfunction(obj):
            continue
        doc = inspect.getdoc(obj) or ""
        for section in ("Parameters", ("Returns", "Yields"), ("Examples", "example of")):
            wanted = (section,) if isinstance(section, str) else section
            if not any(w in doc for w in wanted):
                missing.append(f"{name}: {wanted[0]}")
    assert not missing, missing
