"""Fixtures of the UI tests: one live twin session per module, and a test client on the Host the server checks.

The session runs the real chain (EM pose through the calibrated hand-eye, registration and latency of the twin
calibration workflow, computed once per process), with the ORACLE depth: these tests are about the server, the
bounds and the access rules, not depth (tests/app/test_browser.py runs the network depth)."""

from __future__ import annotations

import pytest

BASE = "http://127.0.0.1:8765"  # the Host the server checks (TestClient's default "testserver" is refused)


@pytest.fixture(scope="module")
def session():
    from endoar.app.session import LiveSession

    s = LiveSession("nasal", (96, 96), fps=8.0, image_format="png", depth="oracle")
    for _ in range(3):  # frame 0 has no depth yet (the first result is ready a modelled inference later)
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
