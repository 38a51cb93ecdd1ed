"""Fixtures of the UI tests: one live twin session per module, and a test client on the Host the server checks."""

from __future__ import annotations

import pytest

BASE = "http://127.0.0.1:8765"  # the Host the server checks (TestClient's default "testserver" is refused)


@pytest.fixture(scope="module")
def session():
    from endoar.app.session import LiveSession

    s = LiveSession("nasal", (96, 96), fps=8.0, image_format="png")
    s.step()
    s.step()
    yield s
    s.close()


@pytest.fixture()
def client(session):
    pytest.importorskip("fastapi")
    pytest.importorskip("httpx2", reason="starlette's TestClient needs httpx2")
    from fastapi.testclient import TestClient

    from endoar.app.server import create_app

    session.store.clear()
    session.set_paused(False)
    return TestClient(create_app(session, start_loop=False), base_url=BASE)
