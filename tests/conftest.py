"""Shared test setup.

The variant is chosen once per session: ``llvm_ad_rgb`` by default, or the one named by the
environment variable ``MI_SVBRDF_TEST_VARIANT`` (e.g. ``cuda_ad_rgb`` on a GPU machine). Tests
never depend on the order they run in; random inputs come from the seeded ``rng`` fixture.
"""
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # see mi_svbrdf/cli/common.py

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

VARIANT = os.environ.get("MI_SVBRDF_TEST_VARIANT", "llvm_ad_rgb")
mi.set_variant(VARIANT)
dr.set_thread_count(int(os.environ.get("MI_SVBRDF_THREADS", "2")))

import mi_svbrdf  # noqa: E402

mi_svbrdf.register()

#: Folder with the shared test data when the checkout sits next to ../shared (CI has it).
SHARED = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "shared"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def variant():
    return VARIANT


@pytest.fixture(scope="module", autouse=True)
def variant_caches_flushed():
    """The variant, with Dr.Jit's kernel and memory caches flushed after each test module, so
    that no module runs on kernels or allocations another one left behind."""
    yield VARIANT
    if os.environ.get("MI_SVBRDF_TEST_KEEP_CACHES"):
        return
    dr.sync_thread()
    dr.flush_kernel_cache()
    dr.flush_malloc_cache()
