"""A serialized matcher for fixed input shapes (`jax.export`), runnable without the model code.

    artifact = export.export_matcher(variables, config, (480, 640), (480, 640))
    export.save(path, artifact)                  # one .npz file
    match = export.load(path)                    # needs jax and numpy only
    out = match(image0, image1)                  # [B, H, W, 1] float32 in [0, 1]

The artifact holds the serialized StableHLO of the jitted matcher (outputs: a
dict of `keypoints0`, `keypoints1` `[B, K, 2]`, `confidence`, `valid`
`[B, K]`, `num_overflow` `[B]`, as `XoFTROutput`) and the weights as a flat
list of arrays (arguments, not constants: the module stays small and
compiling it folds no 44 MB of constants). `load` uses only `jax.export`
and numpy: the model code is not imported.
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

FORMAT = 'xoftr-jax-export-1'
OUTPUTS = ('keypoints0', 'keypoints1', 'confidence', 'valid', 'num_overflow')


@dataclasses.dataclass
class Artifact:
  """An exported matcher: `exported` (a `jax.export.Exported`), its `weights`, and `meta`."""
  exported: jax.export.Exported
  weights: list
  meta: dict


def export_matcher(variables, config, shape0: Sequence[int], shape1: Sequence[int],
                   batch: int = 1, platforms: Sequence[str] = ('cpu',)) -> Artifact:
  """Exports `XoFTR(config)` with `variables` for images `[batch, *shape0, 1]`, `[batch, *shape1, 1]`.

  shape0/1: (H, W), multiples of the coarse stride (8). platforms: lowering
  targets (e.g. ('cpu', 'cuda')).
  """
  from xoftr_jax import model as model_lib   # only the exporter needs the model code

  net = model_lib.build(config)
  leaves, treedef = jax.tree.flatten(variables)
  stride = net.config.resolution[0]
  for name, shape in (('shape0', shape0), ('shape1', shape1)):
    if len(shape) != 2 or shape[0] % stride or shape[1] % stride:
      raise ValueError(f'{name} must be (H, W), multiples of {stride}; got {tuple(shape)}')

  def matcher(weights, image0, image1):
    out = net.apply(jax.tree.unflatten(treedef, weights), image0, image1)
    return {'keypoints0': out.keypoints0, 'keypoints1': out.keypoints1,
            'confidence': out.confidence, 'valid': out.valid,
            'num_overflow': out.coarse.num_overflow}

  specs = ([jax.ShapeDtypeStruct(np.shape(x), x.dtype) for x in leaves],
           jax.ShapeDtypeStruct((batch, *shape0, 1), jnp.float32),
           jax.ShapeDtypeStruct((batch, *shape1, 1), jnp.float32))
  exported = jax.export.export(jax.jit(matcher), platforms=tuple(platforms))(*specs)
  meta = {'format': FORMAT, 'batch': batch, 'shape0': list(shape0), 'shape1': list(shape1),
          'max_matches': int(net.config.match_coarse.max_matches), 'platforms': list(platforms),
          'config': net.config.to_dict() if hasattr(net.config, 'to_dict') else {}}
  return Artifact(exported, [np.asarray(x) for x in leaves], meta)


def save(path, artifact: Artifact) -> pathlib.Path:
  """Writes the artifact to one `.npz` file (serialized module, weights, JSON metadata)."""
  path = pathlib.Path(path)
  arrays = {f'weight_{n:04d}': w for n, w in enumerate(artifact.weights)}
  meta = dict(artifact.meta, num_weights=len(artifact.weights))
  np.savez(path, exported=np.frombuffer(artifact.exported.serialize(), np.uint8),
           meta=np.frombuffer(json.dumps(meta, default=str).encode(), np.uint8), **arrays)
  return path if path.suffix == '.npz' else path.with_name(path.name + '.npz')


def load(path, compiler_options: Optional[dict] = None) -> Callable[[jax.Array, jax.Array], dict]:
  """The saved matcher as a jitted function `(image0, image1) -> dict of arrays`.

  compiler_options: XLA options for compiling it here, e.g. on CPU those of
  `xoftr_jax.runtime.compiler_options()` (Eigen convolutions: faster).
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f'exported matcher {path} does not exist')
  with np.load(path) as z:
    if 'exported' not in z or 'meta' not in z:
      raise ValueError(f'{path} is not an exported xoftr-jax matcher (no exported/meta entries)')
    meta = json.loads(z['meta'].tobytes())
    if meta.get('format') != FORMAT:
      raise ValueError(f'{path} has format {meta.get("format")!r}, this loader reads {FORMAT!r}')
    exported = jax.export.deserialize(bytearray(z['exported'].tobytes()))
    weights = [jnp.asarray(z[f'weight_{n:04d}']) for n in range(meta['num_weights'])]
  want0 = (meta['batch'], *meta['shape0'], 1)
  want1 = (meta['batch'], *meta['shape1'], 1)
  call = jax.jit(exported.call, compiler_options=compiler_options)

  def match(image0, image1) -> dict:
    for name, img, want in (('image0', image0, want0), ('image1', image1, want1)):
      if tuple(np.shape(img)) != want:
        raise ValueError(f'{name} must have shape {want} (the exported shape), got {np.shape(img)}')
    return call(weights, jnp.asarray(image0, jnp.float32), jnp.asarray(image1, jnp.float32))

  match.meta = meta
  return match
