"""Test configuration: one BLAS thread for numpy/hcipy (3-8x faster on these small grids)."""

import pytest
from threadpoolctl import threadpool_limits


@pytest.fixture(autouse=True, scope="session")
def _one_blas_thread():
    with threadpool_limits(limits=1, user_api="blas"):
        yield
