"""Process-level settings (`xoftr_jax.runtime`): huge pages for the heap of the entry points;
the XLA codegen the parity checks compile with."""
import json
import os
import subprocess
import sys

import pytest

from xoftr_jax import runtime

GLIBC = (2, 36)


def test_hugepage_env_is_added_only_where_it_changes_something():
  env = runtime.hugepage_malloc_env({'PATH': '/bin'}, 'madvise', GLIBC)
  assert env == {'PATH': '/bin', 'GLIBC_TUNABLES': runtime.HUGEPAGE_TUNABLE,
                 runtime._REEXECUTED: '1'}   # pylint: disable=protected-access
  # Any other value of the user's switch leaves it on.
  assert runtime.hugepage_malloc_env({runtime.HUGEPAGE_SWITCH: '1'}, 'madvise', GLIBC)
  # Other tunables are kept, the new one appended.
  env = runtime.hugepage_malloc_env({'GLIBC_TUNABLES': 'glibc.malloc.arena_max=2'}, 'madvise', GLIBC)
  assert env['GLIBC_TUNABLES'] == f'glibc.malloc.arena_max=2:{runtime.HUGEPAGE_TUNABLE}'
  for environ, mode, glibc in [({}, 'always', GLIBC),      # the kernel already uses them
                               ({}, 'never', GLIBC),       # nothing to gain
                               ({}, '', GLIBC),            # no /sys entry (not Linux)
                               ({}, 'madvise', (2, 34)),   # before the tunable existed
                               ({}, 'madvise', ()),        # not glibc (musl, macOS)
                               ({'GLIBC_TUNABLES': 'glibc.malloc.hugetlb=0'}, 'madvise', GLIBC),
                               ({runtime.HUGEPAGE_SWITCH: '0'}, 'madvise', GLIBC),   # opted out
                               ({runtime._REEXECUTED: '1'}, 'madvise', GLIBC)]:  # pylint: disable=protected-access
    assert runtime.hugepage_malloc_env(environ, mode, glibc) is None, (environ, mode, glibc)


REEXEC = ('import os, sys; print(os.getpid(), sys.argv[1:], flush=True); '
          'from xoftr_jax import runtime; runtime.reexec_with_hugepage_malloc(); '
          'print(os.getpid(), sys.argv[1:], os.environ.get("GLIBC_TUNABLES"))')


def _needs_reexecution():
  env = runtime.hugepage_malloc_env(os.environ)
  if env is None:
    pytest.skip('this machine would not re-execute (huge pages not in madvise mode, not '
                'glibc >= 2.35, or the tunable already set)')
  return env


def test_reexecution_keeps_the_process_and_its_command_line():
  env = _needs_reexecution()
  out = subprocess.run([sys.executable, '-c', REEXEC, 'a b', '--flag'], capture_output=True,
                       text=True, check=True).stdout.splitlines()
  # Once before and once after the re-execution, which happens once (no loop).
  assert len(out) == 3, out
  pid = out[0].split()[0]
  assert out[0] == f"{pid} ['a b', '--flag']"
  assert out[1] == out[0]                       # the same process, the same arguments
  assert out[2] == f"{pid} ['a b', '--flag'] {env['GLIBC_TUNABLES']}"


def test_no_reexecution_where_the_command_cannot_run_again(tmp_path):
  """The program read from stdin is gone once read, an interactive session would lose
  its state, and a debugger or profiler would see the program start twice."""
  _needs_reexecution()
  script = tmp_path / 'script.py'
  script.write_text(REEXEC)
  for cmd, stdin in [([sys.executable, '-'], REEXEC),
                     ([sys.executable, '-i', str(script)], ''),
                     ([sys.executable, '-m', 'cProfile', str(script)], '')]:
    out = subprocess.run(cmd, input=stdin, capture_output=True, text=True, check=True).stdout
    lines = [l for l in out.splitlines() if l.split(' ')[0].isdigit()]
    # Two lines, not three, and the environment as it was.
    assert len(lines) == 2 and lines[1].endswith(f' {os.environ.get("GLIBC_TUNABLES")}'), (cmd, out)


def test_the_parity_codegen_is_xla_default(xla_default_codegen):
  """The parity checks compile with conftest's XLA_DEFAULT_CODEGEN while the rest of the
  suite runs unoptimised: those values must be XLA's own defaults (a jax upgrade that
  changed them would otherwise leave the parity checks on another LLVM codegen than
  users'). The convolution library is another matter: the checks run XLA's default
  (YNNPACK), the API and training `runtime.compiler_options()` (Eigen)."""
  env = {k: v for k, v in os.environ.items() if k != 'XLA_FLAGS'}
  code = ('import json; from jax._src.lib import _jax; '
          'd = _jax.CompileOptions().executable_build_options.debug_options; '
          f'print(json.dumps({{k: getattr(d, k) for k in {sorted(xla_default_codegen)!r}}}))')
  out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True,
                       check=True, timeout=300).stdout
  assert json.loads(out) == xla_default_codegen


def test_run_once_programs_skip_llvm_optimisation_on_cpu_only():
  assert runtime.compiler_options('cpu', runs_once=True) == {
      'xla_backend_optimization_level': 0, 'xla_llvm_disable_expensive_passes': True}
  assert runtime.compiler_options('gpu', runs_once=True) == {}
  assert runtime.compiler_options('tpu', runs_once=True) == {}
