"""Checks a tgv-twin dataset's COCO labels with pycocotools, as a detector's
data loader would read them: every annotation's mask (COCO.annToMask) must
equal its instance's region in the ID pass (red + 256 × green = the
instance id, the annotation id's low 16 bits), its bbox and area must be the
mask's, and every instance the ID pass shows must have an annotation.

Usage: .venv-coco/bin/python scripts/check_coco.py DATASET [ANNOTATIONS]
ANNOTATIONS is the COCO file in DATASET (default annotations.json; a split's
is annotations_train.json or annotations_val.json).
Prints one JSON object: images, annotations, mismatches (a list of what
disagrees, empty when all is right) and the annotations per category.
Exit code 1 when anything disagrees."""

import json
import os
import sys

import numpy as np
from PIL import Image
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO


def id_map(path):
    rgb = np.asarray(Image.open(path).convert("RGB")).astype(np.int64)
    return rgb[..., 0] + 256 * rgb[..., 1]


def check(root, annotations="annotations.json"):
    coco = COCO(os.path.join(root, annotations))
    names = {c["id"]: c["name"] for c in coco.loadCats(coco.getCatIds())}
    counts = {name: 0 for name in names.values()}
    mismatches = []
    for image in coco.loadImgs(coco.getImgIds()):
        ids = id_map(os.path.join(root, image["ids_file"]))
        if ids.shape != (image["height"], image["width"]):
            mismatches.append("%s: ID pass is %s, the image entry says %dx%d" % (image["file_name"], ids.shape, image["width"], image["height"]))
            continue
        annotated = set()
        for ann in coco.loadAnns(coco.getAnnIds(imgIds=image["id"])):
            instance = ann["id"] & 0xFFFF
            annotated.add(instance)
            mask = coco.annToMask(ann).astype(bool)
            where = "%s, annotation %d (%s)" % (image["file_name"], ann["id"], names[ann["category_id"]])
            if not np.array_equal(mask, ids == instance):
                mismatches.append("%s: mask differs from the ID pass in %d pixels" % (where, int((mask != (ids == instance)).sum())))
            if int(mask.sum()) != ann["area"]:
                mismatches.append("%s: area %d, mask %d" % (where, ann["area"], int(mask.sum())))
            if [int(v) for v in mask_utils.toBbox(coco.annToRLE(ann))] != ann["bbox"]:
                mismatches.append("%s: bbox %s, mask's %s" % (where, ann["bbox"], mask_utils.toBbox(coco.annToRLE(ann))))
            counts[names[ann["category_id"]]] += 1
        shown = set(int(v) for v in np.unique(ids)) - {0}
        for instance in sorted(shown - annotated):
            mismatches.append("%s: instance %d is in the ID pass but has no annotation" % (image["file_name"], instance))
    licenses = [l["id"] for l in coco.dataset.get("licenses", [])]
    for image in coco.loadImgs(coco.getImgIds()):
        if image.get("license") not in licenses:
            mismatches.append("%s: license %s is not in the file's licenses %s" % (image["file_name"], image.get("license"), licenses))
    return {"images": len(coco.getImgIds()), "annotations": len(coco.getAnnIds()), "mismatches": mismatches, "categories": counts}


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    result = check(*sys.argv[1:])
    print(json.dumps(result))
    sys.exit(1 if result["mismatches"] else 0)
