"""Shared fixtures: x64, strict rank promotion, the shared data folder, jitted callables."""

from __future__ import annotations

import gc
import os
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# ../shared/data beside the checkout, or $APJ_DATA_DIR (as paper_figs reads it).
DATA_DIR = Path(
    os.environ.get("APJ_DATA_DIR", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)
IN_CI = os.environ.get("CI", "").lower() == "true"

# Tolerances keyed by dtype, as in jaxlie/tinygp tests.
TOL = {
    np.dtype("float32"): dict(rtol=1e-5, atol=1e-5),
    np.dtype("float64"): dict(rtol=1e-10, atol=1e-10),
}


def require_data(path: Path) -> Path:
    """`path` if it exists; else skip (locally) or fail (under CI=true)."""
    if path.exists():
        return path
    message = f"shared data not found at {path} (expected ../shared/data beside the checkout)"
    if IN_CI:
        pytest.fail(message + "; CI must have it")
    pytest.skip(message)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return require_data(DATA_DIR)


@pytest.fixture(scope="session")
def maps_dir(data_dir: Path) -> Path:
    return require_data(data_dir / "maps")


@pytest.fixture
def x64():
    """Run the test with 64-bit floats (the default here; kept explicit for precision tests)."""
    with jax.enable_x64(True):
        yield


@pytest.fixture(params=["eager", "jit"])
def maybe_jit(request):
    """Each public function run unjitted and jitted."""
    if request.param == "jit":
        return lambda f, **kw: jax.jit(f, **kw)
    return lambda f, **kw: f


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """Drop every compiled program after each test module.

    Each XLA:CPU executable keeps a few memory mappings for its JIT-compiled code, and a test
    worker compiles thousands of programs: without this, one xdist worker passes the kernel's
    `vm.max_map_count` (65,530) half-way through the suite and LLVM fails with "Cannot
    allocate memory". Module-level jitted callables recompile when a later module calls them.
    """
    yield
    jax.clear_caches()
    gc.collect()
