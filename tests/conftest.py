"""Shared test fixtures: where ../shared is, and skipping cleanly without it.

The suite compiles many XLA programs; most of its time is compilation. To keep
it short:
* one persistent XLA compilation cache per session (a temporary directory,
  removed at the end; set JAX_COMPILATION_CACHE_DIR to keep one across runs):
  identical programs compiled again by another test, module or subprocess
  (train.py, the export script) are read back instead of compiled. The
  summary line `XLA cache: ...` says how many programs it read back;
* compiled models are shared through module- or session-scoped fixtures;
* the few end-to-end runs (train.py, several processes) are marked `slow`:
  `python -m pytest -q -m "not slow"` is the quick subset (CI runs them all);
* XLA's LLVM back end runs unoptimised (FAST_COMPILE, below) unless XLA_FLAGS is set:
  the same HLO programs, compiled faster and run slower, a net gain at test shapes
  (the whole suite, idle, fresh clone: 0.73x the wall time, 0.67x the CPU time; docs/testing.md).
  The parity checks compile their programs at XLA's default codegen all the same, with
  the model's XLA options (`parity_compiler_options`), what users run: unoptimised, a float32 gradient of the
  MIM step was measured 1.6x its tolerance off on an AMD EPYC (0.16x at the defaults).
  `XLA_FLAGS= python -m pytest` runs the whole suite at XLA's defaults.
With `-q` pytest prints one dot per finished test. `XOFTR_TEST_PROFILE=1` adds a
table of CPU time (user + sys of pytest and the subprocesses it waited for), of
it pytest's own compile time (tracing, lowering, XLA; wall s), and
peak RSS per test file (pytest's own, and an upper bound on its largest subprocess's)
to the summary: the figures of docs/testing.md. It resets the
process's peak-RSS counter before each test, so a `/usr/bin/time` around such a
run reports only the last test's peak.
"""
import collections
import gc
import importlib.util
import os
import pathlib
import resource
import shutil
import tempfile

import pytest

# Set before anything imports jax; the subprocesses the tests start inherit them.
_OWN_CACHE = None
if 'JAX_COMPILATION_CACHE_DIR' not in os.environ:
  _OWN_CACHE = os.environ['JAX_COMPILATION_CACHE_DIR'] = tempfile.mkdtemp(prefix='xoftr_xla_cache_')
# FAST_COMPILE's XLA debug options, and the values XLA gives them by default.
_FAST_CODEGEN = {'xla_backend_optimization_level': 0, 'xla_llvm_disable_expensive_passes': True}
XLA_DEFAULT_CODEGEN = {'xla_backend_optimization_level': 3, 'xla_llvm_disable_expensive_passes': False}
# Every option FAST_COMPILE changes is reset for the parity checks (test_runtime checks the values).
assert set(_FAST_CODEGEN) == set(XLA_DEFAULT_CODEGEN), 'FAST_COMPILE and XLA_DEFAULT_CODEGEN name other options'
FAST_COMPILE = ' '.join(f'--{k}={str(v).lower()}' for k, v in _FAST_CODEGEN.items())
_OWN_FLAGS = 'XLA_FLAGS' not in os.environ
os.environ.setdefault('XLA_FLAGS', FAST_COMPILE)
# Cache every program, not only those that took over 1 s to compile (JAX's
# default, which on a loaded machine would depend on the load).
os.environ.setdefault('JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS', '0')
_CACHE_EVENTS = collections.Counter()
_PROFILE = collections.defaultdict(lambda: [0.0, 0.0, 0.0, 0.0, 0.0]) if os.environ.get(
    'XOFTR_TEST_PROFILE') else None   # file -> [own CPU s, children CPU s, own peak MB, child peak MB,
                                      #          pytest's XLA compile s]
_COMPILE_EVENTS = ('/jax/core/compile/jaxpr_trace_duration',
                   '/jax/core/compile/jaxpr_to_mlir_module_duration',
                   '/jax/core/compile/backend_compile_duration')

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


@pytest.fixture(scope='session')
def parity_compiler_options():
  """XLA options for the parity checks' programs, what users run: the model's own
  (`runtime.compiler_options`: on CPU, Eigen convolutions, as the API and training
  compile), and XLA's default codegen where this file made the rest of the suite compile
  unoptimised (FAST_COMPILE); where XLA_FLAGS was set, its codegen applies."""
  from xoftr_jax import runtime  # pylint: disable=import-outside-toplevel
  return dict(XLA_DEFAULT_CODEGEN if _OWN_FLAGS else {}, **runtime.compiler_options())


