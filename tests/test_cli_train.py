"""`xoftr-jax train` and the checkout's train.py: one program (tools/train.py, installed as
xoftr_jax.tools.train). Only the command line is run here, no training step: help, flag errors,
packaged config names and the missing [train] extra, each a short subprocess."""
import os
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]


def _run(argv, code=None):
  """(exit status, stdout, stderr) of `python argv...` or of `python -c code` in the checkout."""
  cmd = [sys.executable, *(['-c', code] if code else argv)]
  proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120,
                        env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
  return proc.returncode, proc.stdout, proc.stderr


def _one_line_error(err: str) -> str:
  lines = [line for line in err.splitlines() if line.strip()]
  assert len(lines) == 1 and lines[0].startswith('error: '), err
  return lines[0]


def test_help_names_the_program_and_lists_the_flags():
  code, out, err = _run(['-m', 'xoftr_jax', 'train', '--help'])
  assert code == 0, err
  assert out.startswith('usage: xoftr-jax train --config CONFIG --workdir DIR')
  assert '--workdir: Directory for checkpoints' in out and 'packaged config' in out


def test_bad_flags_and_config_names_are_one_line_errors(tmp_path):
  code, _, err = _run(['train.py', '--bogus'])
  assert code == 2 and 'bogus' in _one_line_error(err)
  code, _, err = _run(['train.py', '--config', 'no_such_config', '--workdir', str(tmp_path)])
  line = _one_line_error(err)
  assert code == 2 and 'no_such_config: not a config file nor a packaged config name' in line
  assert 'xoftr_tiny_roadscene' in line


def test_a_packaged_config_name_resolves_and_a_missing_train_extra_is_named(tmp_path):
  """The config (a packaged name with its :ARG) is loaded while the flags are parsed, so
  reaching the [train] check means it resolved; optax is hidden as if not installed."""
  code, _, err = _run(None, "import sys; sys.modules['optax'] = None\n"
                      'from xoftr_jax import cli\n'
                      "sys.exit(cli.main(['train', '--config', 'xoftr_tiny_general:scratch', "
                      f"'--workdir', {str(tmp_path / 'run')!r}]))")
  line = _one_line_error(err)
  assert code == 2 and "needs the [train] extra (optax missing): pip install 'xoftr-jax[train]'" \
      in line
  assert not (tmp_path / 'run').exists()


def test_a_model_config_and_a_bad_training_value_are_named_before_any_work(tmp_path):
  """A model-only config (no recipe) and an out-of-range recipe value (batch_size 0 was a
  ZeroDivisionError deep in the loop) are one-line errors naming the file or the key."""
  code, _, err = _run(['train.py', '--config', 'xoftr_tiny', '--workdir', str(tmp_path / 'a')])
  line = _one_line_error(err)
  assert code == 2 and 'xoftr_tiny.py: not a training config (it has no objective' in line
  code, _, err = _run(['train.py', '--config', 'cpu_smoke', '--config.batch_size=0',
                       '--workdir', str(tmp_path / 'b')])
  line = _one_line_error(err)
  assert code == 2 and "config key 'batch_size' must be an integer in [1, 65536]" in line
  assert not (tmp_path / 'a').exists()


def test_config_file_variant_and_key_errors_are_one_line(tmp_path):
  """A missing config file, a config's own ValueError (an unknown variant) and an override of a
  key the config lacks: one line each, without the traceback absl and ml_collections embed."""
  cases = [(['--config', str(tmp_path / 'none.py')], 'none.py: no such config file'),
           (['--config', 'xoftr_tiny_general:bogus'],
            "xoftr_tiny_general.py:bogus: ValueError: unknown variant 'bogus'"),
           (['--config', 'cpu_smoke', '--config.optim.nokey=3'],
            "--config.optim.nokey: config.optim has no key 'nokey'"),
           # a top-level key of the same name must not be blamed (it exists)
           (['--config=cpu_smoke', '--config.batch_size=2', '--config.optim.batch_size=3'],
            "--config.optim.batch_size: config.optim has no key 'batch_size'"),
           (['--config', 'xoftr_tiny_general:scratch', '--config.nokey', '1'],
            "--config.nokey: config has no key 'nokey'"),
           # an indexed key is left alone; ml_collections' single-dash form is read
           (['--config=cpu_smoke', '--config.optim.milestones[0]=3', '-config.nokey=1'],
            "--config.nokey: config has no key 'nokey'")]
  for args, message in cases:
    code, _, err = _run(['train.py', *args, '--workdir', str(tmp_path / 'run')])
    line = _one_line_error(err)
    assert code == 2 and message in line and 'Traceback' not in line, line
