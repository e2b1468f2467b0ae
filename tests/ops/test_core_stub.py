"""The committed stub ``dgfusion/_core.pyi`` is the one ``scripts/gen_core_stub.py`` writes,
and it names every function of the compiled core with the runtime's arguments and defaults."""

from __future__ import annotations

import ast
import importlib.util
import inspect
import types

import pytest

from conftest import REPO_ROOT
from dgfusion import _core

SCRIPT = REPO_ROOT / "scripts" / "gen_core_stub.py"
STUB = REPO_ROOT / "python" / "dgfusion" / "_core.pyi"


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("gen_core_stub", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_stub_is_up_to_date(gen):
    assert gen.main(["--check"]) == 0, "run python scripts/gen_core_stub.py (the diff is printed above)"
    assert gen.render(_core) == STUB.read_text()


def test_stub_has_every_function_with_the_runtime_arguments():
    # Read off the stub's text, not the generator: a hand edit or a generator bug shows here.
    stubbed = {d.name: d for d in ast.parse(STUB.read_text()).body if isinstance(d, ast.FunctionDef)}
    bound = {name: f for name, f in vars(_core).items() if callable(f)}
    assert set(stubbed) == set(bound)
    for name, function in bound.items():
        args = stubbed[name].args
        assert not (args.posonlyargs or args.kwonlyargs or args.vararg or args.kwarg), name
        runtime = inspect.signature(function).parameters.values()
        assert [a.arg for a in args.args] == [p.name for p in runtime], name
        assert all(a.annotation is not None for a in args.args) and stubbed[name].returns is not None, name
        defaults = [p.default for p in runtime if p.default is not inspect.Parameter.empty]
        assert [ast.literal_eval(d) for d in args.defaults] == defaults, name
        assert ast.get_docstring(stubbed[name], clean=False) == function.__doc__, name


def test_generator_refuses_a_function_it_has_no_types_for(gen):
    def extra(x):
        pass

    with pytest.raises(SystemExit, match="no types for"):
        gen.render(types.SimpleNamespace(**vars(_core), extra=extra))


def test_generator_refuses_arguments_that_differ_from_its_table(gen):
    def set_num_threads(count):
        pass

    with pytest.raises(SystemExit, match="set_num_threads: the binding's arguments"):
        gen.render(types.SimpleNamespace(**{**vars(_core), "set_num_threads": set_num_threads}))
