"""Reads a tgv-twin dataset with Hugging Face `datasets`, as a detector
trainer would: `datasets.load_dataset(DATASET)` (the folder's dataset card
names each split's metadata file), every image decoded, every row's objects
compared with the folder's COCO file.

Usage: .venv-coco/bin/python scripts/check_hf.py DATASET
Prints one JSON object: rows per split, objects, and mismatches (a list of
what disagrees, empty when all is right). Exit code 1 when anything disagrees."""

import json
import os
import sys
import tempfile

from datasets import load_dataset


def check(root):
    coco = json.load(open(os.path.join(root, "annotations.json")))
    by_name = {image["file_name"]: image for image in coco["images"]}
    boxes = {}
    for a in coco["annotations"]:
        boxes.setdefault(a["image_id"], []).append(a["bbox"])
    hub = {"train": "train", "val": "validation"}
    mismatches, rows, objects = [], {}, 0
    with tempfile.TemporaryDirectory() as cache:
        loaded = load_dataset(root, cache_dir=cache)
        for split, part in loaded.items():
            rows[split] = len(part)
            for row in part:
                image = row["image"]
                name = os.path.relpath(image.filename, root) if image.filename else None
                want = by_name.get(name)
                if want is None:
                    mismatches.append(f"{split}: {name} is not in annotations.json")
                    continue
                if hub[want["split"]] != split:
                    mismatches.append(f"{name}: in {split}, COCO says {want['split']}")
                if image.size != (want["width"], want["height"]):
                    mismatches.append(f"{name}: {image.size} pixels, COCO says {want['width']} x {want['height']}")
                got, expected = sorted(row["objects"]["bbox"]), sorted(boxes.get(want["id"], []))
                if got != expected:
                    mismatches.append(f"{name}: {len(got)} boxes, COCO has {len(expected)} (or they differ)")
                objects += len(got)
    missing = len(coco["images"]) - sum(rows.values())
    if missing:
        mismatches.append(f"{missing} of the COCO file's images are in no split")
    return {"rows": rows, "objects": objects, "mismatches": mismatches}


if __name__ == "__main__":
    verdict = check(sys.argv[1])
    print(json.dumps(verdict))
    sys.exit(1 if verdict["mismatches"] else 0)
