"""Shared pytest options and fixtures.

``--port URL`` points the hardware tests (marker ``hardware``) at a real UNO, e.g.
``pytest --port /dev/ttyACM0 -m hardware``; without it they are deselected and everything else
runs against the Python virtual firmware (``rig.sim.firmware.VirtualFirmware``) on a pty.

Lab Streaming Layer stays on this machine: ``LSLAPICFG`` points at rig/lsl_loopback.cfg before
any test can load liblsl (subprocesses inherit it).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from rig.lsl import use_loopback_config

use_loopback_config()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--port", action="store", default=None, metavar="URL",
        help="serial port URL of a real rig for the hardware tests (default: virtual rig only)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Without --port the hardware tests are deselected (not run, not counted as skipped)."""
    if config.getoption("--port"):
        return
    hardware = [item for item in items if "hardware" in item.keywords]
    if hardware:
        config.hook.pytest_deselected(items=hardware)
        items[:] = [item for item in items if "hardware" not in item.keywords]


@pytest.fixture
def port_option(request: pytest.FixtureRequest) -> str | None:
    """The ``--port`` URL, or None (virtual rig)."""
    return request.config.getoption("--port")


@pytest.fixture
def virtual_firmware() -> Iterator[Callable[..., Any]]:
    """Factory: ``fw = virtual_firmware(**kwargs)`` starts a VirtualFirmware (default
    ``speed=0``) and returns it; every one started is stopped at teardown."""
    from rig.sim.firmware import VirtualFirmware

    started: list[VirtualFirmware] = []

    def make(profile: Any = None, **kwargs: Any) -> VirtualFirmware:
        kwargs.setdefault("speed", 0.0)
        fw = VirtualFirmware(profile, **kwargs)
        fw.start()
        started.append(fw)
        return fw

    yield make
    for fw in started:
        fw.stop()
        assert fw.error is None, f"virtual firmware thread failed: {fw.error!r}"


@pytest.fixture
def rig_url(port_option: str | None, virtual_firmware: Callable[..., Any]) -> Callable[[], str]:
    """Factory returning the URL of the device under test: ``--port`` if given, else the pty of
    a virtual firmware (speed 0) started on first call; later calls return the same URL."""
    state: dict[str, str] = {}

    def url() -> str:
        if port_option:
            return port_option
        if "url" not in state:
            state["url"] = virtual_firmware().port
        return state["url"]

    return url
