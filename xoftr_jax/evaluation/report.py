"""Benchmark outputs: one JSON file per run, markdown tables over runs.

JSON has no infinity: failed samples (infinite error) are written as null and
read back as inf.
"""
from __future__ import annotations

import json
import math
import pathlib
from collections.abc import Sequence
from typing import Any

RESULTS_NAME = 'results.json'


def _encode(value):
  if isinstance(value, float) and not math.isfinite(value):
    return None
  if isinstance(value, dict):
    return {k: _encode(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [_encode(v) for v in value]
  return value


def write_results(run_dir: str | pathlib.Path, results: dict[str, Any]) -> pathlib.Path:
  """Writes `results` to `run_dir/results.json` (inf -> null)."""
  run_dir = pathlib.Path(run_dir)
  run_dir.mkdir(parents=True, exist_ok=True)
  path = run_dir / RESULTS_NAME
  path.write_text(json.dumps(_encode(results), indent=1, allow_nan=False) + '\n')
  return path


def read_results(path: str | pathlib.Path, error_keys: Sequence[str]) -> dict[str, Any]:
  """Reads a results file; null values of `error_keys` in the samples become inf."""
  results = json.loads(pathlib.Path(path).read_text())
  for row in results.get('samples', []):
    for key in error_keys:
      if key in row and row[key] is None:
        row[key] = math.inf
  return results


def collect(out_dir: str | pathlib.Path, error_keys: Sequence[str]) -> list[dict[str, Any]]:
  """All `*/results.json` under `out_dir`, sorted by method name."""
  paths = sorted(pathlib.Path(out_dir).glob(f'*/{RESULTS_NAME}'))
  return sorted((read_results(p, error_keys) for p in paths), key=lambda r: r['method'])


def markdown_table(rows: Sequence[dict[str, Any]],
                   columns: Sequence[tuple[str, str, str]]) -> str:
  """A markdown table: one row per dict, columns (header, key, format spec).

  Keys may be dotted ('metrics.auc@3'); a missing value prints as '-'.
  """
  def lookup(row, key):
    for part in key.split('.'):
      if not isinstance(row, dict) or part not in row:
        return None
      row = row[part]
    return row

  lines = ['| ' + ' | '.join(c[0] for c in columns) + ' |',
           '|' + '|'.join('---' for _ in columns) + '|']
  for row in rows:
    cells = []
    for _, key, spec in columns:
      value = lookup(row, key)
      cells.append('-' if value is None else format(value, spec))
    lines.append('| ' + ' | '.join(cells) + ' |')
  return '\n'.join(lines) + '\n'
