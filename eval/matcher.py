"""The object matcher's Table IV-style accuracies (known / novel / mixed / known-vs-novel).

    python -m eval.matcher --workdir DIR [--umd ../shared/datasets/UMD_i] [--out FILE]

evaluates the latest readable checkpoint of a ``python -m train.matcher`` run: its saved
``config.json`` rebuilds the same data split (:func:`train.matcher.prepare_data`), and
the protocol and metrics are :mod:`jaxtog.matcher_protocol`'s, the ones training
reports at its end. A missing or broken workdir file is one line naming it, exit 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

from jaxtog import matcher_protocol as mp
from jaxtog.cli import USER_ERRORS, report_user_error
from jaxtog import workdir as workdirs
from train import matcher as tm


def evaluate_workdir(workdir: str | Path, umd: str | None = None) -> dict[str, Any]:
    """``{split name: accuracies}`` of a matcher workdir's latest readable checkpoint."""
    config = workdirs.read_config(workdir)
    if umd is not None:
        config.setdefault("eval", {})["umd"] = umd
    data = tm.prepare_data(config)
    variables = tm.restore_variables(workdir)
    return tm.evaluate_variables(config, data, variables)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.matcher", description=__doc__.split("\n\n")[0])
    ap.add_argument("--workdir", required=True, help="a train.matcher workdir (config.json + checkpoints)")
    ap.add_argument("--umd", default=None, help="UMD_i root (default: the run's eval.umd)")
    ap.add_argument("--out", default=None, help="results JSON (default WORKDIR/eval_results.json)")
    args = ap.parse_args(argv)
    try:
        results = evaluate_workdir(args.workdir, args.umd)
    except USER_ERRORS as e:
        return report_user_error(e)
    print(mp.format_table(results, f"{args.workdir}: one-shot matching accuracy (%)"))
    out = Path(args.out) if args.out else Path(args.workdir) / "eval_results.json"
    mp.write_results(out, results)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
