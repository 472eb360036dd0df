"""Test configuration: one BLAS thread for numpy/hcipy (3-8x faster on these small grids), and a cache of
exported ONNX graphs of the session's own (LOWFC_CACHE_DIR, inherited by the processes the tests start)."""

import os

import pytest
from threadpoolctl import threadpool_limits


@pytest.fixture(autouse=True, scope="session")
def _one_blas_thread():
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(autouse=True, scope="session")
def _session_onnx_cache(tmp_path_factory):
    before = os.environ.get("LOWFC_CACHE_DIR")
    os.environ["LOWFC_CACHE_DIR"] = str(tmp_path_factory.mktemp("lowfc-cache"))
    yield
    if before is None:
        os.environ.pop("LOWFC_CACHE_DIR", None)
    else:
        os.environ["LOWFC_CACHE_DIR"] = before
