"""The one-cube scene that the controller and interface tests drive (a module may define its
own ``model`` / ``twin`` instead)."""

import pytest

from reconvla_ur5.twin.scene import ObjectSpec, build_scene
from reconvla_ur5.twin.twin import Twin


@pytest.fixture(scope="session")
def cube():
    return ObjectSpec("cube", "box", (0.02, 0.02, 0.02), 0.1, (0.8, 0.1, 0.1, 1.0), (0.45, 0.0, 0.02))


@pytest.fixture(scope="module")
def model(cube):
    return build_scene([cube])


@pytest.fixture
def twin(model):
    tw = Twin(model)
    yield tw
    tw.close()
