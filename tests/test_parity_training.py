"""Parity of one training step and one MIM pretraining step with the official ones.

All checks are computed once (module scope: one compile per objective) by
`xoftr_testing.reference.training_checks`, the code `tools/check_reference.py`
runs; each test asserts one group. Tolerances: losses 1e-4 relative, every
gradient max|d| <= 1e-3 max|ref| + 1e-6, global gradient norm 1e-4 relative,
running statistics 1e-5, discrete outputs identical (see `reference`).
The checks' programs compile as users' do: with the model's XLA options (Eigen
convolutions, `runtime.compiler_options`) at XLA's default codegen, though the rest of the
suite compiles unoptimised (conftest's `parity_compiler_options`).
"""
import numpy as np
import pytest

from xoftr_jax import runtime
from xoftr_testing import reference


@pytest.fixture(scope='module')
def checks(fixtures_dir, parity_compiler_options):
  checks = reference.training_checks(fixtures_dir, compiler_options=parity_compiler_options)
  return {c.name: c for c in checks}


def _assert_group(checks, prefix, names=None, min_count=1):
  group = [c for n, c in checks.items() if n.startswith(prefix) and
           (names is None or n[len(prefix):] in names)]
  assert len(group) >= max(min_count, len(names or ())), (
      f'{len(group)} checks named {prefix}{sorted(names or [])}: the fixture lacks arrays?')
  failed = [c for c in group if not c.passed]
  assert not failed, '\n' + reference.format_table(failed)
  return group


def test_supervision_is_identical(checks):
  _assert_group(checks, 'train/', {'conf_matrix_gt', 'spv_w_pt0_i', 'spv_pt1_i', 'spv_num_gt',
                                   'conf_matrix_f_gt'})


def test_coarse_sampling_replays_the_official_draws(checks):
  _assert_group(checks, 'train/', {'randint_highs', 'num_matches_train', 'num_fine_windows',
                                   'b_ids', 'i_ids', 'j_ids', 'is_gt_pad'})


def test_coarse_and_fine_outputs(checks):
  _assert_group(checks, 'train/', {'conf_matrix_0_to_1', 'conf_matrix_1_to_0', 'coarse_mkpts0_c',
                                   'coarse_mkpts1_c', 'coarse_mconf', 'conf_matrix_fine'})
  # Ties in a window give one match per tied row (the fixture has such a window).
  _assert_group(checks, 'train/', {'n_fine', 'm_bids', 'mkpts0_f_train', 'mkpts1_f_train',
                                   'mconf_f', 'sym_epi_dist', 'n_sub_loss_terms'})


def test_training_loss_terms(checks):
  group = _assert_group(checks, 'train/', {'loss_c', 'loss_f', 'loss_sub', 'loss'})
  assert all(c.max_rel <= 1e-4 for c in group)


@pytest.mark.parametrize('tag', ['train', 'pretrain'])
def test_every_gradient_and_the_global_norm(checks, tag, fixtures_dir):
  grads = _assert_group(checks, f'{tag}/grad/', min_count=150)
  with np.load(fixtures_dir / f'{tag}_step_grads.npz') as g, \
       np.load(fixtures_dir / f'{tag}_step.npz') as z:
    assert len(grads) == len(g.files) - len(z['grad_none_keys'])
  _assert_group(checks, f'{tag}/', {'grad_keys', 'grad_none_keys_zero', 'grad_global_norm'})
  # ReLU gates at float32 rounding ties of 0 are decided as the reference did:
  # few, and each pre-activation is a rounding-level value.
  kinks = checks[f'{tag}/relu_kinks']
  assert kinks.passed and kinks.max_rel <= reference.KINK_RTOL


def test_reconciliation_visits_every_relu_deepest_first(fixtures_dir):
  """Every ReLU on the gradient path is a site, visited from the last called: the
  fine stages' and the 16 coarse-transformer FFN calls (8 layers x 2 images) before
  the 13 backbone ReLUs; each with the parameter a flip moves exactly."""
  import jax
  import json
  from xoftr_jax import checkpoint, config_utils, objectives, model as model_lib
  config = config_utils.from_official(json.loads((fixtures_dir / 'small_config.json').read_text()))
  net = model_lib.build(config)
  variables = model_lib.variable_shapes(net)
  with np.load(fixtures_dir / 'train_step.npz') as z:
    batch = {k: z[k] for k in objectives.MATCHING_KEYS if k in z}
    batch.update(image0=z['image0'][:, 0], image1=z['image1'][:, 0])
    injected = {k: z[k] for k in objectives.INJECTABLE}
  batch = objectives.select_arrays(batch, objectives.MATCHING_KEYS)
  loss_fn = lambda p, s, b: objectives.matching_loss(p, s, b, None, net, config, injected)
  _, site_info = reference.make_probe(loss_fn)
  _, order, modules = site_info(variables['params'], variables['batch_stats'], batch)
  stages = [reference.site_stage(s) for s in reversed(order)]
  assert stages.count('coarse transformer') == 16 and stages.count('backbone') == 13
  assert stages.count('fine matching') == 1 and stages.count('fine process') == 3
  assert stages.index('backbone') > max(i for i, s in enumerate(stages) if s != 'backbone')
  deepest = [s for s in reversed(order) if reference.site_stage(s) == 'coarse transformer']
  assert deepest[0] == 'loftr_coarse/layers_7/mlp_0#1' and deepest[-1] == 'loftr_coarse/layers_0/mlp_0#0'
  flat = jax.tree_util.tree_flatten_with_path(variables['params'])[0]
  paths = {tuple(k.key for k in path) for path, _ in flat}
  for site in order:
    assert reference._test_parameter(paths, modules[site]) in paths   # pylint: disable=protected-access


@pytest.mark.parametrize('tag', ['train', 'pretrain'])
def test_running_statistics(checks, tag, fixtures_dir):
  stats = _assert_group(checks, f'{tag}/bn_after.', min_count=48)
  counts = [c for c in stats if c.name.endswith('num_batches_tracked')]
  assert len(counts) == len(stats) // 3
  _assert_group(checks, f'{tag}/', {'num_bn_stats'})


def test_pretraining_step(checks):
  _assert_group(checks, 'pretrain/', {'masked_image0', 'masked_image1', 'target0', 'target1',
                                      'num_windows', 'b_ids', 'i_ids', 'j_ids', 'ids_image0',
                                      'ids_image1', 'pred0', 'pred1'})
  group = _assert_group(checks, 'pretrain/', {'loss0', 'loss1', 'loss'})
  assert all(c.max_rel <= 1e-4 for c in group)


def test_check_reference_tool_runs_the_training_suite(tmp_path, monkeypatch, capsys, load_tool):
  mod = load_tool('check_reference')
  assert mod.main([str(tmp_path)]) == 1                      # not a fixture directory
  (tmp_path / 'small_config.json').write_text('{}')
  assert mod.main([str(tmp_path)]) == 1                      # no fixture files
  calls = []

  def fake(name, passed):
    def checks(fixture_dir, compiler_options):
      assert compiler_options == runtime.compiler_options()   # the program users run
      calls.append(name)
      return [reference.Check(f'{name}/x', 0.5, 0.5, passed)]
    return checks

  monkeypatch.setattr(reference, 'inference_checks', fake('inference', True))
  monkeypatch.setattr(reference, 'training_checks', fake('training', False))
  assert mod.main([str(tmp_path)]) == 1
  assert 'training/x' in capsys.readouterr().out and calls == ['inference', 'training']
  assert mod.main([str(tmp_path), '--suite', 'inference']) == 0
  assert calls[-1] == 'inference'
