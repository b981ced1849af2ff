"""Shared fixtures: PyBullet clients that always disconnect, and a leak check after every test."""

from __future__ import annotations

from collections.abc import Iterator

import pybullet as p
import pytest

from robots.render import connect, egl_available

# PyBullet hands out client ids from small slot numbers; no test opens anywhere near this many.
_MAX_CLIENT_ID = 64


def _connected_clients() -> list[int]:
    return [i for i in range(_MAX_CLIENT_ID) if p.isConnected(physicsClientId=i)]


@pytest.fixture
def client() -> Iterator[int]:
    """A fresh PyBullet DIRECT client with the project's default renderer, always disconnected."""
    with connect() as client_id:
        yield client_id


@pytest.fixture(params=["tiny", "egl"])
def any_client(request: pytest.FixtureRequest) -> Iterator[int]:
    """A fresh DIRECT client for each renderer (EGL only where it starts), always disconnected."""
    if request.param == "egl" and not egl_available():
        pytest.skip("the EGL renderer does not start on this machine")
    with connect(renderer=request.param) as client_id:
        yield client_id


@pytest.fixture(autouse=True)
def _no_pybullet_client_left() -> Iterator[None]:
    before = _connected_clients()
    yield
    leaked = sorted(set(_connected_clients()) - set(before))
    if leaked:
        for client_id in leaked:
            p.disconnect(physicsClientId=client_id)
        pytest.fail(f"PyBullet clients left connected after the test: {leaked}")
