"""GSMR-CNN r18_adamw: the recipe issue 15's A/B chose, and ``python -m train.gsmr``'s GPU default.

    python -m train.gsmr                                   # on a GPU: this config, image-wise
    python -m train.gsmr --config r18_adamw --split object --workdir runs/gsmr_r18_adamw_obj

``quick`` (ResNet-18, fc 512, 480 x 640, batch 32, warm-up 200) with AdamW (lr 2e-4, weight
decay 0.05) in place of the paper's SGD, on a 9,000-step schedule (lr x 0.1 at 7,200).
From random weights, AdamW beat SGD at equal steps on the selection set (seed 2, never the
test set): box AP 7.8 vs 3.7 at score 0.9, 17.5 vs 11.7 at 0.05, after 1,000 steps each
(H200, 2026-12-23, ``AB_TEST=1 bash eval/gpu/gsmr_recipe.sh ab 1000 3000 5500``).

The schedule's length, on the image-wise test set at score 0.9 (the protocol's threshold):
- 5,500 steps (lr x 0.1 at 4,400): 9.6 minutes of GPU time over two chained calls (H100,
  2026-12-24, commit fc7f5fd, ``bash eval/gpu/gsmr_recipe.sh continue adamw 360`` then
  ``... 190``), compile included: box AP 39.0, mask AP 45.0, GA 69.9 %;
- 9,000 steps (x 0.1 at 7,200), this default: 11.3 minutes over two chained calls (H200,
  2026-12-24, commit 7f0a35c, ``EVAL=none bash eval/gpu/gsmr_recipe.sh continue adamw 500
  9000`` then ``... 230 9000``): box AP 43.6, mask AP 51.3, GA 75.5 %. Both fit issue 15's
  20 minutes of training. The longer one is better on Tables I/II and the composites; simulated
  Table III did not move (detected 50.5 % in both). This comparison is on the test set (9,000
  was the only length tried, named before the run), so it is an ablation, not a selection.

It also turns on the four speed switches that compute the same function (fused GroupNorm,
float32-accumulating RoIAlign backward, packed NMS, per-level proposal top-k): ``quick``
trained 456 -> 619 images/s with them (1.36x, H200, 2026-12-24, ``python -m
eval.bench_gsmr --variants quick:base,quick:all``), its loss over 5 steps within 3.8e-4 of the
reference path. ``paper`` and ``quick`` keep the reference implementations, as the
benchmark's ``base``.
"""
from jaxtog.models.detector import EXACT_SPEED_SWITCHES
from train.configs import gsmr_quick


def get_config() -> dict:
    c = gsmr_quick.get_config()
    c["train"].update(steps=9000, checkpoint_every=500)
    c["optim"].update(name="adamw", lr=2e-4, weight_decay=0.05)
    c["model"].update(EXACT_SPEED_SWITCHES)
    return c
