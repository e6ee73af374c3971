import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# One compilation cache per test run, shared by its xdist workers and the CLI subprocesses they start (a fresh
# folder: no run reads another's programs).
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
_CACHE = os.path.join(tempfile.gettempdir(), f"jaxdrive-test-xla-{_RUN}")
os.environ.setdefault("JAXDRIVE_COMPILATION_CACHE", _CACHE)

from jaxdrive.cache import enable_compilation_cache  # noqa: E402  (does not import jax)

# on in the test processes too, before jax is imported: a program one worker (or command) compiled is read back by
# the others, whichever test runs first
enable_compilation_cache()


def pytest_sessionfinish(session, exitstatus):
    if not os.environ.get("PYTEST_XDIST_WORKER"):  # the controller (or a plain run) removes the run's folder
        shutil.rmtree(_CACHE, ignore_errors=True)


from hypothesis import settings  # noqa: E402

# make test draws the same examples every run (as tests/fuzz_helpers.py); make test-all (JAXDRIVE_FUZZ_EXAMPLES set)
# draws fresh ones
settings.register_profile("jaxdrive", deadline=None, max_examples=25, print_blob=True,
                          derandomize="JAXDRIVE_FUZZ_EXAMPLES" not in os.environ)
settings.load_profile("jaxdrive")
