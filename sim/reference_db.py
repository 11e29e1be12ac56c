"""The OS-TOG reference database of a synthetic dataset: ``DIR/reference/database.json``.

One top-view reference image per category (instance 0 alone on the table) with its object
and affordance masks, and the tasks; written by :func:`sim.make_dataset.generate`.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from jaxtog.affordances import affordance_id
from sim.dataset_config import DatasetConfig, instance_seed
from sim.label_images import geom_luts
from sim.objects import CATEGORIES, get_category, make_object
from sim.scene import SceneSpec

TASKS: tuple[tuple[str, str], ...] = (
    ("transport", ""), ("handover", "NOT grasp"), ("hammering", "grasp"), ("scooping", "NOT scoop"),
    ("writing", "grasp"), ("screwing", "NOT screw"), ("cutting", "NOT cut"), ("filing", "NOT file"),
    ("frying", "NOT fry"), ("loosening", "NOT loosen"), ("unscrewing", "NOT unscrew"),
    ("holding", "NOT hold"), ("pouring", "NOT contain"), ("supporting", "NOT support"),
)


def reference_scene(cfg: DatasetConfig, category: str) -> SceneSpec:
    """Instance 0 of ``category`` alone on the table, seen straight from above."""
    from sim.scene import CameraSpec, object_instance, settle
    from sim.objects.primitives import aabb
    model = make_object(category, instance_seed(cfg, category, 0))
    rest = np.asarray(get_category(category).rest[0][0])
    lo, _ = aabb(model.geom_array().transformed(np.zeros(3), rest))
    obj = object_instance(model, 1, (0.0, 0.0, -lo[2] + 0.002), rest)
    lights = [{"pos": [0.3, -0.3, 2.0], "dir": [-0.15, 0.15, -1.0], "diffuse": [0.6] * 3,
               "specular": [0.2] * 3, "castshadow": True, "directional": True}]
    spec = SceneSpec(objects=[obj], cameras={}, lights=lights,
                     headlight={"ambient": [0.3] * 3, "diffuse": [0.25] * 3},
                     texture_seed=instance_seed(cfg, category, 0), scene_index=-1, seed=cfg.seed)
    spec, _ = settle(spec, max_steps=300)
    lo, hi = aabb(spec.objects[0].world_geoms())
    centre = (lo + hi) / 2
    extent = max(hi[0] - lo[0], (hi[1] - lo[1]) * cfg.width / cfg.height)
    dist = max(0.25, 1.4 * extent / (2 * np.tan(np.radians(45) / 2)) * cfg.height / cfg.width + hi[2])
    cam = CameraSpec("top", 45.0, cfg.width, cfg.height, np.array([centre[0], centre[1], dist]),
                     np.eye(3))
    return dataclasses.replace(spec, cameras={"top": cam})


def write_reference_database(out: Path, cfg: DatasetConfig, renderer) -> Path:
    """One reference image per category with object and affordance masks + the tasks."""
    import cv2
    from sim.render import compile_scene
    ref = out / "reference"
    ref.mkdir(parents=True, exist_ok=True)
    objects = []
    for c in CATEGORIES:
        spec = reference_scene(cfg, c)
        model, data = compile_scene(spec)
        renderer.load(model, spec)
        vr = renderer.render(data, "top")
        inst, _, _, aff = geom_luts(model, spec)
        mask = vr.lookup(inst) > 0
        bits = vr.lookup(aff)
        cv2.imwrite(str(ref / f"{c}.png"), cv2.cvtColor(vr.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(ref / f"{c}_mask.png"), mask.astype(np.uint8) * 255)
        affs = []
        for a in get_category(c).affordances:
            m = (bits & (1 << (affordance_id(a) - 1))) > 0
            cv2.imwrite(str(ref / f"{c}_{a}.png"), m.astype(np.uint8) * 255)
            affs.append({"name": a, "mask_path": f"{c}_{a}.png"})
        objects.append({"name": c, "img_path": f"{c}.png", "mask_path": f"{c}_mask.png", "affordances": affs})
    db = {"objects": objects, "tasks": [{"name": n, "constraints": k} for n, k in TASKS]}
    path = ref / "database.json"
    path.write_text(json.dumps(db, indent=1))
    return path
