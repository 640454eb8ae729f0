"""Every docstring example in the library runs and prints what it says."""
import doctest
import importlib
import pkgutil

import pytest

import foamlab

MODULES = sorted(m.name for m in pkgutil.walk_packages(foamlab.__path__, "foamlab.")
                 if not m.name.rsplit(".", 1)[-1].startswith("_"))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {name} failed"
