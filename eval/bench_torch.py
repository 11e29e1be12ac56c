"""torchvision ``maskrcnn_resnet50_fpn`` training speed: the baseline of ``eval.bench_gsmr``.

    python -m eval.bench_torch --setting eager|fast|compile|fp32 [--batch-size 32] [--steps 10]

One full SGD training step (2 classes, no pretrained weights, ``min_size=480,
max_size=640`` so it keeps 480 x 640; momentum, weight decay, gradient clipping 5) on
``jaxtog.models.gsmr.dummy_batch``'s boxes and masks. Settings:

* ``eager``: bf16 autocast, default (NCHW) layout -- as torchvision users run it;
* ``fast``: its fastest honest eager form: bf16 autocast, channels-last weights and
  activations, TF32 for what stays float32, fused SGD, foreach gradient clipping;
* ``compile``: ``fast`` plus ``torch.compile`` of the backbone + FPN (the part with
  static shapes; the RoI heads' shapes change every step);
* ``fp32``: float32, NCHW.

Each step is synchronised and timed; the first ``--warmup`` steps (cuDNN autotuning,
and for ``compile`` the compilation) are timed apart. Prints one JSON line. Meant to
run in its own process (``eval.bench_gsmr`` starts it so), so it and JAX never share
GPU memory.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Sequence

import numpy as np

from eval.bench_components import spread

SETTINGS = ("eager", "fast", "compile", "fp32")


def torch_train(setting: str, batch_size: int, height: int, width: int, steps: int, warmup: int,
                seed: int = 0, device: str = "cuda") -> dict[str, Any]:
    """Images/s of torchvision Mask R-CNN R50-FPN training in ``setting`` (``device="cpu"``
    only to check this code where no GPU is)."""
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
    fast = setting in ("fast", "compile")
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = fast
    torch.backends.cudnn.allow_tf32 = fast
    torch.manual_seed(seed)
    model = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=2,
                                  min_size=min(height, width), max_size=max(height, width)).to(dev).train()
    if fast:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.SGD(model.parameters(), lr=0.002, momentum=0.9, weight_decay=1e-4,
                          **({"fused": True} if fast and device == "cuda" else {}))
    if setting == "compile":
        model.backbone = torch.compile(model.backbone)
    b = dummy_batch(GSMRConfig(image_size=(height, width)), batch_size, seed)
    images = [torch.from_numpy(b["scene"][i]).permute(2, 0, 1).float().div(255).to(dev) for i in range(batch_size)]
    targets = []
    for i in range(batch_size):
        v = b["gt_valid"][i]
        targets.append({"boxes": torch.from_numpy(b["gt_boxes"][i][v]).to(dev),
                        "labels": torch.ones(int(v.sum()), dtype=torch.int64, device=dev),
                        "masks": torch.from_numpy(b["gt_masks"][i][v].astype(np.uint8)).to(dev)})
    autocast = setting != "fp32"

    def step():
        with torch.autocast(device, dtype=torch.bfloat16, enabled=autocast):
            losses = model(images, targets)
            loss = sum(losses.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0, foreach=fast or None)
        opt.step()
        return loss

    warm, times, losses = [], [], []
    try:
        for _ in range(warmup):
            t = time.perf_counter()
            losses.append(float(step().detach()))
            sync()
            warm.append(time.perf_counter() - t)
        for _ in range(steps):
            t = time.perf_counter()
            loss = step()
            sync()
            times.append(time.perf_counter() - t)
            losses.append(float(loss.detach()))
    except torch.cuda.OutOfMemoryError:
        return {"skipped": f"out of GPU memory at batch {batch_size}", "setting": setting}
    res = {"setting": setting, "images_per_s": batch_size / float(np.median(times)), "step": spread(times),
           "warmup_s": warm, "loss_trace": losses, "loss": losses[-1], "torch": torch.__version__,
           "torchvision": torchvision.__version__, "device": torch.cuda.get_device_name() if device == "cuda" else device,
           "peak_memory_gb": torch.cuda.max_memory_allocated() / 2 ** 30 if device == "cuda" else None}
    return res


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.bench_torch", description=__doc__.split("\n\n")[0])
    ap.add_argument("--setting", choices=SETTINGS, default="eager")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--device", default="cuda", help="cuda; cpu only to check this code")
    args = ap.parse_args(list(argv) if argv is not None else None)
    t0 = time.perf_counter()
    res = torch_train(args.setting, args.batch_size, *args.size, args.steps, args.warmup, device=args.device)
    res["wall_s"] = time.perf_counter() - t0
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
