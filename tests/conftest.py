"""Shared fixtures: one OpenCL device per test session (and one that flushes denormals), and the
optional ../shared data."""
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def device():
    from quieten.device import Device
    return Device()


@pytest.fixture(scope="session")
def flushing_device():
    """The same device with every program built with -cl-denorms-are-zero: how CI computes as a
    GPU that flushes float denormals (CL_FP_DENORM is optional) without one."""
    from quieten.device import Device
    return Device(flush_denormals=True)


@pytest.fixture(scope="session", params=["denormals", "flushed"])
def any_device(request):
    """The stability tests' device: once as it is, once with denormals flushed."""
    return request.getfixturevalue("device" if request.param == "denormals" else "flushing_device")


@pytest.fixture(scope="session")
def shared_data():
    """``../shared/data`` beside the checkout; tests that need it skip when it is absent."""
    data = SHARED / "data"
    if not data.is_dir():
        pytest.skip(f"shared data not found at {data} (only developer machines and CI have it)")
    return data
