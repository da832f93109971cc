"""The package's lazy re-exports (PEP 562): each public name is the sub-module's own object."""

import importlib

import pytest

from reconvla_ur5 import reliability

# Where each public name lives, stated here independently of the package's own table.
HOME = {"CQR": "cqr", "VARIANTS": "cqr", "conformal_rank": "cqr", "features": "cqr", "variant_target": "cqr",
        "MODES": "selection", "select": "selection", "SMD": "smd", "YoudenCurve": "smd", "YoudenResult": "smd",
        "smd_threshold_quantile": "smd", "youden_threshold": "smd", "split_by_episode": "split"}


@pytest.mark.parametrize("name", sorted(HOME))
def test_each_export_is_the_submodules_object(name):
    module = importlib.import_module(f"reconvla_ur5.reliability.{HOME[name]}")
    assert getattr(reliability, name) is getattr(module, name)
    assert name in reliability.__all__ and name in dir(reliability)


@pytest.mark.parametrize("name", ["baselines", "metrics"])
def test_submodules_are_reachable_as_attributes(name):
    assert getattr(reliability, name) is importlib.import_module(f"reconvla_ur5.reliability.{name}")


def test_an_unknown_name_is_an_attribute_error_naming_it():
    with pytest.raises(AttributeError, match=r"'reconvla_ur5\.reliability' has no attribute 'nonesuch'"):
        reliability.nonesuch  # noqa: B018


def test_a_cached_export_stays_the_object():  # the first access caches it in the package's globals
    assert reliability.youden_threshold is reliability.youden_threshold
    assert vars(reliability)["youden_threshold"] is importlib.import_module("reconvla_ur5.reliability.smd").youden_threshold


def test_dir_lists_the_exports_and_the_modules_own_names():
    assert set(reliability.__all__) | {"__getattr__", "__name__"} <= set(dir(reliability))


def test_a_submodule_loads_on_first_attribute_access():
    """In a fresh interpreter nothing has imported ``metrics`` yet: the attribute access must."""
    import subprocess
    import sys

    code = ("import sys, reconvla_ur5.reliability as r; assert 'reconvla_ur5.reliability.metrics' not in sys.modules; "
            "m = r.metrics; assert m is sys.modules['reconvla_ur5.reliability.metrics'], m; "
            # the first access of an export caches the object itself (a worker forked from a process
            # that already holds the cache would never call __getattr__: hence a fresh interpreter)
            "a = r.youden_threshold; b = r.youden_threshold; "
            "assert a is b is sys.modules['reconvla_ur5.reliability.smd'].youden_threshold, (a, b); print(m.__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "reconvla_ur5.reliability.metrics", out.stderr


def test_the_lazy_paths_in_this_process(monkeypatch):
    """The same two paths without a fresh interpreter: the attribute the import system set
    and the cached export are removed first, so ``__getattr__`` must supply them again."""
    import sys

    monkeypatch.delattr(reliability, "metrics", raising=False)
    assert reliability.metrics is sys.modules["reconvla_ur5.reliability.metrics"]
    monkeypatch.delitem(vars(reliability), "youden_threshold", raising=False)
    first = reliability.youden_threshold
    assert first is sys.modules["reconvla_ur5.reliability.smd"].youden_threshold
    assert vars(reliability)["youden_threshold"] is first  # cached: no second lookup
