"""Shared test fixtures: where ../shared is, and skipping cleanly without it.

The suite compiles many XLA programs; most of its time is compilation. To keep
it short:
* one persistent XLA compilation cache per session (a temporary directory,
  removed at the end; set JAX_COMPILATION_CACHE_DIR to keep one across runs):
  identical programs compiled again by another test, module or subprocess
  (train.py, the export script) are read back instead of compiled. The
  summary line `XLA cache: ...` says how many compilations it saved;
* compiled models are shared through module- or session-scoped fixtures;
* the few end-to-end runs (train.py, several processes) are marked `slow`:
  `python -m pytest -q -m "not slow"` is the quick subset (CI runs them all).
With `-q` pytest prints one dot per finished test.
"""
import collections
import gc
import importlib.util
import os
import pathlib
import shutil
import tempfile

import pytest

# Set before anything imports jax; the subprocesses the tests start inherit them.
_OWN_CACHE = None
if 'JAX_COMPILATION_CACHE_DIR' not in os.environ:
  _OWN_CACHE = os.environ['JAX_COMPILATION_CACHE_DIR'] = tempfile.mkdtemp(prefix='xoftr_xla_cache_')
# Cache every program, not only those that took over 1 s to compile (JAX's
# default, which on a loaded machine would depend on the load).
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0')
_CACHE_EVENTS = collections.Counter()

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get('XOFTR_SHARED', REPO.parent / 'shared'))
FIXTURES = SHARED / 'fixtures' / 'reference'
DATA = SHARED / 'data'


def _require(path: pathlib.Path) -> pathlib.Path:
  if not path.exists():
    if os.environ.get('XOFTR_REQUIRE_SHARED'):
      pytest.fail(f'{path} is absent but XOFTR_REQUIRE_SHARED is set (CI must not pass by skipping)')
    pytest.skip(f'{path} is absent (it lives beside the repository as ../shared; '
                'set XOFTR_SHARED to point elsewhere)')
  return path


@pytest.fixture(scope='session')
def fixtures_dir() -> pathlib.Path:
  """`../shared/fixtures/reference`: golden data from the official model."""
  return _require(FIXTURES)


@pytest.fixture(scope='session')
def data_dir() -> pathlib.Path:
  """`../shared/data`: real visible/thermal images (RoadScene, METU samples)."""
  return _require(DATA)


@pytest.fixture(scope='module')
def small_config():
  """configs/xoftr_small.py: the configuration of the training fixtures."""
  from xoftr_jax.configs import xoftr_small  # pylint: disable=import-outside-toplevel
  return xoftr_small.get_config()


@pytest.fixture(scope='module')
def train_step(fixtures_dir):
  """The official training step's arrays (`train_step.npz`)."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  return dict(np.load(fixtures_dir / 'train_step.npz'))


@pytest.fixture(scope='session')
def load_tool():
  """`load_tool(name)` -> the module `tools/<name>.py` (the tools are scripts, not a package)."""
  def load(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / 'tools' / f'{name}.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
  return load


def pytest_configure(config):
  config.addinivalue_line('markers', 'slow: an end-to-end run (train.py, several processes); '
                          'the quick subset is -m "not slow"')
  import jax  # pylint: disable=import-outside-toplevel
  jax.monitoring.register_event_listener(lambda event, **_: _CACHE_EVENTS.update([event]))
  jax.monitoring.register_event_duration_secs_listener(
      lambda event, secs, **_: _CACHE_EVENTS.update({event: secs}))


@pytest.fixture(autouse=True, scope='module')
def _release_compiled_programs():
  """After each module: drop its compiled programs and return the freed heap to the OS,
  so that executables of earlier files do not add up (a later identical program is
  read back from the persistent cache)."""
  yield
  import jax  # pylint: disable=import-outside-toplevel
  from xoftr_jax import runtime  # pylint: disable=import-outside-toplevel
  jax.clear_caches()
  gc.collect()
  runtime.release_compile_memory()


def pytest_terminal_summary(terminalreporter):
  prefix = '/jax/compilation_cache/'
  hits, written = _CACHE_EVENTS[prefix + 'cache_hits'], _CACHE_EVENTS[prefix + 'cache_misses']
  saved = _CACHE_EVENTS[prefix + 'compile_time_saved_sec']
  terminalreporter.write_line(f'XLA cache (this process): {hits} programs read back '
                              f'(~{saved:.0f} s of compilation saved), {written} compiled and written')


def pytest_unconfigure(config):
  if _OWN_CACHE:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)
