"""The package namespace: lazy re-exports (PEP 562) that keep ``import flexctrl`` light."""

import subprocess
import sys

import pytest

import flexctrl as fc

#: Packages that cost 0.1-1.3 s of start-up each (measured: python-control 1.25 s, scipy.signal 0.5 s).
HEAVY = ("control", "scipy.signal", "scipy.optimize", "scipy.stats", "casadi", "matplotlib")


def loaded_heavy_modules(code: str, heavy: tuple[str, ...] = HEAVY) -> list[str]:
    """The packages of ``heavy`` in ``sys.modules`` after running ``code`` in a fresh interpreter."""
    probe = f"{code}\nimport sys\nprint(' '.join(m for m in {heavy!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    return out.split()


def test_import_flexctrl_loads_no_heavy_package():
    assert loaded_heavy_modules("import flexctrl") == []


def test_every_public_name_resolves_and_is_listed():
    assert sorted(fc.__all__) == sorted(fc._MODULE_OF)
    for name in fc.__all__:
        assert getattr(fc, name) is not None
    assert set(fc.__all__) <= set(dir(fc))


def test_a_public_function_named_like_its_module_stays_the_function():
    import flexctrl.plant  # noqa: F401  (sets the package attribute "plant" to the submodule)

    assert callable(fc.plant) and fc.plant.__name__ == "plant"


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        fc.no_such_name  # noqa: B018
