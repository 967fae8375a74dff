import pytest
import torch

from ftadp_torch.toolchain import compiler_missing

torch.set_default_dtype(torch.float64)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def pytest_collection_modifyitems(config, items):
    """``@pytest.mark.compiler``: the test runs ``torch.compile`` on the CPU; where this
    machine cannot build its code (no C++ compiler, no Python headers) it is skipped
    with that reason, listed by ``-ra``."""
    reason = compiler_missing("cpu")
    if reason is None:
        return
    skip = pytest.mark.skip(reason=f"needs torch.compile on the CPU: {reason}")
    for item in items:
        if "compiler" in item.keywords:
            item.add_marker(skip)
