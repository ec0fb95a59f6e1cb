"""Homography benchmark on RoadScene (the XoFTR paper's protocol), any matcher.

  python tools/eval_homography.py --matcher sift
  python tools/eval_homography.py --matcher xoftr --checkpoint weights_xoftr_640.ckpt

Writes OUT_DIR/<label>/results.json (method, weights, settings, protocol,
metrics, per-sample rows) and match pictures in OUT_DIR/<label>/figures/, then
refreshes OUT_DIR/table.md and OUT_DIR/auc_curves.png over every run found in
OUT_DIR. Protocol details: xoftr_jax/evaluation/homography_benchmark.py and
docs/evaluation.md.
"""
from __future__ import annotations

import argparse
import pathlib

from xoftr_jax.evaluation import homography_benchmark as bench
from xoftr_jax.evaluation import matchers, plotting, report

REPO = pathlib.Path(__file__).resolve().parents[1]
COLUMNS = (('method', 'method', 's'), ('weights', 'weights', 's'),
           ('AUC@3', 'metrics.auc@3', '.1f'), ('AUC@5', 'metrics.auc@5', '.1f'),
           ('AUC@10', 'metrics.auc@10', '.1f'),
           ('< 10 px', 'metrics.under@10', 'd'), ('samples', 'metrics.num_samples', 'd'),
           ('matches', 'metrics.mean_matches', '.1f'),
           ('inliers', 'metrics.mean_inliers', '.1f'),
           ('failures', 'metrics.failures', 'd'),
           ('s / pair', 'metrics.seconds_per_pair', '.3f'))


def parse_args(argv=None) -> argparse.Namespace:
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  matchers.add_arguments(parser)
  parser.add_argument('--data_root', default=str(REPO.parent / 'shared/data/roadscene'))
  parser.add_argument('--split', default='test', choices=('train', 'test', 'all'))
  parser.add_argument('--num_homographies', type=int, default=5)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--ransac_thr', type=float, default=3.0)
  parser.add_argument('--max_pairs', type=int, help='only the first N pairs (quick runs)')
  parser.add_argument('--out_dir', default='eval_results/homography')
  parser.add_argument('--label', help='run folder name (default: the matcher name)')
  parser.add_argument('--num_figures', type=int, default=3)
  return parser.parse_args(argv)


def refresh_summary(out_dir: pathlib.Path, thresholds) -> str:
  """Rewrites table.md and auc_curves.png from every run under `out_dir`."""
  runs = report.collect(out_dir, error_keys=('corner_error',))
  table = report.markdown_table(runs, COLUMNS)
  (out_dir / 'table.md').write_text(table)
  plotting.save_auc_curves(
      out_dir / 'auc_curves.png',
      {r['label']: [s['corner_error'] for s in r['samples']] for r in runs},
      thresholds, unit='px', title='RoadScene homography: corner error')
  return table


def main(argv=None) -> None:
  args = parse_args(argv)
  protocol = bench.HomographyProtocol(num_homographies=args.num_homographies,
                                      seed=args.seed, ransac_thr=args.ransac_thr)
  matcher = matchers.from_arguments(args)
  out_dir = pathlib.Path(args.out_dir)
  run_dir = out_dir / (args.label or matcher.name)
  results = bench.run(matcher, args.data_root, protocol, split=args.split,
                      max_pairs=args.max_pairs, figures_dir=run_dir / 'figures',
                      num_figures=args.num_figures)
  results['label'] = args.label or matcher.name
  path = report.write_results(run_dir, results)
  print(f'wrote {path}')
  print(refresh_summary(out_dir, protocol.auc_thresholds))


if __name__ == '__main__':
  main()
