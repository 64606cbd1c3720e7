"""Every public function and class of ``ssr_torch`` documents each of its parameters."""

import inspect

import pytest

import ssr_torch

PUBLIC = [n for n in ssr_torch.__all__ if callable(getattr(ssr_torch, n))]


def _undocumented(obj) -> list:
    target = obj.__init__ if inspect.isclass(obj) else obj
    doc = inspect.getdoc(obj) or ""
    if inspect.isclass(obj) and target is not object.__init__:
        doc += "\n" + (inspect.getdoc(target) or "")
    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):
        return []
    return [p for p in params if p not in ("self", "cls", "args", "kwargs", "options")
            and p not in doc]


@pytest.mark.parametrize("name", PUBLIC)
def test_public_callable_documents_its_parameters(name):
    obj = getattr(ssr_torch, name)
    assert inspect.getdoc(obj), f"{name} has no docstring"
    missing = _undocumented(obj)
    assert not missing, f"{name}: parameters {missing} are not named in its docstring"


def test_the_check_catches_an_undocumented_parameter():
    def f(alpha, beta):
        """Uses alpha."""

    assert _undocumented(f) == ["beta"]
