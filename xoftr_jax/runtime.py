"""Process-level settings for running the model: XLA:CPU compiler options, heap trimming,
huge pages for the heap, and resetting the peak-RSS meter.

Nothing here changes the model's mathematics: the compiler options change which
kernels compute it (convolutions, LLVM optimisation), hence float rounding only, and
the rest concerns how the process uses memory. JAX is imported only
where needed, so the benchmarks' PyTorch workers can use `reset_peak_rss`
without loading it.
"""
import ctypes
import ctypes.util
import functools
import os
import re
import sys
from typing import Mapping, Optional

# XLA:CPU gives convolutions to YNNPACK by default; its own (Eigen) kernels run
# this backbone's convolutions faster (the stride-2 ones about 3x), while
# YNNPACK keeps the dots (its bfloat16 dots are about 4x its float32 ones).
_CPU_COMPILER_OPTIONS = {'xla_cpu_experimental_ynn_fusion_type': 'LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT'}


@functools.cache
def _cpu_options_supported() -> bool:
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jnp  # pylint: disable=import-outside-toplevel
  try:
    jax.jit(lambda x: x + 1).lower(jnp.zeros(1)).compile(compiler_options=_CPU_COMPILER_OPTIONS)
  except (jax.errors.JaxRuntimeError, ValueError, RuntimeError):   # an XLA without the option
    return False
  return True


# A program that runs once (the fresh initialisation of a training state: ~1,000 small
# kernels, most of them threefry hashes, executed in milliseconds) gains nothing from
# LLVM's optimisation pipeline, which is most of its compile time on XLA:CPU:
# cpu_smoke's create_state compiled in 29 CPU s at the defaults and 10 CPU s with these
# (AMD EPYC). The values stay the same but for 1-ulp differences in 75 of 503 arrays
# (the truncated normals' erf_inv).
_CPU_RUN_ONCE_OPTIONS = {'xla_backend_optimization_level': 0,
                         'xla_llvm_disable_expensive_passes': True}


def compiler_options(backend: Optional[str] = None, runs_once: bool = False) -> dict:
  """XLA options for `jax.jit(..., compiler_options=...)` of the model on `backend`
  (default: JAX's default backend); `runs_once`: for a program that runs once (e.g. a
  training state's initialisation), no LLVM optimisation. Empty off CPU."""
  import jax  # pylint: disable=import-outside-toplevel
  if (backend or jax.default_backend()) != 'cpu':
    return {}
  if runs_once:
    return dict(_CPU_RUN_ONCE_OPTIONS)
  return dict(_CPU_COMPILER_OPTIONS) if _cpu_options_supported() else {}


def release_compile_memory() -> None:
  """Returns heap memory freed after an XLA compilation to the OS (glibc `malloc_trim`).

  Compiling the model leaves a few hundred MB of freed heap in the process;
  calling this between compiling and running keeps the first call's buffers
  from coming on top of it (peak RSS at 512x640 ~0.8 instead of ~1.1 GB).
  A no-op without glibc.
  """
  libc = ctypes.util.find_library('c')
  trim = getattr(ctypes.CDLL(libc), 'malloc_trim', None) if libc else None
  if trim is not None:
    trim(0)


# XLA:CPU allocates each execution's buffers afresh; glibc serves the large ones
# with a new mmap each time, so every step touches all of its temporaries as new
# 4-KiB pages. The tunable has glibc ask for transparent huge pages (madvise) on
# its mmaps: measured on the MIM fixture's update step (2.4 GB of temporaries,
# 2-core CPU, 4 runs each), 690k page faults and 1.4 s of system time per step
# fall to ~5k and 0.17 s, and the step takes 0.55x the wall time; same peak RSS
# (docs/performance.md).
HUGEPAGE_TUNABLE = 'glibc.malloc.hugetlb=1'
HUGEPAGE_SWITCH = 'XOFTR_HUGEPAGE_MALLOC'     # '0': never re-execute
_REEXECUTED = '_XOFTR_HUGEPAGE_REEXECUTED'    # set in the re-executed process (and its children)
_THP_MODE = '/sys/kernel/mm/transparent_hugepage/enabled'


def _thp_mode() -> str:
  """The kernel's transparent-huge-page mode ('always', 'madvise', 'never'); '' if unknown."""
  try:
    with open(_THP_MODE) as f:
      found = re.search(r'\[(\w+)\]', f.read())
  except OSError:
    return ''
  return found.group(1) if found else ''


def _glibc_version() -> tuple:
  try:
    found = re.fullmatch(r'glibc (\d+)\.(\d+).*', os.confstr('CS_GNU_LIBC_VERSION') or '')
  except (ValueError, OSError, AttributeError):   # not glibc, or no confstr (Windows)
    return ()
  return tuple(map(int, found.groups())) if found else ()


def hugepage_malloc_env(environ: Mapping[str, str] = os.environ, thp_mode: Optional[str] = None,
                        glibc: Optional[tuple] = None) -> Optional[dict]:
  """The environment to run this process again with `HUGEPAGE_TUNABLE` added to
  GLIBC_TUNABLES; None where that would change nothing or is not wanted: not
  glibc >= 2.35 (the tunable's first release), a kernel whose huge pages are
  'always' (already used) or 'never', the tunable already set, `XOFTR_HUGEPAGE_MALLOC=0`,
  or a process that is itself the re-execution (even if glibc dropped the tunable)."""
  tunables = environ.get('GLIBC_TUNABLES', '')
  if (environ.get(HUGEPAGE_SWITCH) == '0' or _REEXECUTED in environ
      or 'glibc.malloc.hugetlb' in tunables):
    return None
  thp_mode = _thp_mode() if thp_mode is None else thp_mode
  glibc = _glibc_version() if glibc is None else glibc
  if thp_mode != 'madvise' or not glibc or glibc < (2, 35):
    return None
  return dict(environ, GLIBC_TUNABLES=':'.join(filter(None, (tunables, HUGEPAGE_TUNABLE))),
              **{_REEXECUTED: '1'})


def _can_reexecute() -> bool:
  """A command that can run again as it started: a script file, `-m` or `-c`; not an
  interactive session (or `-i`), stdin as the program, or under a debugger or profiler."""
  if not getattr(sys, 'orig_argv', None) or not sys.argv:
    return False
  if sys.flags.interactive or sys.flags.inspect or hasattr(sys, 'ps1'):
    return False
  if sys.gettrace() is not None or sys.getprofile() is not None:
    return False
  return sys.argv[0] == '-c' or os.path.isfile(sys.argv[0])


def reexec_with_hugepage_malloc() -> None:
  """Runs this process's command again, at once, with `hugepage_malloc_env()` (nothing
  to do where that is None or the command cannot run again). For the command-line
  entry points only (train.py, `python -m xoftr_jax[.tools.train]`, the `xoftr-jax`
  command, tools/benchmark_train.py), before any work: the glibc tunable is read at
  process start, so it cannot be turned on from inside. The process id, arguments
  and open files stay; the program becomes `sys.executable`."""
  env = hugepage_malloc_env()
  if env is None or not _can_reexecute():
    return
  for stream in (sys.stdout, sys.stderr):
    try:
      stream.flush()
    except (AttributeError, OSError, ValueError):   # closed, or None (started with >&-)
      pass
  os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)


def reset_peak_rss() -> bool:
  """Sets the process's peak RSS (VmHWM in /proc/self/status) back to its current RSS, so
  a later VmHWM is the peak since now (Linux >= 4.0); False where that is not allowed."""
  try:
    with open('/proc/self/clear_refs', 'w') as f:
      f.write('5')
    return True
  except OSError:
    return False
