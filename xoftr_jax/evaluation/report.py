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


def write_json(path: str | pathlib.Path, data: Any) -> pathlib.Path:
  """Strict JSON (inf -> null) to `path`, creating its folder."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  path.write_text(json.dumps(_encode(data), indent=1, allow_nan=False) + '\n')
  return path


def write_results(run_dir: str | pathlib.Path, results: dict[str, Any],
                  name: str = RESULTS_NAME) -> pathlib.Path:
  """Writes `results` to `run_dir/name` (default results.json; inf -> null)."""
  return write_json(pathlib.Path(run_dir) / name, results)


def read_results(path: str | pathlib.Path, error_keys: Sequence[str]) -> dict[str, Any]:
  """Reads a results file; null values of `error_keys` in the samples become inf."""
  results = json.loads(pathlib.Path(path).read_text())
  for row in results.get('samples', []):
    for key in error_keys:
      if key in row and row[key] is None:
        row[key] = math.inf
  return results


def collect(out_dir: str | pathlib.Path, error_keys: Sequence[str],
            name: str = RESULTS_NAME) -> list[dict[str, Any]]:
  """All `*/name` (default results.json) under `out_dir`, sorted by method name."""
  paths = sorted(pathlib.Path(out_dir).glob(f'*/{name}'))
  return sorted((read_results(p, error_keys) for p in paths), key=lambda r: r['method'])


def markdown_table(rows: Sequence[dict[str, Any]],
                   columns: Sequence[tuple[str, str, str]]) -> str:
  """A markdown table: one row per dict, columns (header, key, format spec).

  Keys may be dotted ('metrics.auc@3'); a missing value prints as '-'. A key
  may also be a function of the row that returns the cell's text (or None).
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
      value = key(row) if callable(key) else lookup(row, key)
      cells.append('-' if value is None else format(value, spec))
    lines.append('| ' + ' | '.join(cells) + ' |')
  return '\n'.join(lines) + '\n'
