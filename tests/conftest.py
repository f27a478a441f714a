"""Test configuration: float64 everywhere (gradient checks need it), shared scenes.

Tests that check float32 behaviour cast explicitly (``scene.astype(jnp.float32)``); the CLI
tests run in subprocesses, which use the library's float32 default.
"""

import jax
import pytest

jax.config.update("jax_enable_x64", True)

from tests import helpers  # noqa: E402


@pytest.fixture(scope="session")
def example_scene():
    """The SPEC section 6 scene at 48 x 36: a red sphere over a floor, point + directional."""
    return helpers.example_scene(width=48, height=36)
