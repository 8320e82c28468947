"""Test setup: two CPU devices, strict rank promotion, and one compilation cache for the run.

The persistent compilation cache (``jax_compilation_cache_dir``) lives in a fresh temporary
folder for each test session: the many tests that build the same jitted functions (the VO
step, the renderer, the depth CNN's train step, the two-stack network at the smoke size) in
new closures retrace them but load XLA's compiled code instead of compiling it again. It is
the same executable, so results are bit for bit those of a fresh compilation; the two xdist
workers share it (what one compiled, the other loads); nothing is kept between sessions. Subprocesses started by tests do not inherit it (it is set through
``jax.config``, not the environment).

The VO's stereo search compiles one line-search program per buffer size of
``introspect_jax.vo.mapping.SEARCH_TIERS``; the suite compiles only the whole-image buffer
(``(1.0,)``), whose results the shipped tiers equal
(``tests/test_mapping.py::test_compacted_search_equals_the_whole_image_search`` sets its own
tiers, a superset of the shipped ones, and checks them against it). Subprocesses started by
tests keep the shipped tiers.
"""

import atexit
import os
import shutil
import tempfile

# Two host devices so that sharded code paths run on a laptop; must be set before jax imports.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import jax  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

# One cache for the xdist controller and its workers: the controller makes the folder before
# it starts the workers, which inherit its environment (and must not delete it on exit).
_ENV = "INTROSPECT_JAX_TEST_XLA_CACHE"
if os.environ.get(_ENV) and "PYTEST_XDIST_WORKER" in os.environ:
    _CACHE = os.environ[_ENV]
else:
    _CACHE = tempfile.mkdtemp(prefix="introspect-jax-xla-cache-")
    os.environ[_ENV] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

from introspect_jax.vo import mapping as _mapping  # noqa: E402

assert set(_mapping.SEARCH_TIERS) <= {0.25, 0.5, 1.0}, "update test_compacted_search's tiers"
_mapping.SEARCH_TIERS = (1.0,)
