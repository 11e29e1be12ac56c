"""GSMR-CNN speed: training images/s, torchvision's Mask R-CNN as the baseline, and
batch-1 inference latency, in one command. Prints one JSON line.

    python -m eval.bench_gsmr                                  # paper config: ResNet-50, 480x640, batch 32
    python -m eval.bench_gsmr --batch-size 16 --steps 10
    python -m eval.bench_gsmr --config tiny --steps 2          # CPU smoke test
    python -m eval.bench_gsmr --data DIR                       # + host input pipeline images/s
    python -m eval.bench_gsmr --profile /tmp/prof              # + a profiler trace of 3 steps and
                                                               #   where their device time goes

What is timed (warm-up and compilation excluded, a few timed steps each):

* ours: the real training step of :mod:`train.loop` (jitted, donated, data-parallel over
  all local devices, SGD + clipping + weight decay, bf16 compute) on one device-resident
  batch of the contract's shapes (``jaxtog.models.gsmr.dummy_batch``: 480 x 640 scenes,
  no padding to square, up to 5 instances with masks and 10 grasps each);
* baseline: torchvision ``maskrcnn_resnet50_fpn`` (2 classes, no pretrained weights,
  ``min_size=480, max_size=640`` so it keeps 480 x 640), a full SGD training step at the
  same batch size with the same boxes and masks, bf16 autocast (``--torch-fp32`` adds a
  float32 run). It runs first, in a subprocess, so it and JAX never share GPU memory;
  skipped with a message when torch/torchvision are absent;
* inference: ``GSMRCNN.detect`` on one (scene, target) pair, jitted, median latency;
* with ``--data``: the host pipeline alone (:class:`jaxtog.data.pipeline.Prefetcher`
  with the config's workers) -- whether the input keeps up with the device.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np


# ============================================================================ torchvision
def torch_baseline(batch_size: int, height: int, width: int, steps: int, warmup: int,
                   dtype: str, seed: int = 0, device: str = "cuda") -> dict[str, Any]:
    """torchvision Mask R-CNN R50-FPN training images/s at ``batch_size`` x H x W
    (``device="cpu"`` only to check this code where no GPU is)."""
    try:
        import torch
        import torchvision
        from torchvision.models.detection import maskrcnn_resnet50_fpn
    except Exception as e:  # noqa: BLE001 -- ImportError, or a broken torchvision build
        return {"skipped": f"torch/torchvision unavailable ({type(e).__name__}: {e})"}
    if device == "cuda" and not torch.cuda.is_available():
        return {"skipped": "torch sees no CUDA device (a CPU baseline would say nothing)"}
    from jaxtog.models.gsmr import GSMRConfig, dummy_batch
    dev = torch.device(device)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    torch.backends.cudnn.benchmark = True
    model = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=2,
                                  min_size=min(height, width), max_size=max(height, width)).to(dev).train()
    opt = torch.optim.SGD(model.parameters(), lr=0.002, momentum=0.9, weight_decay=1e-4)
    b = dummy_batch(GSMRConfig(image_size=(height, width)), batch_size, seed)
    images = [torch.from_numpy(b["scene"][i]).permute(2, 0, 1).float().div(255).to(dev) for i in range(batch_size)]
    targets = []
    for i in range(batch_size):
        v = b["gt_valid"][i]
        targets.append({"boxes": torch.from_numpy(b["gt_boxes"][i][v]).to(dev),
                        "labels": torch.ones(int(v.sum()), dtype=torch.int64, device=dev),
                        "masks": torch.from_numpy(b["gt_masks"][i][v].astype(np.uint8)).to(dev)})
    autocast = dtype == "bfloat16"

    def step():
        with torch.autocast(device, dtype=torch.bfloat16, enabled=autocast):
            losses = model(images, targets)
            loss = sum(losses.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        return loss

    try:
        for _ in range(warmup):
            step()
        sync()
        t = time.perf_counter()
        for _ in range(steps):
            loss = step()
        sync()
        dt = time.perf_counter() - t
    except torch.cuda.OutOfMemoryError:
        return {"skipped": f"out of GPU memory at batch {batch_size}"}
    return {"images_per_s": batch_size * steps / dt, "step_ms": 1000 * dt / steps, "dtype": dtype,
            "loss": float(loss.detach()), "torch": torch.__version__, "torchvision": torchvision.__version__,
            "peak_memory_gb": torch.cuda.max_memory_allocated() / 2 ** 30 if device == "cuda" else None,
            "device": torch.cuda.get_device_name() if device == "cuda" else device}


def torch_baseline_subprocess(args, height: int, width: int, dtype: str) -> dict[str, Any]:
    """Run :func:`torch_baseline` in a fresh process (its GPU memory is gone after)."""
    cmd = [sys.executable, "-m", "eval.bench_gsmr", "--torch-only", dtype, "--batch-size", str(args.batch_size),
           "--steps", str(args.torch_steps), "--warmup", str(args.warmup), "--size", str(height), str(width)]
    # JAX is imported there (dummy_batch) but must never claim the GPU.
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=args.torch_timeout,
                             cwd=Path(__file__).resolve().parents[1], env=env)
    except subprocess.TimeoutExpired:
        return {"skipped": f"torchvision baseline took over {args.torch_timeout} s"}
    for line in reversed(out.stdout.splitlines()):
        if line.startswith("{"):
            return json.loads(line)
    return {"skipped": f"torchvision baseline failed (exit {out.returncode}): {out.stderr.strip()[-800:]}"}


# ============================================================================ ours
def bench_train(config: dict, batch_size: int, steps: int, warmup: int,
                profile_dir: str | None = None, profile_steps: int = 3) -> tuple[dict[str, Any], Any]:
    import jax
    from eval import profile_summary
    from jaxtog.models.gsmr import dummy_batch
    from train import gsmr, loop

    mcfg = gsmr.model_config(config)
    init_fn, loss_fn = gsmr.make_model_fns(mcfg)
    mesh = loop.make_mesh()
    if batch_size % mesh.size:
        raise SystemExit(f"--batch-size {batch_size} is not divisible by {mesh.size} devices")
    tx, sched = loop.make_optimizer(config["optim"], 10_000)
    t0 = time.perf_counter()
    state = loop.create_state(init_fn, tx, jax.random.key(0), mesh)
    jax.block_until_ready(state)
    t_init = time.perf_counter() - t0
    step = loop.make_train_step(loss_fn, tx, sched, mesh, seed=0)
    local = batch_size // jax.process_count()
    batch = loop.shard_batch(dummy_batch(mcfg, local, 0), mesh)
    t0 = time.perf_counter()
    for _ in range(max(warmup, 1)):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch)
    jax.block_until_ready((state, m))
    dt = time.perf_counter() - t0
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    res = {"images_per_s": batch_size * steps / dt, "step_ms": 1000 * dt / steps,
           "init_s": t_init, "compile_and_warmup_s": t_compile, "loss": float(m["loss"]),
           "finite": bool(m["finite"] > 0), "params_m": n_params / 1e6, "devices": mesh.size,
           "dtype": mcfg.dtype}
    if profile_dir:
        (state, _), res["profile"] = profile_summary.profile_calls(step, (state, batch), profile_dir, "train_step",
                                                   profile_steps, carry=0)
    return res, state




def bench_detect(config: dict, state, iters: int, profile_dir: str | None = None) -> dict[str, Any]:
    import jax
    from eval import profile_summary
    from jaxtog.models.gsmr import GSMRCNN, dummy_batch
    from train import gsmr

    mcfg = gsmr.model_config(config)
    model = GSMRCNN(mcfg)
    variables = jax.device_put(jax.device_get(state.variables()), jax.devices()[0])
    b = dummy_batch(mcfg, 1, 1)
    scene, target = jax.device_put(b["scene"]), jax.device_put(b["target"])
    detect = jax.jit(lambda v, s, t: model.apply(v, s, t, method=GSMRCNN.detect))
    t0 = time.perf_counter()
    jax.block_until_ready(detect(variables, scene, target))
    t_compile = time.perf_counter() - t0
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(detect(variables, scene, target))
        times.append(time.perf_counter() - t)
    res = {"latency_ms_median": 1000 * float(np.median(times)), "latency_ms_mean": 1000 * float(np.mean(times)),
           "compile_s": t_compile, "iters": iters}
    if profile_dir:
        _, res["profile"] = profile_summary.profile_calls(detect, (variables, scene, target), profile_dir, "detect_b1", 10)
    return res


def bench_pipeline(config: dict, root: str, batches: int) -> dict[str, Any]:
    from jaxtog.data.pipeline import GSMRBatches, Prefetcher
    from train import gsmr

    mcfg = gsmr.model_config(config)
    ecfg = gsmr.example_config(config, mcfg)
    reader, _ = gsmr.training_reader(Path(root), config["dataset"].get("split", "image"),
                                     config["dataset"].get("train_split"))
    tc = config["train"]
    src = GSMRBatches(reader, int(tc["batch_size"]), ecfg, seed=0)
    with Prefetcher(src, workers=int(tc.get("workers", 0)), mode=tc.get("prefetch", "process")) as pf:
        next(pf)                               # workers started, first batch out
        t = time.perf_counter()
        for _ in range(batches):
            next(pf)
        dt = time.perf_counter() - t
        transport = pf.transport
    return {"images_per_s": int(tc["batch_size"]) * batches / dt, "workers": int(tc.get("workers", 0)),
            "transport": transport, "batches": batches}


# ============================================================================ main
def parse_args(argv):
    ap = argparse.ArgumentParser(prog="python -m eval.bench_gsmr", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="paper", help="paper | quick | tiny | a config .py")
    ap.add_argument("--batch-size", type=int, help="global batch (default: the config's)")
    ap.add_argument("--steps", type=int, default=10, help="timed training steps (ours)")
    ap.add_argument("--torch-steps", type=int, default=5, help="timed training steps (torchvision)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--infer-iters", type=int, default=20)
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--torch-fp32", action="store_true", help="also time torchvision in float32")
    ap.add_argument("--torch-timeout", type=int, default=240)
    ap.add_argument("--data", help="also time the host input pipeline on this OCID-layout folder")
    ap.add_argument("--pipeline-batches", type=int, default=20)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--profile", metavar="DIR", help="also trace a few training steps and detect calls here "
                    "(JAX profiler, perfetto) and print where their device time goes")
    ap.add_argument("--profile-steps", type=int, default=3)
    ap.add_argument("--torch-only", choices=("bfloat16", "float32"), help=argparse.SUPPRESS)
    ap.add_argument("--size", type=int, nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--torch-device", default="cuda", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.torch_only:
        print(json.dumps(torch_baseline(args.batch_size, *args.size, args.torch_steps, args.warmup,
                                        args.torch_only, device=args.torch_device)))
        return 0
    from train import gsmr
    config = gsmr.load_config(args.config)
    for item in args.set:
        gsmr.apply_override(config, item)
    if args.batch_size:
        config["train"]["batch_size"] = args.batch_size
    args.batch_size = int(config["train"]["batch_size"])
    mcfg = gsmr.model_config(config)
    h, w = mcfg.image_size
    t_start = time.perf_counter()
    result: dict[str, Any] = {"config": args.config, "backbone": mcfg.backbone, "image_size": [h, w],
                              "batch_size": args.batch_size}
    baselines = {}
    if not args.no_torch:                      # first, before JAX takes the GPU
        for dt in ("bfloat16",) + (("float32",) if args.torch_fp32 else ()):
            print(f"torchvision maskrcnn_resnet50_fpn, batch {args.batch_size}, {h}x{w}, {dt} ...", file=sys.stderr)
            baselines[dt] = torch_baseline_subprocess(args, h, w, dt)
            print(f"  {baselines[dt]}", file=sys.stderr)
    import jax
    result["device"] = f"{jax.device_count()} x {jax.devices()[0].device_kind}"
    print(f"ours: {mcfg.backbone} {h}x{w} batch {args.batch_size} on {result['device']} ...", file=sys.stderr)
    train_res, state = bench_train(config, args.batch_size, args.steps, args.warmup, args.profile,
                                   args.profile_steps)
    result["train"] = train_res
    print(f"  { {k: v for k, v in train_res.items() if k != 'profile'} }", file=sys.stderr)
    result["detect_b1"] = bench_detect(config, state, args.infer_iters, args.profile)
    print(f"  detect { {k: v for k, v in result['detect_b1'].items() if k != 'profile'} }", file=sys.stderr)
    if baselines:
        result["torchvision"] = baselines
        ref = baselines.get("bfloat16", {}).get("images_per_s")
        if ref:
            result["speedup_vs_torchvision_bf16"] = train_res["images_per_s"] / ref
    if args.data:
        result["pipeline"] = bench_pipeline(config, args.data, args.pipeline_batches)
    result["wall_s"] = time.perf_counter() - t_start
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
