"""``jit``: ``equinox.filter_jit`` with the compiler options every entry point uses.

``xla_cpu_prefer_vector_width = 512`` lets XLA:CPU emit 512-bit vector code on CPUs with
AVX-512 (its default is 256 bits); the renderer's elementwise loops run ~1.3-1.5x faster
(``benchmarks/render_bench.py``). Other CPUs ignore the option, and it is passed only when
the default backend is the CPU. It is set per compiled function, not through
``XLA_FLAGS``, so importing the package changes no global configuration.

JAX accepts compiler options only on a top-level ``jit``, so a function decorated here
compiles with them when called with concrete arrays, and is a plain ``filter_jit`` when
called inside another trace (a user's ``jit``, ``vmap`` or ``grad``), where its body is
inlined into the caller's program: that program decides the options.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax

COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}

try:  # JAX's own "not inside any trace" test (private; the fallback below covers its loss)
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:  # pragma: no cover
    _trace_state_clean = None


def _traced(tree) -> bool:
    """Whether this call happens inside another trace: an argument is a tracer, or JAX's
    trace state is not clean (a function closing over concrete values, called in a
    user's ``jit``)."""
    if _trace_state_clean is not None:
        return not _trace_state_clean()  # also covers traced arguments
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def jit(fun=None, *, arrays_only: bool = False, **kwargs):
    """``eqx.filter_jit(fun, **kwargs)``, with :data:`COMPILER_OPTIONS` at top level.

    ``arrays_only``: every leaf of every argument is an array or a number (a scene), so
    plain ``jax.jit`` serves (its C++ dispatch costs ~10 us against filter_jit's ~100 us
    of Python per call; numbers become traced values instead of compile-time constants).
    """
    if fun is None:
        return lambda f: jit(f, arrays_only=arrays_only, **kwargs)
    make = jax.jit if arrays_only else eqx.filter_jit
    # Inside another jit the body is inlined into the caller's program: as a nested call
    # JAX's reverse mode of the renderer's blocks of rows (lax.map + checkpoint) keeps
    # ~1.4x more work at 512^2. Outside any jit (a user's eager vmap or grad) it compiles.
    plain = jax.jit(fun, inline=True, **kwargs) if arrays_only else make(fun, **kwargs)
    tuned = []  # made on the first top-level call, once the backend is known

    @functools.wraps(fun)
    def call(*args, **kw):
        if _traced((args, kw)):
            return plain(*args, **kw)
        if not tuned:
            cpu = jax.default_backend() == "cpu"
            tuned.append(make(fun, compiler_options=COMPILER_OPTIONS, **kwargs) if cpu
                         else plain)
        try:
            return tuned[0](*args, **kw)
        except ValueError as exc:  # nested after all (a trace _traced could not see)
            if "compiler_options" not in str(exc):
                raise
            return plain(*args, **kw)

    return call
