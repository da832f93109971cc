"""The campaign tests' cell (``support.cells``) and spec files naming it."""

import pytest

from support.cells import make_cell


def write_spec(path, config, *, trials=2, max_steps=3, modes=("default", "cqr"), extra=""):
    path.write_text(f'''name = "tiny"
experiment = "selection"
seed = 7
trials = {trials}
config = "{config}"
k = 3
max_steps = {max_steps}
{extra}
[grid]
task = ["wipes_near_red_cup"]
mode = {list(modes)!r}
smd_gate = [false]

[overrides.loop]
decision_timeout_s = 120.0   # a loaded CI machine must not end trials by the wall-clock watchdog
'''.replace("'", '"'))
    return path


@pytest.fixture(scope="session")
def cell(tmp_path_factory):
    return make_cell(tmp_path_factory.mktemp("cell"))


@pytest.fixture(scope="session")
def helpers():
    """``(make_cell, write_spec)`` for tests (importlib mode: conftest is not importable)."""
    return make_cell, write_spec
