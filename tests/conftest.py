"""Suite-wide test ordering (no fixtures here).

The suite runs on two xdist workers with ``--dist loadfile`` (pyproject.toml), which hands out
whole files in collection order. Alphabetical order put the longest file, test_train_gsmr.py
(a 210 s overfit), near the end, so one worker finished minutes after the other. The files of the
slowest tests (``--durations`` of the 2-core CPU suite, 2026-12-24) therefore go first, longest
first, and the many short files fill in behind them. The set of tests and each file's own order
are unchanged.
"""
from __future__ import annotations

FIRST = ("test_train_gsmr.py", "test_cli_edges.py", "test_models_components.py",
         "test_models_grasp_rcnn.py", "test_affcorrs.py", "test_sim_trials.py",
         "test_predict.py", "test_models_gsmr.py", "test_train_detectors.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(FIRST)}
    # a stable sort on the file's rank keeps every file's items together and in their order
    items.sort(key=lambda item: rank.get(item.path.name, len(FIRST)))
