"""tpgen.tp is a library for any LPV model with an API reference: every public function
and class (and every public method) has an Examples section, every module docstring
names its stage, and the examples run and print what they show."""

import doctest
import importlib
import inspect

import pytest

MODULES = ["tpgen.tp", "tpgen.tp.transform", "tpgen.tp.hull", "tpgen.tp.inclusion",
           "tpgen.tp.interop"]


def _public(mod):
    """(name, object) of the functions and classes in ``__all__`` defined in ``mod``
    (the package: everything it exports), with the public methods of the classes."""
    for name in mod.__all__:
        obj = getattr(mod, name)
        if not (inspect.isfunction(obj) or inspect.isclass(obj)):
            continue
        if mod.__name__ != "tpgen.tp" and obj.__module__ != mod.__name__:
            continue                       # a re-export (HullError from tpgen.errors)
        yield name, obj
        if inspect.isclass(obj):
            for mname, m in vars(obj).items():
                f = getattr(m, "__func__", m)          # a classmethod's function
                if not mname.startswith("_") and inspect.isfunction(f):
                    yield f"{name}.{mname}", f


@pytest.mark.parametrize("modname", MODULES)
def test_every_public_definition_has_examples(modname):
    mod = importlib.import_module(modname)
    missing = [n for n, o in _public(mod) if "Examples\n--------" not in (inspect.getdoc(o)
                                                                            or "")]
    assert not missing, f"{modname}: no Examples section: {', '.join(missing)}"
    assert mod.__doc__.startswith("TP transform stage: ")


def test_the_package_exports_the_library():
    tp = importlib.import_module("tpgen.tp")
    assert {"transform", "TPModel", "refined_grid", "polytope_inclusion",
            "vertex_systems"} <= set(tp.__all__)
    # the hull function stays tpgen.tp.hull.hull: exporting it would hide the module
    assert inspect.ismodule(importlib.import_module("tpgen.tp").hull)


@pytest.mark.parametrize("modname", MODULES)
def test_the_examples_run(modname):
    mod = importlib.import_module(modname)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = doctest.DocTestFinder().find(mod, modname)
    for t in tests:
        runner.run(t)
    result = runner.summarize(verbose=False)
    assert result.attempted >= 3 and result.failed == 0
