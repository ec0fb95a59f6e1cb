"""Evaluation: metrics, the matcher interface with baselines, and the benchmarks.

`metrics` (pose / epipolar / AUC, ported from the official code), `matchers`
(interface + adapters), `pose_benchmark` (METU-VisTIR relative pose),
`homography_benchmark` (RoadScene homography), `plotting` and `report`
(pictures, JSON and tables). Entry points: tools/eval_pose.py and
tools/eval_homography.py.
"""
