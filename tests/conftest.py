"""Shared test setup."""
import pytest
from threadpoolctl import threadpool_limits


@pytest.fixture(autouse=True, scope="session")
def _one_blas_thread():
    # The test matrices are small: on a 2-core CI machine, BLAS thread start-up and contention
    # cost far more than they give.
    with threadpool_limits(1, "blas"):
        yield
