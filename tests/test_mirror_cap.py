"""A cosine that rounds to 1 (a mirror-aligned pixel) is the power's maximum: no gradient
of alpha times its rounding noise, and no NaN at huge shininess or spot exponents."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import diffphong as dp

_TEXT = """
[camera]
eye = [0, 0, 4]
target = [0, 0, 0]
up = [0, 1, 0]
fov_y = 60
width = 3
height = 3
[render]
clamp = false
model = "{model}"
[materials.m]
ka = 0.1
kd = 0.5
ks = 0.5
alpha = 8
[[planes]]
equation = [0, 0, 1, 0]
material = "m"
[[lights]]
type = "{kind}"
position = [0, 0, 1]
{cone}diffuse = 1
specular = 20
"""


@pytest.mark.parametrize("dtype, big", [(jnp.float32, 1e30), (jnp.float32, 3e37),
                                        (jnp.float64, 1e100), (jnp.float64, 1e307)])
@pytest.mark.parametrize("model", ["phong", "blinn-phong"])
@pytest.mark.parametrize("kind", ["point", "spot"])
def test_gradient_at_a_mirror_aligned_pixel_does_not_scale_with_the_shininess(
        dtype, big, model, kind):
    # The centre ray hits the origin straight below the light: r.v = n.h = -l.s = 1
    # exactly, S = spot = 1 at any power, and the centre pixel is kd + 20 ks over q^2 = 1.
    cone = "direction = [0, 0, -1]\ncutoff = 30\nexponent = 8\n" if kind == "spot" else ""
    scene = dp.loads_scene(_TEXT.format(model=model, kind=kind, cone=cone)).astype(dtype)
    scene = eqx.tree_at(lambda s: s.materials.alpha, scene, jnp.full((1,), big, dtype))
    if kind == "spot":
        scene = eqx.tree_at(lambda s: s.lights.exponent, scene, jnp.full((1,), big, dtype))
    grad = eqx.filter_grad(lambda s: jnp.sum(dp.render(s)[1, 1]))(scene)
    np.testing.assert_allclose(np.asarray(dp.render(scene))[1, 1], 0.5 + 0.5 * 20, rtol=1e-6)
    # d/d light: -2 (kd + 20 ks) per channel along z (the inverse square law), 0 across
    np.testing.assert_allclose(np.asarray(grad.lights.position)[0], [0, 0, -3 * 2 * 10.5],
                               atol=1e-3)
    # moving the eye keeps the centre ray on the mirror point at first order
    np.testing.assert_allclose(np.asarray(grad.camera.eye), 0.0, atol=1e-3)
