"""Small fixture trees in each dataset's real layout, shared by the reader tests.

The reader tests (tests/test_data_*.py, tests/test_database.py) write these trees and
check what the readers make of them; tests/test_fuzz_readers.py mutates the same trees.
Every writer takes the folder to write under and returns the path the reader opens.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import scipy.io

H, W = 48, 64                 # OCID, Jacquard, UMD and UMD_i fixture images
DB_H, DB_W = 24, 32           # database fixture images


# ---------------------------------------------------------------------- OCID-grasp
OCID_SEQ = "ARID20/table/top/seq08"


def rect(x0, y0, x1, y1, x2, y2, x3, y3) -> str:
    """One Cornell/OCID rectangle: 4 ``x y`` lines."""
    return f"{x0} {y0}\n{x1} {y1}\n{x2} {y2}\n{x3} {y3}\n"


def ocid_instances() -> np.ndarray:
    inst = np.zeros((H, W), np.uint8)
    inst[5:20, 5:25] = 1      # ball
    inst[25:45, 30:60] = 2    # coffee_mug
    inst[5:15, 40:60] = 3     # a second ball
    return inst


def write_ocid_tree(root: Path, names=("result_a.png", "result_b.png")) -> Path:
    """Two images of one sequence with split, labels, masks, depth and both grasp sources.

    result_a has per-class grasp files, result_b only Annotations/. Each grasp file holds
    one grasp per ball, one for the mug, a NaN rectangle and one on the background.
    """
    seq = root / OCID_SEQ
    for sub in ("rgb", "depth", "seg_mask_instances_combi", "seg_mask_labeled_combi", "Annotations"):
        (seq / sub).mkdir(parents=True, exist_ok=True)
    inst = ocid_instances()
    sem = np.array([0, 2, 8, 2], np.uint8)[inst]
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 2] = 255                                   # blue in RGB
    for name in names:
        cv2.imwrite(str(seq / "rgb" / name), rgb[..., ::-1])
        cv2.imwrite(str(seq / "depth" / name), np.full((H, W), 1234, np.uint16))
        cv2.imwrite(str(seq / "seg_mask_instances_combi" / name), inst)
        cv2.imwrite(str(seq / "seg_mask_labeled_combi" / name), sem)
    (seq / "labels.txt").write_text("2,8,2\n")
    in1 = rect(10, 12, 20, 12, 20, 16, 10, 16)             # centre (15, 14): ball 1, theta 0
    in3 = rect(50, 6, 50, 14, 46, 14, 46, 6)               # centre (48, 10): ball 3, opening down
    in2 = rect(40, 30, 50, 40, 46, 44, 36, 34)             # centre (43, 37): the mug
    nan = "nan nan\nnan nan\nnan nan\nnan nan\n"
    outside = rect(1, 1, 3, 1, 3, 2, 1, 2)                  # background
    pc = seq / "Annotations_per_class" / "result_a"
    (pc / "2").mkdir(parents=True)
    (pc / "8").mkdir()
    (pc / "2" / "result_a.txt").write_text(in1 + nan + in3 + outside + in2)   # in2 is not a ball
    (pc / "8" / "result_a.txt").write_text(in2)
    for name in names:
        (seq / "Annotations" / f"{Path(name).stem}.txt").write_text(in1 + nan + in3 + outside + in2)
    (seq / "notes.txt").write_text("extra files are ignored\n")
    (root / "data_split").mkdir(exist_ok=True)
    (root / "data_split" / "training_0.txt").write_text("".join(f"{OCID_SEQ},{n}\n" for n in names) + "\n")
    return seq


# ---------------------------------------------------------------------- Cornell
CORNELL_FIRST = "253 319.7\n309 324\n307 350\n251 345.7\n"
CORNELL_SECOND = "100.5 200\n100.5 240\n90 240\n90 200\n"        # opening straight down


def write_cornell(root: Path, num=100, pos=CORNELL_FIRST + CORNELL_SECOND, neg="1 1\n5 1\n5 3\n1 3\n",
                  image=True, pcd=None) -> Path:
    """One Cornell image (640x480) with its rectangle files under ``root/01``."""
    d = root / "01"
    d.mkdir(parents=True, exist_ok=True)
    if image:
        cv2.imwrite(str(d / f"pcd{num:04d}r.png"), np.full((480, 640, 3), 90, np.uint8))
    (d / f"pcd{num:04d}cpos.txt").write_text(pos)
    if neg is not None:
        (d / f"pcd{num:04d}cneg.txt").write_text(neg)
    if pcd is not None:
        (d / f"pcd{num:04d}.txt").write_text(pcd)
    return d


CORNELL_PCD = "# .PCD v.7\nFIELDS x y z rgb index\nDATA ascii\n1 2 750.5 0 0\n1 2 800 0 641\n"


# ---------------------------------------------------------------------- Jacquard
def write_jacquard(root: Path, grasps="30;20;30;16;6\n10.5;12;-90;8;4\n", mask_size=(H, W), depth=True,
                   name="0_abc") -> Path:
    """One Jacquard image with mask, perfect depth and two grasps."""
    d = root / "Jacquard_Dataset_0" / "abc"
    d.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(d / f"{name}_RGB.png"), np.full((H, W, 3), 30, np.uint8))
    mask = np.zeros(mask_size, np.uint8)
    mask[10:30, 15:45] = 255
    cv2.imwrite(str(d / f"{name}_mask.png"), mask)
    if depth:
        cv2.imwrite(str(d / f"{name}_perfect_depth.tiff"), np.full((H, W), 1.25, np.float32))
    (d / f"{name}_grasps.txt").write_text(grasps)
    return d


# ---------------------------------------------------------------------- UMD
def umd_label() -> np.ndarray:
    lab = np.zeros((H, W), np.uint8)
    lab[10:20, 10:30] = 1         # grasp (handle)
    lab[20:30, 10:30] = 2         # cut (blade)
    return lab


def write_umd_frame(root: Path, obj="knife_01", frame="00000001", label=True, lab=None,
                    depth_size=(H, W)) -> Path:
    """One UMD frame (rgb, depth, label.mat) under ``root/tools/<obj>``."""
    d = root / "tools" / obj
    d.mkdir(parents=True, exist_ok=True)
    stem = d / f"{obj}_{frame}"
    cv2.imwrite(f"{stem}_rgb.jpg", np.full((H, W, 3), 128, np.uint8))
    cv2.imwrite(f"{stem}_depth.png", np.full(depth_size, 700, np.uint16))
    if label:
        scipy.io.savemat(f"{stem}_label.mat", {"gt_label": umd_label() if lab is None else lab})
    return d


# ---------------------------------------------------------------------- UMD_i
def write_umd_i_object(folder: Path, h=H, w=W, mask_size=None, rank_shape=None, skip=()) -> Path:
    """One UMD_i object folder: rgb, jpeg mask, depth and a label_rank with grasp and cut."""
    folder.mkdir(parents=True)
    stem = folder / f"{folder.name}_00000001"
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = 200                                       # red in RGB
    mask = np.zeros(mask_size or (h, w), np.uint8)
    mask[10:30, 20:40] = 255
    rank = np.full(rank_shape or (h, w, 7), 9, np.uint8)
    rank[10:20, 20:40, 0] = 1                                # grasp
    rank[20:30, 20:40, 1] = 1                                # cut
    rank[20:30, 20:40, 2] = 2                                # rank 2 is not "has"
    files = {"rgb.jpg": lambda p: cv2.imwrite(str(p), rgb[..., ::-1]),
             "mask.jpg": lambda p: cv2.imwrite(str(p), mask),
             "depth.png": lambda p: cv2.imwrite(str(p), np.full((h, w), 750, np.uint16)),
             "label_rank.npy": lambda p: np.save(p, rank)}
    for suffix, write in files.items():
        if suffix not in skip:
            write(Path(f"{stem}_{suffix}"))
    return folder


# ---------------------------------------------------------------------- ARC
def arc_image(path: Path, h: int, w: int, value: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((h, w, 3), value, np.uint8))


def write_arc_tree(tmp_path: Path) -> Path:
    """data/ with 2 known objects (Bottle, cup) and 1 novel (Duck) at test time."""
    root = tmp_path / "data"
    lines = {k: [] for k in ("train-imgs", "train-labels", "train-product-imgs", "train-product-labels",
                             "test-imgs", "test-labels", "test-product-imgs", "test-product-labels")}
    for label, name in ((1, "Bottle"), (2, "cup")):
        (root / "train-item-data" / name).mkdir(parents=True)
        for i in range(2):
            arc_image(root / "train-imgs" / name / f"{i}.png", 480, 640, 10 * label + i)
            lines["train-imgs"].append(f"data/train-imgs/{name}/{i}.png")       # authors' form
            lines["train-labels"].append(str(label))
        arc_image(root / "train-product-imgs" / name / "p.png", 60, 40, 100 + label)
        lines["train-product-imgs"].append(f"train-product-imgs/{name}/p.png")  # relative to root
        lines["train-product-labels"].append(str(label))
    test_names = ["Bottle", "Duck", "cup"]      # sorted: label 1 Bottle, 2 Duck, 3 cup
    for label, name in enumerate(test_names, start=1):
        (root / "test-item-data" / name).mkdir(parents=True)
        arc_image(root / "test-imgs" / f"{name}.png", 480, 640, 50 + label)
        lines["test-imgs"].append(f"data/test-imgs/{name}.png")
        lines["test-labels"].append(str(label))
        for j in range(2):
            arc_image(root / "test-product-imgs" / name / f"{j}.png", 30, 50, 150 + label)
            lines["test-product-imgs"].append(str(root / "test-product-imgs" / name / f"{j}.png"))  # absolute
            lines["test-product-labels"].append(str(label))
    for key, vals in lines.items():
        (root / f"{key}.txt").write_text("\n".join(vals) + "\n")
    (root / "test-other-objects-list.txt").write_text("1,2,0\n2 3 1\n3,1,0\n")
    return root


# ---------------------------------------------------------------------- database
def database_masks():
    obj = np.zeros((DB_H, DB_W), bool)
    obj[4:20, 4:28] = True
    handle = np.zeros((DB_H, DB_W), bool)
    handle[4:20, 4:12] = True          # grasp part: left third
    head = np.zeros((DB_H, DB_W), bool)
    head[4:20, 20:28] = True           # pound part: right end
    return obj, handle, head


def write_png(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    assert cv2.imwrite(str(path), arr)


def write_database(tmp_path: Path, mutate=None) -> Path:
    """A valid two-object database under tmp_path/db; ``mutate(data, root)`` breaks it."""
    root = tmp_path / "db"
    obj, handle, head = database_masks()
    img = np.random.default_rng(0).integers(0, 255, (DB_H, DB_W, 3), dtype=np.uint8)
    write_png(root / "hammer.png", img)
    write_png(root / "masks" / "hammer_mask.png", obj)
    write_png(root / "masks" / "hammer_grasp.png", handle)
    write_png(root / "masks" / "hammer_pound.png", head)
    write_png(root / "box.png", img)
    write_png(root / "masks" / "box_mask.png", obj)
    data = {
        "objects": [
            {"name": "hammer", "img_path": "hammer.png", "mask_path": "masks/hammer_mask.png",
             "affordances": [{"name": "grasp", "mask_path": "masks/hammer_grasp.png"},
                             {"name": "pound", "mask_path": "masks/hammer_pound.png"}]},
            {"name": "box", "img_path": "box.png", "mask_path": "masks/box_mask.png", "affordances": []},
        ],
        "tasks": [
            {"name": "transport", "constraints": ""},
            {"name": "hammering", "constraints": "grasp"},
            {"name": "handover", "constraints": "NOT grasp"},
        ],
    }
    if mutate is not None:
        mutate(data, root)
    path = root / "database.json"
    path.write_text(json.dumps(data, indent=1))
    return path
