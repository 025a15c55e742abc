"""LiteSAM training on the shipped orthophotos, and the matcher evaluation harness.

    orthonav train-matcher --config matcher/training/configs/cpu_256.toml   # resumable
    orthonav export-matcher checkpoints/litesam/best.pt                      # -> matcher/weights/
    orthonav eval-matcher --json runs/eval_matcher.json

Modules: config (TOML -> pydantic), data (pairs with homography ground truth and hold-out
strips; camera effects from sim.effects, the only part of sim that matcher may import),
supervision (coarse/fine targets), losses, trainer (loop, EMA, checkpoints, export),
evaluate (metrics and pair sets). Importing this package does not import torch; the trainer does.
"""
