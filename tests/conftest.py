"""Shared test setup: fast XLA CPU compiles, fixture paths and loaders."""

import os

# Must happen before jax is imported anywhere. LLVM optimisation level 0 halves XLA:CPU
# compile times of the tiny models (compiles dominate the suite); numerics are unchanged.
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=0")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The persistent compilation cache is on by default for users; tests stay hermetic (each
# test that wants it names its own directory, tests/test_compile_cache.py).
os.environ.setdefault("UNIDEPTH_JAX_CACHE", "off")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# Bad-input property tests (tests/test_fuzz_*.py, helpers in tests/_fuzz.py). "ci", the
# default, is fast and reproducible: few examples per property, derandomized (the same
# inputs every run) and no example database. `--hypothesis-profile=long` tries 25x as many,
# drawn at random: the longer run in the README ("Bad input").
settings.register_profile(
    "ci",
    max_examples=10,
    derandomize=True,
    database=None,
    deadline=None,
    print_blob=True,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.function_scoped_fixture,
        HealthCheck.data_too_large,
    ],
)
settings.register_profile("long", settings.get_profile("ci"), max_examples=250, derandomize=False)
settings.load_profile("ci")

FIXTURES = Path(__file__).parent / "fixtures"
DATA = Path(__file__).parent / "data"


def fixture_path(*parts: str) -> Path:
    """Path under tests/fixtures; fail (never skip) with a clear message if it is missing."""
    p = FIXTURES.joinpath(*parts)
    if not p.exists():
        pytest.fail(
            f"fixture {p} is missing: copy it from ../shared/fixtures "
            "(see tests/fixtures/README.md)"
        )
    return p


def load_npz(*parts: str) -> dict[str, np.ndarray]:
    """Load a fixture .npz into a dict."""
    with np.load(fixture_path(*parts)) as z:
        return {k: z[k] for k in z.files}


def nhwc(x: np.ndarray) -> np.ndarray:
    """NCHW -> NHWC."""
    return np.moveaxis(x, 1, -1)


def rel_err(ours, ref) -> float:
    """max |ours - ref| / max |ref| (the parity measure of the issues)."""
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"shape {ours.shape} != reference {ref.shape}"
    return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-30))


PARITY_TOL = 1e-4  # max |ours - ref| <= 1e-4 * max |ref| per array, float32


@pytest.fixture(scope="session")
def tiny_a():
    """(config, params) of the tiny_a fixture model, loaded through from_pretrained's path."""
    from unidepth_jax import checkpoints

    cfg, params, _ = checkpoints.load_official(fixture_path("tiny_a"))
    return cfg, params


@pytest.fixture(scope="session")
def tiny_c():
    """(config, params) of the tiny_c (ConvNeXt) fixture model."""
    from unidepth_jax import checkpoints

    cfg, params, _ = checkpoints.load_official(fixture_path("tiny_c"))
    return cfg, params


def pytest_collection_modifyitems(config, items):
    """Start the longest tests first: under `-n 2 --dist worksteal` a 10-minute test collected
    last (test_multihost sorts late) ran alone at the end while the other worker sat idle."""
    items.sort(key=lambda item: item.get_closest_marker("longest") is None)
