"""Stage-by-stage parity of the jitted inference path with the official model.

All checks are computed once (module scope: one compile per fixture setting)
by `xoftr_testing.reference`, the same code `tools/check_reference.py` runs; each
test asserts one group of them.
The checks' programs compile as users' do: with the model's XLA options (Eigen
convolutions, `runtime.compiler_options`) at XLA's default codegen, though the rest of the
suite compiles unoptimised (conftest's `parity_compiler_options`).
"""
import pytest

from xoftr_testing import reference


@pytest.fixture(scope='module')
def checks(fixtures_dir, parity_compiler_options):
  checks = reference.inference_checks(fixtures_dir, compiler_options=parity_compiler_options)
  return {c.name: c for c in checks}


def _assert_group(checks, prefix, names=None):
  group = [c for n, c in checks.items() if n.startswith(prefix) and
           (names is None or n.split('/')[-1] in names)]
  assert group, f'no checks named {prefix}* {names or ""}: the fixture lacks the arrays?'
  failed = [c for c in group if not c.passed]
  assert not failed, '\n' + reference.format_table(failed)
  return group


def test_normalisation_and_backbone(checks):
  stages = {'image0_norm', 'image1_norm'} | {
      f'feat_{kind}{n}{suffix}' for n in (0, 1) for kind, suffix in
      (('c', ''), ('m', '_rows0_4'), ('f', '_rows0_8'), ('m', '_chan_mean'), ('f', '_chan_mean'),
       ('m', '_chan_sqmean'), ('f', '_chan_sqmean'))}
  group = _assert_group(checks, 'same_size/', stages)
  assert len(group) == len(stages)


def test_position_encoding(checks):
  _assert_group(checks, 'same_size/pe')


def test_coarse_transformer(checks):
  _assert_group(checks, 'same_size/', {'feat_c0_loftr_layer0', 'feat_c0_loftr', 'feat_c1_loftr'})


def test_coarse_matching(checks):
  group = _assert_group(checks, 'same_size/', {'sim_matrix', 'coarse_matches', 'mkpts0_c', 'mkpts1_c'})
  assert len(group) == 4


def test_fine_process_windows(checks, fixtures_dir):
  import numpy as np
  group = _assert_group(checks, 'same_size/win_')
  with np.load(fixtures_dir / 'infer_same_size.npz') as z:
    stored = [k for k in z.files if k.startswith('win_') and k != 'win_idx']
  assert len(group) == len(stored) > 0  # every stored per-window intermediate is compared


def test_fine_matching(checks):
  group = _assert_group(checks, 'same_size/', {'conf_matrix_fine', 'fine_win_i', 'fine_win_j',
                                              'subpixel_mlp_out', 'n_fine', 'mkpts0_f',
                                              'mkpts1_f', 'mconf_f', 'm_bids'})
  assert len(group) == 9


def test_different_sizes(checks):
  group = _assert_group(checks, 'diff_size/')
  assert {'coarse_matches', 'mkpts0_f', 'sim_colargmax'} <= {c.name.split('/')[-1] for c in group}


def test_batch_with_padding_masks(checks):
  group = _assert_group(checks, 'batch_mask/')
  assert {'coarse_matches', 'mkpts1_f', 'n_fine_per_pair'} <= {c.name.split('/')[-1] for c in group}


def test_no_coarse_match_and_fine_fallback(checks):
  group = _assert_group(checks, 'zero_matches/')
  names = {c.name for c in group}
  assert {'zero_matches/n_coarse', 'zero_matches/outputs_finite',
          'zero_matches/fallback/mkpts0_f', 'zero_matches/fallback/mconf_f'} <= names


def test_check_reference_tool_exit_status(fixtures_dir, tmp_path, capsys, load_tool):
  import shutil
  mod = load_tool('check_reference')
  # A directory without fixtures is an error, not a silent pass.
  assert mod.main([str(tmp_path)]) == 1
  # A corrupted fixture (a final keypoint moved by 0.01 px) must fail.
  for name in ('default_config.json', 'xoftr_random.ckpt'):
    shutil.copy(fixtures_dir / name, tmp_path / name)
  import numpy as np
  with np.load(fixtures_dir / 'infer_diff_size.npz') as z:
    arrays = dict(z)
  arrays['mkpts0_f'] = arrays['mkpts0_f'] + np.float32(0.01)
  np.savez(tmp_path / 'infer_diff_size.npz', **arrays)
  assert mod.main([str(tmp_path)]) == 1
  out = capsys.readouterr().out
  assert 'diff_size/mkpts0_f' in out and 'FAIL' in out
