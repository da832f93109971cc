"""A cell on the twin-server for the recording tests (``support.cells.recording_cell``)."""

import pytest
from support.cells import recording_cell


@pytest.fixture
def cell(tmp_path):
    """``(host, config_path, server)`` with a twin-server running on ``host``."""
    with recording_cell(tmp_path) as made:
        yield made
