"""Export any reader's :class:`Sample` s to a COCO instances JSON.

Standard fields: ``images`` (``id``, ``file_name``, ``width``, ``height``),
``annotations`` (``id``, ``image_id``, ``category_id``, ``bbox`` ``[x, y, w, h]``,
``area``, ``iscrowd`` 0, ``segmentation`` as compressed RLE or polygons) and
``categories``. Extra fields that pycocotools carries along untouched:

* ``annotation["grasps"]``: the instance's valid grasps, ``[[x, y, w, h, theta], ...]``
  in this project's convention (pixels, theta radians, see :mod:`jaxtog.geometry`);
* ``annotation["affordances"]``: ``{name: RLE}`` of the sample's affordance masks within
  this instance (only non-empty ones, only when the sample has affordance masks);
* ``category["dataset_id"]``: the reader's own id (COCO ids are shifted by
  ``category_id_offset`` -- by default +1 when a reader uses id 0, since COCO reserves 0).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from jaxtog.affordances import AFFORDANCES
from jaxtog.data.schema import Sample


def encode_rle(mask: np.ndarray) -> dict:
    """``[H, W] bool`` -> COCO compressed RLE with a JSON-ready ``counts`` string."""
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode("ascii")
    return rle


def mask_to_polygons(mask: np.ndarray) -> list[list[float]]:
    """Outer contours of ``[H, W] bool`` as COCO polygons (>= 3 points).

    Approximate: holes are lost and the polygon runs through the boundary pixels' centres,
    so rasterising it back loses up to a pixel along the boundary. Use RLE to be exact.
    """
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    # +0.5: contour points are pixel indices, COCO polygons continuous coordinates.
    return [(c.reshape(-1, 2).astype(np.float64) + 0.5).ravel().round(2).tolist()
            for c in contours if len(c) >= 3]


def _image_entry(sample: Sample, image_id: int, image_root: str | Path | None) -> dict:
    path = str(sample.meta.get("path", f"image_{image_id}"))
    if image_root is not None:
        try:
            path = Path(path).relative_to(image_root).as_posix()
        except ValueError:
            pass
    return {"id": image_id, "file_name": path, "width": sample.width, "height": sample.height}


def samples_to_coco(samples: Iterable[Sample], *, segmentation: str = "rle",
                    category_id_offset: int | None = None, image_root: str | Path | None = None,
                    info: dict | None = None) -> dict:
    """Samples -> a COCO dict (see the module docstring for the fields).

    Args:
      segmentation: "rle" (exact) or "polygon" (outer contours); samples without masks
        get their box as the polygon either way.
      category_id_offset: added to reader ids; None = 1 if any reader id is 0 else 0.
      image_root: ``file_name`` relative to this folder when possible.

    Each sample is checked with :meth:`Sample.validate` first (ValueError naming its
    path), so no NaN, empty box or far-out grasp is written.
    """
    if segmentation not in ("rle", "polygon"):
        raise ValueError(f"segmentation must be 'rle' or 'polygon', got {segmentation!r}")
    samples = list(samples)
    for i, s in enumerate(samples, start=1):
        s.validate(str(s.meta.get("path", f"sample {i}")))
    names: dict[int, str] = {}
    for s in samples:
        for cid, name in zip(s.category_ids.tolist(), s.category_names):
            if names.setdefault(int(cid), name) != name:
                raise ValueError(f"category id {cid} is both {names[int(cid)]!r} and {name!r} "
                                 f"({s.meta.get('path', '?')})")
    offset = category_id_offset if category_id_offset is not None else int(0 in names)
    out = {"info": dict(info or {}), "licenses": [], "images": [], "annotations": [],
           "categories": [{"id": cid + offset, "name": n, "supercategory": n, "dataset_id": cid}
                          for cid, n in sorted(names.items())]}
    ann_id = 0
    for image_id, s in enumerate(samples, start=1):
        out["images"].append(_image_entry(s, image_id, image_root))
        for i in range(s.num_instances):
            ann_id += 1
            x1, y1, x2, y2 = (float(v) for v in s.boxes[i])
            box_poly = [[x1, y1, x2, y1, x2, y2, x1, y2]]
            if s.masks is not None:
                m = s.masks[i]
                area = float(m.sum())
                seg = encode_rle(m) if segmentation == "rle" else (mask_to_polygons(m) or box_poly)
            else:
                area, seg = (x2 - x1) * (y2 - y1), box_poly
            ann = {"id": ann_id, "image_id": image_id, "category_id": int(s.category_ids[i]) + offset,
                   "bbox": [x1, y1, x2 - x1, y2 - y1], "area": area, "iscrowd": 0,
                   "segmentation": seg,
                   "grasps": s.grasps[i][s.grasp_valid[i]].astype(float).round(4).tolist()}
            if s.affordance_masks is not None:
                inside = s.affordance_masks & (s.masks[i] if s.masks is not None else True)
                ann["affordances"] = {AFFORDANCES[k]: encode_rle(inside[k])
                                      for k in range(min(len(AFFORDANCES), len(inside))) if inside[k].any()}
            out["annotations"].append(ann)
    return out


def save_coco(samples: Iterable[Sample], path: str | Path, **kwargs) -> dict:
    """:func:`samples_to_coco` written to ``path`` (folders created). Returns the dict."""
    coco = samples_to_coco(samples, **kwargs)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(coco, allow_nan=False))
    return coco
