"""Host input pipeline speed: GSMR-CNN batches per second from an OCID-layout folder, read
from the PNGs and from the decoded-sample cache (``train.decode_cache``), side by side, with
the config's ``train.workers`` processes. Prints one JSON line.

    python -m eval.bench_pipeline --data DIR [--config quick] [--batches 20] [--set train.workers=14]

Compare the figure with the training step's images/s (``python -m eval.bench_gsmr``): the
GPU waits for input whenever the pipeline is the slower of the two. ``python -m
eval.bench_gsmr --data DIR`` runs this too, after its own table.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence


def bench_pipeline(config: dict, root: str, batches: int) -> dict[str, Any]:
    """Host input pipeline images/s on ``root`` with the config's workers, reading the PNGs
    and then from the decoded-sample cache (``train.decode_cache``), side by side."""
    from jaxtog.data.pipeline import GSMRBatches, Prefetcher
    from train import gsmr, loop

    mcfg = gsmr.model_config(config)
    ecfg = gsmr.example_config(config, mcfg)
    reader, _ = gsmr.training_reader(Path(root), config["dataset"].get("split", "image"),
                                     config["dataset"].get("train_split"))
    tc = config["train"]
    out: dict[str, Any] = {"workers": int(tc.get("workers", 0)), "batches": batches}
    for decode in (False, True):
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as wd, \
                loop.training_source(reader, wd, {**tc, "decode_cache": decode}) as source:
            built = time.perf_counter() - t0
            src = GSMRBatches(source, int(tc["batch_size"]), ecfg, seed=0)
            with Prefetcher(src, workers=int(tc.get("workers", 0)), mode=tc.get("prefetch", "process")) as pf:
                next(pf)                               # workers started, first batch out
                t = time.perf_counter()
                for _ in range(batches):
                    next(pf)
                dt = time.perf_counter() - t
                transport = pf.transport
        key = "decoded_cache" if decode else "png_reader"
        out[key] = {"images_per_s": int(tc["batch_size"]) * batches / dt, "transport": transport,
                    **({"build_s": built} if decode else {})}
        print(f"host pipeline ({key}): {out[key]['images_per_s']:.0f} images/s"
              + (f" after a {built:.1f} s decode pass" if decode else ""), file=sys.stderr, flush=True)
    out["images_per_s"] = out["decoded_cache" if tc.get("decode_cache") else "png_reader"]["images_per_s"]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    from jaxtog.cli import USER_ERRORS, report_user_error
    from jaxtog.configs import apply_override
    from train import gsmr
    ap = argparse.ArgumentParser(prog="python -m eval.bench_pipeline", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="an OCID-grasp layout folder")
    ap.add_argument("--config", default="quick")
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    try:
        config = gsmr.load_config(args.config)
        for item in args.set:
            apply_override(config, item)
        result = bench_pipeline(config, args.data, args.batches)
    except USER_ERRORS as e:
        return report_user_error(e)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
