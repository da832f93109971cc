"""Fixtures shared by the policy tests."""

import socket

import pytest


@pytest.fixture
def no_network(monkeypatch):
    """Any socket connection fails, and the hub libraries are told to stay offline."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")

    def refuse(*_args, **_kwargs):
        raise OSError("network access during an offline load")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
