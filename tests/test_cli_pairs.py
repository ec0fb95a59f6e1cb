"""The command line: --pairs / --output-dir, --ransac, help defaults, --version, lazy imports."""
import os
import pathlib
import subprocess
import sys

import cv2
import numpy as np
import pytest

from xoftr_jax import cli, pretrained


def textured(h, w, seed):
  rng = np.random.default_rng(seed)
  return cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (5, 5), 1.5)


@pytest.fixture
def images(tmp_path):
  (tmp_path / 'img').mkdir()
  paths = []
  for n in range(4):
    paths.append(tmp_path / 'img' / f'im{n}.png')
    cv2.imwrite(str(paths[-1]), textured(48, 64, n))
  return paths


def test_pairs_write_one_npz_per_pair_with_inliers(tmp_path, images, fixtures_dir, capsys):
  pairs = tmp_path / 'pairs.txt'
  pairs.write_text('# visible thermal\nimg/im0.png img/im1.png\n\nimg/im2.png img/im3.png  # two\n'
                   'img/im1.png img/im2.png\nimg/im3.png img/im0.png\n')
  code = cli.main(['match', '--pairs', str(pairs), '--output-dir', str(tmp_path / 'out'),
                   '--batch-size', '2', '--ransac', 'homography', '--resize', '64',
                   '--coarse-threshold', '0', '--fine-threshold', '0', '--max-matches', '16',
                   '--weights', str(fixtures_dir / 'xoftr_small_random.ckpt'), '--config',
                   'xoftr_small'])
  captured = capsys.readouterr()
  assert code == 0, captured.err
  files = sorted((tmp_path / 'out').iterdir())
  assert [f.name for f in files] == ['00000_im0_im1.npz', '00001_im2_im3.npz',
                                     '00002_im1_im2.npz', '00003_im3_im0.npz']
  umask = os.umask(0)
  os.umask(umask)
  total = 0
  for f in files:
    assert f.stat().st_mode & 0o777 == 0o666 & ~umask   # as open() makes them, not mkstemp's 0600
    with np.load(f) as z:
      n = len(z['confidence'])
      assert z['keypoints0'].shape == z['keypoints1'].shape == (n, 2)
      assert z['inliers'].shape == (n,) and z['inliers'].dtype == bool
      assert str(z['image0']).startswith(str(tmp_path / 'img'))
      total += n
  assert total > 0
  assert '4 pairs' in captured.out and 'inliers (homography)' in captured.out
  assert 'pairs/s' in captured.out and 'note: compiling' in captured.err
  # The notice cannot know a persistent-cache hit ahead; with the cache on it says so.
  cached = 'or loading it from the persistent compilation cache' in captured.err
  assert cached == bool(__import__('jax').config.jax_compilation_cache_dir)


@pytest.mark.parametrize('args, match', [
    (['--pairs', 'pairs.txt'], '--pairs needs --output-dir'),
    (['a.png', 'b.png', '--pairs', 'pairs.txt', '--output-dir', 'o'], 'not both'),
    (['--pairs', 'pairs.txt', '--output-dir', 'o', '--plot', 'p.png'], 'for one pair'),
    (['a.png'], 'needs IMAGE0 IMAGE1'),
    (['--pairs', 'bad.txt', '--output-dir', 'o'], 'line 2: expected two image paths'),
    (['--pairs', 'missing.txt', '--output-dir', 'o'], r'line 1: .*nope\.png does not exist'),
    (['--pairs', 'empty.txt', '--output-dir', 'o'], 'no pairs in the file'),
    (['--pairs', 'binary.txt', '--output-dir', 'o'], r'--pairs binary.txt, line 2: not UTF-8 text'),
    (['--pairs', 'huge.txt', '--output-dir', 'o'], r'huge.txt: 67,108,865 bytes; at most'),
    (['--pairs', 'long.txt', '--output-dir', 'o'], r'long.txt, line 1: longer than 16,384 bytes'),
    (['--pairs', 'bom.txt', '--output-dir', 'o'], r'line 1: \S*img/nope.png does not exist'),   # not \ufeffimg
    (['--pairs', 'many.txt', '--output-dir', 'o'], r'line 100001: more than 100,000 pairs'),
    (['--pairs', 'blank.txt', '--output-dir', 'o'], r'blank.txt: more than 1,000,000 lines'),
    (['--pairs', 'pairs.txt', '--output-dir', 'img'], r'00000_im0_im1.npz would replace an input'),
    (['--pairs', 'pairs.txt', '--output-dir', 'pairs.txt'], 'is not a directory'),
    (['--pairs', 'pairs.txt', '--output-dir', '{package}/out'], 'is in the installed xoftr-jax'),
    (['--pairs', 'pairs.txt', '--output-dir', '{deep}'], 'too deep: a file in it could have'),
    (['--pairs', 'pairs.txt', '--output-dir', 'o', '--ransac', 'affine'], 'invalid choice'),
    (['a.png', 'b.png', '--ransac-threshold', '-1'], 'must be a positive number'),
])
def test_pairs_usage_errors_are_one_line(tmp_path, images, monkeypatch, capsys, args, match):
  monkeypatch.chdir(tmp_path)
  (tmp_path / 'pairs.txt').write_text('img/im0.png img/im1.png\n')
  (tmp_path / 'bad.txt').write_text('img/im0.png img/im1.png\nimg/im0.png\n')
  (tmp_path / 'missing.txt').write_text('img/im0.png img/nope.png\n')
  (tmp_path / 'empty.txt').write_text('# nothing\n')
  (tmp_path / 'binary.txt').write_bytes(b'img/im0.png img/im1.png\n\xff\xfe\x00\n')
  with open(tmp_path / 'huge.txt', 'wb') as f:   # sparse: 64 MiB + 1 byte of zeros
    f.truncate((64 << 20) + 1)
  (tmp_path / 'long.txt').write_text('ab ' * 20_000)   # one line of 20,000 fields
  (tmp_path / 'bom.txt').write_bytes(b'\xef\xbb\xbfimg/im0.png img/nope.png\r\n')   # Notepad's UTF-8
  (tmp_path / 'many.txt').write_text('img/im0.png img/im1.png\n' * 100_001)
  (tmp_path / 'blank.txt').write_text('\n' * 1_000_001)   # 64 MiB of these took 90 s
  (tmp_path / 'img' / '00000_im0_im1.npz').symlink_to(tmp_path / 'img' / 'im0.png')
  for name in ('a.png', 'b.png'):
    cv2.imwrite(name, textured(48, 64, 0))
  deep = tmp_path / '/'.join(['d' * 200] * 19)   # 3,819 bytes below tmp_path
  deep.mkdir(parents=True)
  args = [a.format(package=pathlib.Path(cli.__file__).parent, deep=deep) for a in args]
  assert cli.main(['match', *args]) == 2
  err = capsys.readouterr().err.strip()
  assert '\n' not in err and err.startswith('error: ')
  assert __import__('re').search(match, err), err
  assert not (tmp_path / 'o').exists()   # nothing made before the pairs were read
  assert not (pathlib.Path(cli.__file__).parent / 'out').exists()
  assert (tmp_path / 'img' / 'im0.png').stat().st_size > 100   # the input is intact


