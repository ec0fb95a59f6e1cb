"""`xoftr_jax.export`: the serialized matcher round-trips, also without the model code."""
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from xoftr_jax import checkpoint, config_utils, export, model as model_lib, runtime

SHAPE = (128, 160)   # a crop of the same-size fixture pair


@pytest.fixture(scope='module')
def setup(fixtures_dir, tmp_path_factory):
  # The small config: exporting does not depend on the model's size, and it compiles faster.
  config = config_utils.load_config('xoftr_small')
  config.model.match_coarse.max_matches = 256
  net = model_lib.build(config)
  variables = checkpoint.read_weights(fixtures_dir / 'xoftr_small_random.ckpt',
                                      model_lib.variable_shapes(net))
  with np.load(fixtures_dir / 'infer_same_size.npz') as z:
    crop = lambda a: np.ascontiguousarray(a[:, :, 64:64 + SHAPE[0], 80:80 + SHAPE[1]].transpose(0, 2, 3, 1))
    image0, image1 = crop(z['image0']), crop(z['image1'])
  ref = jax.tree.map(np.asarray, jax.jit(net.apply)(variables, image0, image1))
  path = export.save(tmp_path_factory.mktemp('export') / 'matcher.npz',
                     export.export_matcher(variables, config, SHAPE, SHAPE))
  return path, image0, image1, ref


def _assert_same(out, ref):
  """Same matches; values to the parity tolerances (the XLA options may pick other kernels)."""
  assert int(ref.valid.sum()) > 0
  np.testing.assert_array_equal(out['valid'], ref.valid)
  np.testing.assert_array_equal(out['num_overflow'], ref.coarse.num_overflow)
  np.testing.assert_allclose(out['keypoints0'], ref.keypoints0, atol=1e-3)
  np.testing.assert_allclose(out['keypoints1'], ref.keypoints1, atol=1e-3)
  np.testing.assert_allclose(out['confidence'], ref.confidence, atol=1e-4)


def test_round_trip(setup):
  path, image0, image1, ref = setup
  match = export.load(path, compiler_options=runtime.compiler_options())
  assert match.meta['shape0'] == list(SHAPE) and match.meta['max_matches'] == 256
  _assert_same(jax.tree.map(np.asarray, match(image0, image1)), ref)


def test_runs_without_the_model_code(setup, tmp_path):
  """A fresh interpreter where importing xoftr_jax fails: jax.export and numpy suffice."""
  path, image0, image1, ref = setup
  np.savez(tmp_path / 'inputs.npz', image0=image0, image1=image1)
  script = textwrap.dedent(f'''
      import json, sys
      sys.modules['xoftr_jax'] = None            # any import of the package now fails
      import jax, numpy as np
      z = np.load({str(path)!r})
      meta = json.loads(z['meta'].tobytes())
      exported = jax.export.deserialize(bytearray(z['exported'].tobytes()))
      weights = [z[f'weight_{{n:04d}}'] for n in range(meta['num_weights'])]
      x = np.load({str(tmp_path / 'inputs.npz')!r})
      out = jax.jit(exported.call)(weights, x['image0'], x['image1'])
      np.savez({str(tmp_path / 'out.npz')!r}, **{{k: np.asarray(v) for k, v in out.items()}})
  ''')
  subprocess.run([sys.executable, '-c', script], check=True)
  with np.load(tmp_path / 'out.npz') as z:
    _assert_same(dict(z), ref)


def test_bad_inputs_are_clear_errors(setup, tmp_path):
  path, image0, _, _ = setup
  match = export.load(path)
  with pytest.raises(ValueError, match='exported shape'):
    match(image0[:, :64], image0)
  with pytest.raises(FileNotFoundError):
    export.load(tmp_path / 'missing.npz')
  np.savez(tmp_path / 'other.npz', a=np.zeros(3))
  with pytest.raises(ValueError, match='not an exported'):
    export.load(tmp_path / 'other.npz')
  config = config_utils.load_config()
  with pytest.raises(ValueError, match='multiples of 8'):
    export.export_matcher({}, config, (130, 160), SHAPE)
