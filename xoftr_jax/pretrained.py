"""The weights that ship inside the package, checked by SHA-256 before use.

`path()` is what `Matcher.from_checkpoint(None)` and the CLI without
`--weights` load. The model card (configuration, data, training, evaluation,
limits) is docs/model_card.md; configs/xoftr_tiny_general.py:small_mim (after
configs/xoftr_tiny_mim.py:small) reproduces the default's training,
configs/xoftr_tiny_roadscene.py the earlier file's.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

WEIGHTS_DIR = pathlib.Path(__file__).resolve().parent / 'weights'
# `checkpoint.FORMAT_KEY`, repeated so that `stored_config` (the CLI's help) needs no JAX.
FORMAT_KEY = '__xoftr_jax__'


@dataclasses.dataclass(frozen=True)
class ShippedWeights:
  filename: str   # under xoftr_jax/weights/, the project's .npz format (config inside)
  sha256: str
  summary: str


SHIPPED = {
    'xoftr_small_general': ShippedWeights(
        filename='xoftr_small_general.npz',
        sha256='4d80eb9e6d61b1690c816d4a4a5a9e4c6c2e7c3bb5197df9052b2fab4b106fdc',
        summary='small XoFTR (0.79 M parameters), MIM-pretrained, then trained on a broad '
                'geometry family with negatives (RoadScene train split, pseudo-thermal and '
                'METU-VisTIR images), 320 px, per-pair gate; docs/model_card.md'),
    'xoftr_tiny_roadscene': ShippedWeights(
        filename='xoftr_tiny_roadscene.npz',
        sha256='190543dc21c32a73183fc41b80899da6bf472a40f256c785c4ba37fbd7227ede',
        summary='tiny XoFTR (0.18 M parameters) trained from scratch on the RoadScene train split '
                'and pseudo-thermal visible images, 320 px; docs/model_card.md'),
}
DEFAULT = 'xoftr_small_general'


def sha256(path: str | pathlib.Path) -> str:
  digest = hashlib.sha256()
  with open(path, 'rb') as f:
    for block in iter(lambda: f.read(1 << 20), b''):
      digest.update(block)
  return digest.hexdigest()


def path(name: str = DEFAULT) -> pathlib.Path:
  """The verified file of the shipped weights `name` (see `SHIPPED`)."""
  if name not in SHIPPED:
    raise ValueError(f'unknown shipped weights {name!r}; known: {sorted(SHIPPED)}')
  entry = SHIPPED[name]
  file = WEIGHTS_DIR / entry.filename
  if not file.is_file():
    raise FileNotFoundError(f'the shipped weights file {file} is missing: the installation is '
                            'incomplete (reinstall xoftr-jax)')
  found = sha256(file)
  if found != entry.sha256:
    raise ValueError(f'the shipped weights file {file} is corrupt: SHA-256 {found}, expected '
                     f'{entry.sha256} (reinstall xoftr-jax)')
  return file


def stored_config(name: str = DEFAULT) -> dict:
  """The config stored in the shipped weights `name` (a plain dict; the CLI's help
  shows its defaults). Reads the verified file's header only; no JAX import."""
  import numpy as np  # pylint: disable=import-outside-toplevel
  with np.load(path(name), allow_pickle=False) as z:
    return json.loads(str(z[FORMAT_KEY][()]))['config']
