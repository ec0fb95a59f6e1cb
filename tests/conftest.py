"""Shared test fixtures: where ../shared is, and skipping cleanly without it."""
import importlib.util
import os
import pathlib
import tempfile

import pytest

# One XLA compilation cache for the session (and the subprocesses the tests
# start): identical programs compiled by several tests are compiled once.
os.environ.setdefault('JAX_COMPILATION_CACHE_DIR', tempfile.mkdtemp(prefix='xoftr_xla_cache_'))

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