@pytest.fixture(scope='session')
def xla_default_codegen():
  """The values of FAST_COMPILE's options in XLA's default DebugOptions, as written here
  (test_runtime checks them against XLA's own)."""
  return dict(XLA_DEFAULT_CODEGEN)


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


def _release_compiled_programs():
  """Drops this process's compiled programs and returns the freed heap to the OS (a
  later identical program is read back from the persistent cache)."""
  import jax  # pylint: disable=import-outside-toplevel
  from xoftr_jax import runtime  # pylint: disable=import-outside-toplevel
  jax.clear_caches()
  gc.collect()
  runtime.release_compile_memory()


@pytest.fixture(autouse=True, scope='module')
def _release_after_each_module():
  """So that the executables of earlier files do not add up."""
  yield
  _release_compiled_programs()


@pytest.fixture(autouse=True)
def _release_before_subprocess_runs(request):
  """Before a `slow` test (train.py and other model processes): pytest's own compiled
  programs and freed heap go first, so they do not sit beside the subprocess's
  (test_training.py, session of 2026-12-22: pytest held 2.25 GB beside a 2 GB child)."""
  if request.node.get_closest_marker('slow'):
    _release_compiled_programs()


def _usage():
  own, kids = (resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
  return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime, kids.ru_maxrss / 1024


def _peak_rss_mb(reset: bool = False) -> float:
  """This process's peak RSS (VmHWM, MB); `reset` restarts it from the current RSS."""
  if reset:
    with open('/proc/self/clear_refs', 'w') as f:
      f.write('5')
    return 0.0
  with open('/proc/self/status') as f:
    return next(int(line.split()[1]) for line in f if line.startswith('VmHWM')) / 1024


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
  """With XOFTR_TEST_PROFILE: adds each test's CPU time and peak RSS (setup and teardown,
  i.e. the shared fixtures, included) to its file's row."""
  if _PROFILE is None:
    yield
    return
  _peak_rss_mb(reset=True)
  own0, kids0, kids_peak0 = _usage()
  compile0 = sum(_CACHE_EVENTS[e] for e in _COMPILE_EVENTS)
  yield
  own1, kids1, kids_peak1 = _usage()
  row = _PROFILE[item.nodeid.split('::')[0]]
  row[0] += own1 - own0
  row[1] += kids1 - kids0
  row[4] += sum(_CACHE_EVENTS[e] for e in _COMPILE_EVENTS) - compile0
  row[2] = max(row[2], _peak_rss_mb())
  # RUSAGE_CHILDREN keeps the largest child so far; a forked child's count starts from the
  # parent's RSS at the fork, so this is an upper bound on the subprocess itself.
  if kids_peak1 > kids_peak0:
    row[3] = max(row[3], kids_peak1)


def pytest_terminal_summary(terminalreporter):
  prefix = '/jax/compilation_cache/'
  hits, written = _CACHE_EVENTS[prefix + 'cache_hits'], _CACHE_EVENTS[prefix + 'cache_misses']
  # JAX records "saved" as the stored compile time (whole seconds, so 0 for most programs)
  # minus the read time, hence negative sums: give the two terms instead.
  read = _CACHE_EVENTS[prefix + 'cache_retrieval_time_sec']
  compiled = _CACHE_EVENTS[prefix + 'compile_time_saved_sec'] + read
  terminalreporter.write_line(f'XLA cache (this process): {hits} programs read back in {read:.0f} s '
                              f'(their compilations had taken >= {compiled:.0f} s), '
                              f'{written} compiled and written')
  if _PROFILE:
    terminalreporter.write_line('CPU s (all, of it subprocesses)  pytest compile s  '
                                'peak RSS MB (pytest, largest subprocess)  file')
    for name, (own, kids, peak, kid_peak, comp) in sorted(_PROFILE.items(),
                                                           key=lambda kv: -sum(kv[1][:2])):
      terminalreporter.write_line(f'{own + kids:8.1f} {kids:7.1f} {comp:7.1f} {peak:6.0f} '
                                  f'{kid_peak:6.0f}  {name}')
    own, kids, _ = _usage()
    terminalreporter.write_line(f'{own + kids:8.1f} CPU s for the whole session, collection included '
                                f'({(own + kids) / 60:.1f} min); peak RSS of one process '
                                f'{max(max(r[2], r[3]) for r in _PROFILE.values()):.0f} MB; '
                                f'pytest compiled for {sum(r[4] for r in _PROFILE.values()):.0f} s')


def pytest_unconfigure(config):
  if _OWN_CACHE:
    shutil.rmtree(_OWN_CACHE, ignore_errors=True)
