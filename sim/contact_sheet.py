"""A contact sheet PNG of a synthetic dataset (``python -m sim.make_dataset --sheet PNG``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxtog.affordances import AFFORDANCES, affordance_id


def contact_sheet(root: str | Path, out: str | Path, scenes: int = 4, size: int = 280,
                  max_bytes: int = 300_000) -> Path:
    """A PNG of a few scenes (masks, grasps, affordances) and every reference object.

    Colours are reduced (k-means palette) until the file is under ``max_bytes``.
    """
    import cv2
    from jaxtog import viz
    from jaxtog.data.io import read_label_image
    from jaxtog.data.ocid import OCIDGrasp
    from jaxtog.database import load_database
    root = Path(root)
    reader = OCIDGrasp(root, None)
    tiles = []
    for i in np.linspace(0, len(reader) - 1, min(scenes, len(reader))).round().astype(int):
        s = reader[int(i)]
        p = reader.paths(int(i))
        bits = read_label_image(p["sequence"] / "affordance" / p["rgb"].name)
        s.affordance_masks = np.stack([(bits >> k) & 1 > 0 for k in range(len(AFFORDANCES))])
        tiles.append(viz.draw_sample(s, size=size, max_grasps=8, title=p["rgb"].name))
    top = viz.make_grid(tiles, cols=2)
    db = load_database(root / "reference" / "database.json")
    thumbs = []
    for o in db.objects.values():
        full = np.zeros((len(AFFORDANCES),) + o.mask.shape, bool)
        for name, m in o.parts.items():
            full[affordance_id(name) - 1] = m
        pic = viz.overlay_affordances(o.image, full, alpha=0.45, legend=False)
        pic = cv2.resize(pic, (top.shape[1] // 8 - 6, (top.shape[1] // 8 - 6) * 3 // 4), interpolation=cv2.INTER_AREA)
        viz.put_label(pic, o.name, (2, 2))
        thumbs.append(pic)
    strip = viz.make_grid(thumbs, cols=8)[:, :top.shape[1]]
    strip = np.pad(strip, ((0, 0), (0, top.shape[1] - strip.shape[1]), (0, 0)), constant_values=255)
    sheet = np.concatenate([top, strip], 0)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for k in (128, 64, 32, 16):
        px = sheet.reshape(-1, 3).astype(np.float32)
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
        cv2.setRNGSeed(0)
        _, lab, centres = cv2.kmeans(px, k, None, crit, 1, cv2.KMEANS_PP_CENTERS)
        small = centres.astype(np.uint8)[lab.ravel()].reshape(sheet.shape)
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(small[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if ok and len(buf) <= max_bytes:
            break
    out.write_bytes(buf.tobytes())
    return out
