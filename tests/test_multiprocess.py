"""train.py in 2 local processes: jax.distributed on 127.0.0.1, CPU (gloo), as the README documents.

Three launches one after the other (2 processes at a time, which keeps the peak
memory at two processes'), each 2 processes x 1 CPU device, global batch 2:
* matching (`configs/cpu_smoke.py`) with validation and a best checkpoint
  (every process evaluates its share of the pairs and saves; the deadlock of
  #17 was process 0 saving alone);
* MIM (`configs/cpu_smoke.py:pretrain`) with its reconstruction pictures (the
  picture forward runs on every process; process 0 reads its own examples).
Both finish and their processes agree on the loss; the matching run then resumes
from the checkpoint it wrote (per-process iterator states, counts checked: the
same code for either objective, so the MIM run is not resumed too, which would
cost one more launch). A deadlock fails the test at its timeout instead of
hanging CI.

Kept small (64-px images, a 1-layer-pair transformer, 2 + 1 steps, and the
suite's XLA_FLAGS, conftest's FAST_COMPILE unless set: compile time dominates). Process 0 reads the
compilation cache on resuming; process 1 compiles again: JAX writes process 0's
programs only, and process 1's cache keys differ anyway (JAX_DEBUG_LOG_MODULES=
jax._src.cache_key, session of 2026-12-15: the accelerator-config fingerprint, the
compile options and the IR of 32 of 50 programs differ between the two processes).
JAX_SHARE_BINARY_BETWEEN_HOSTS (process 0 compiles the programs
spanning both processes and sends them to process 1) was tried: the first
matching run hung, both processes idle in a futex wait after process 0's compile.
"""
import json
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

from tests.test_training import REPO, write_pairs

pytestmark = pytest.mark.slow   # 6 train.py processes: the quick subset (-m 'not slow') skips it

# Per launch: a deadlock fails here instead of hanging CI (raise it on a loaded machine).
TIMEOUT_S = int(os.environ.get('XOFTR_MULTIPROCESS_TIMEOUT_S', 420))


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(('127.0.0.1', 0))
    return s.getsockname()[1]


def _flags(root, workdir, config, steps):
  data = ['train'] + (['val'] if ':pretrain' not in config else [])
  flags = ['--config', str(REPO / config), '--workdir', str(workdir),
           f'--config.total_steps={steps}', '--config.log_every_steps=1',
           '--config.checkpoint_every_steps=2', "--config.model.coarse.layer_names=('self','cross')"]
  for split in data:
    flags += [f'--config.data.{split}.sources.roadscene.root={root}',
              f'--config.data.{split}.sources.roadscene.num_test=2',
              f'--config.data.{split}.sources.roadscene.resize=64']
  if ':pretrain' not in config:
    flags += ['--config.eval.every_steps=2', '--config.eval.max_pairs=2']
  else:   # 16 patches of 16 px, 5 masked per image: the mask-sized window slots (mim.py)
    flags += ['--config.model.pretrain_patch_size=16',
              '--config.data.train.sources.roadscene.mim_patch_size=16']
  return flags


def _start(flags, cache_dir, log_prefix):
  """Both processes of one run -> [Popen, Popen]; their output goes to `log_prefix`.{0,1}.log."""
  port = _free_port()
  env = dict(os.environ, JAX_PLATFORMS='cpu', JAX_COORDINATOR_ADDRESS=f'127.0.0.1:{port}',
             JAX_NUM_PROCESSES='2', JAX_COMPILATION_CACHE_DIR=str(cache_dir),
             PYTHONUNBUFFERED='1')
  procs = []
  for i in range(2):
    with open(f'{log_prefix}.{i}.log', 'w') as log:
      procs.append(subprocess.Popen([sys.executable, str(REPO / 'train.py'), *flags], cwd=REPO,
                                    env=dict(env, JAX_PROCESS_ID=str(i)), stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True))
    procs[-1].log = f'{log_prefix}.{i}.log'
  return procs


def _finish(runs: dict) -> dict:
  """Waits for every process of every run; kills them all at the deadline."""
  deadline = time.time() + TIMEOUT_S
  while time.time() < deadline and any(p.poll() is None for ps in runs.values() for p in ps):
    time.sleep(0.5)
  hung = [name for name, ps in runs.items() if any(p.poll() is None for p in ps)]
  for ps in runs.values():
    for p in ps:
      if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)   # its own session: the process and its children
  for ps in runs.values():
    for p in ps:
      p.wait()
  outputs = {name: [pathlib.Path(p.log).read_text() for p in ps] for name, ps in runs.items()}
  assert not hung, f'{hung} did not finish in {TIMEOUT_S} s (deadlock?):\n' + '\n'.join(
      f'--- {name} process {i}\n{out[-3000:]}' for name in hung for i, out in
      enumerate(outputs[name]))
  for name, ps in runs.items():
    for i, p in enumerate(ps):
      assert p.returncode == 0, f'{name} process {i} exit {p.returncode}:\n{outputs[name][i][-4000:]}'
  return outputs


def _finished(output: str) -> dict:
  line = [l for l in output.splitlines() if l.startswith('finished:')][-1]
  return dict(re.findall(r'([\w/@]+)=([^,\s]+)', line))


def test_two_processes_train_validate_picture_and_resume(tmp_path):
  root = write_pairs(tmp_path / 'pairs')
  cache = tmp_path / 'xla_cache'
  configs = {'matching': 'configs/cpu_smoke.py', 'mim': 'configs/cpu_smoke.py:pretrain'}
  first = {name: _finish({name: _start(_flags(root, tmp_path / name, config, 2), cache,
                                        tmp_path / f'{name}_first')})[name]
           for name, config in configs.items()}
  for name, (out0, out1) in first.items():
    a, b = _finished(out0), _finished(out1)
    assert a['step'] == b['step'] == '2', (name, a, b)
    assert a['loss'] == b['loss'], (name, a, b)      # one replicated loss
  matching = _finished(first['matching'][0])
  assert matching['val/num_pairs'] == '2'             # one pair per process, gathered
  assert [p.name for p in (tmp_path / 'matching' / 'best').iterdir()] == ['2']
  saved = json.loads((tmp_path / 'matching' / 'checkpoints' / '2' / 'data' / 'metadata').read_text())
  assert saved['process_count'] == 2 and saved['worker_count'] == 0
  assert len(saved['processes']) == 2
  events = {name: b''.join(p.read_bytes() for p in (tmp_path / name / 'tensorboard').iterdir())
            for name in configs}
  assert b'val/matches_0' in events['matching'] and b'train/mim_image0' in events['mim']

  again = _finish({'matching': _start(_flags(root, tmp_path / 'matching', configs['matching'], 3),
                                      cache, tmp_path / 'matching_resumed')})
  for name, (out0, out1) in again.items():
    assert 'resumed from step 2' in out0 and 'resumed from step 2' in out1, (name, out0[-2000:])
    a, b = _finished(out0), _finished(out1)
    assert a['step'] == b['step'] == '3' and a['loss'] == b['loss'], (name, a, b)
    assert sorted(p.name for p in (tmp_path / name / 'checkpoints').iterdir()) == ['2', '3']
  for name, outputs in (('first', first), ('resumed', again)):   # shown by pytest -rP
    for run, (out0, out1) in outputs.items():
      for i, out in enumerate((out0, out1)):
        print(f'{name} {run} process {i}:', [l for l in out.splitlines() if l.startswith('finished:')][-1])
