import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # gymnasium's pygame renders headless (references in the tests)

# Most of the suite's time is XLA compiling small programs. The tests check numbers, not
# speed: compile without LLVM's optimisations, and with XLA's older elemental emitters
# rather than its MLIR fusion emitters, which take two to three times longer to compile
# a trainer here (IEEE semantics either way; no fast-math). Subprocesses inherit them.
_QUICK_COMPILE = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_QUICK_COMPILE}".strip()

# One persistent compilation cache for this pytest run, shared by both xdist workers and
# every subprocess they start (the CLI tests compile the same trainer several times: a
# run, its resume, the uninterrupted reference). Keyed by the run's id, so that a run
# never reads another run's cache; JAX keys entries by the program, its flags (XLA_FLAGS
# included) and the backend, so a hit is the same executable.
_run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or f"pid{os.getpid()}"
_CACHE = os.path.join(tempfile.gettempdir(), f"ceril_jax_tests_{_run}")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")


def pytest_sessionfinish(session):
    if not hasattr(session.config, "workerinput"):  # the controller, after every worker
        import shutil

        shutil.rmtree(_CACHE, ignore_errors=True)  # ours only, never a cache the user set


LONGEST = ("test_devices.py", "test_distributed.py")  # a minute or so each, in subprocesses


def pytest_collection_modifyitems(items):
    """The longest tests first, then the other slow ones (training through the CLI or in
    subprocesses): xdist's two workers then end on short tests together instead of one
    waiting out a long one."""
    items.sort(key=lambda item: 0 if item.path.name in LONGEST else 1 if item.get_closest_marker("slow") else 2)