def test_pair_output_names_fit_a_file_name(tmp_path):
  """Two images with 200-character names made a 411-character name that failed only at
  the first write, after the model had run; the stems are cut, the index keeps it unique."""
  for pair in (('v' * 200 + '.png', 't' * 200 + '.png'), ('é' * 300 + '.jpg', 'x.jpg')):
    name = cli.pair_output_name(7, 12, pair)
    assert len(name.encode()) <= cli.MAX_NAME_BYTES and name.startswith('00007_')
    assert name.endswith('.npz') and (name[6:9] in ('vvv', 'ééé'))
  assert cli.pair_output_name(0, 1, ('a/im0.png', 'b/im1.png')) == '00000_im0_im1.npz'
  undecodable = os.fsdecode(b'caf\xe9.png')   # a Latin-1 name on a UTF-8 system: kept whole
  assert cli.pair_output_name(0, 1, (undecodable, 'b.png')) == f'00000_{undecodable[:-4]}_b.npz'
  from xoftr_jax import checkpoint  # pylint: disable=import-outside-toplevel
  longest = tmp_path / cli.pair_output_name(7, 12, ('v' * 200, 't' * 200))
  checkpoint.write_npz(longest, {'x': np.zeros(2)})   # its temporary name fits too
  assert [p.name for p in tmp_path.iterdir()] == [longest.name]


def test_help_shows_the_stored_defaults_and_version(capsys):
  with pytest.raises(SystemExit):
    cli.main(['match', '--help'])
  text = ' '.join(capsys.readouterr().out.split())
  fine = pretrained.stored_config()['model']['fine']['thr']
  assert f'{fine} for the shipped ones, 0.1 for official' in text
  assert '2048 for the shipped ones' in text and 'first image' in text
  with pytest.raises(SystemExit):
    cli.main(['--version'])
  assert capsys.readouterr().out.strip() == f"xoftr-jax {__import__('xoftr_jax').__version__}"


def test_the_command_line_imports_no_jax_until_it_matches(tmp_path):
  """Neither the parser nor a usage error (here a pairs file naming a missing image, whose
  name the message shows cut and escaped) imports JAX: errors come back at once."""
  pairs = tmp_path / 'pairs.txt'
  pairs.write_text('missing\x1b[2J.png ' + 'x' * 5000 + '.png\n')
  code = ('import sys, xoftr_jax.cli as c; p = c.build_parser()\n'
          'try:\n  c.read_pairs(sys.argv[1])\nexcept c.UsageError as e:\n  print(e)\n'
          "print(sorted(m for m in ('jax', 'flax', 'grain', 'orbax', 'h5py', 'tqdm') if m in sys.modules))")
  out = subprocess.run([sys.executable, '-c', code, str(pairs)], capture_output=True, text=True,
                       check=True)
  message, modules = out.stdout.strip().splitlines()
  assert 'line 1' in message and '\\x1b' in message and '\x1b' not in message
  assert len(message) < 500
  assert modules == '[]'


def test_inference_imports_nothing_of_the_train_extra():
  """The API, the command line and the convert / eval tools run without the [train] extra."""
  code = ('import sys, xoftr_jax.api, xoftr_jax.cli, xoftr_jax.demo, xoftr_jax.geometry, '
          'xoftr_jax.visualize, xoftr_jax.tools.convert_weights, xoftr_jax.tools.eval_homography, '
          'xoftr_jax.tools.eval_pose; '
          'print(sorted(m for m in xoftr_jax.cli.TRAIN_EXTRA if m.split(".")[0] in sys.modules))')
  out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == '[]'


def test_tools_run_as_subcommands(tmp_path, capsys):
  """`xoftr-jax convert ...` is tools/convert_weights.py, installed as xoftr_jax.tools."""
  assert cli.main(['convert', str(tmp_path / 'in.ckpt'), str(tmp_path / 'out.txt')]) == 2
  assert 'must end in .npz' in capsys.readouterr().err
  for name in ('convert', 'eval-pose'):   # named as typed, not __main__.py
    with pytest.raises(SystemExit):
      cli.main([name, '--help'])
    assert capsys.readouterr().out.startswith(f'usage: xoftr-jax {name} ')
