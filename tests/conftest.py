"""Shared fixtures: one real local Ray for the whole session (2 CPUs, as on CI)."""
import pytest
import ray


@pytest.fixture(scope="session")
def ray_session():
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False)
    yield ray
    # left running for later test modules; pytest's exit shuts it down
