"""Reads a tgv-twin dataset's YOLO labels with Ultralytics, as its trainer
would: check_det_dataset on data.yaml, then a YOLODataset per split (every
image and label file verified), each image's boxes compared with the COCO
file's (to the pixel). Ultralytics' label cache is removed afterwards.

Usage: .venv-sb3/bin/python scripts/check_yolo.py DATASET
Prints one JSON object: images per split, boxes, class names and mismatches
(a list of what disagrees, empty when all is right). Exit code 1 when
anything disagrees."""

import json
import os
import sys
import tempfile


def check(root):
    os.environ.setdefault("YOLO_CONFIG_DIR", tempfile.mkdtemp())
    os.environ.setdefault("YOLO_OFFLINE", "1")
    from ultralytics.data.dataset import YOLODataset
    from ultralytics.data.utils import check_det_dataset
    data = check_det_dataset(os.path.join(root, "data.yaml"), autodownload=False)
    coco = json.load(open(os.path.join(root, "annotations.json")))
    by_name = {os.path.join(root, i["file_name"]): i for i in coco["images"]}
    boxes = {}
    for a in coco["annotations"]:
        boxes.setdefault(a["image_id"], []).append(a["bbox"])
    mismatches, images, total = [], {}, 0
    for split in ("train", "val"):
        ds = YOLODataset(img_path=data[split], data=data, task="detect", augment=False, cache=False)
        labels = ds.get_labels()
        images[split] = len(labels)
        for label in labels:
            image = by_name.get(os.path.abspath(label["im_file"]))
            if image is None:
                mismatches.append(f"{label['im_file']} is not in annotations.json")
                continue
            w, h = image["width"], image["height"]
            got = sorted(
                [round((cx - bw / 2) * w), round((cy - bh / 2) * h), round(bw * w), round(bh * h)]
                for cx, cy, bw, bh in label["bboxes"].tolist())
            want = sorted(boxes.get(image["id"], []))
            if got != want:
                mismatches.append(f"{image['file_name']}: {len(got)} boxes, COCO has {len(want)} (or they differ)")
            total += len(got)
    cache = os.path.join(root, "labels.cache")
    if os.path.exists(cache):
        os.remove(cache)
    return {"images": images, "boxes": total, "names": data["names"], "mismatches": mismatches}



if __name__ == "__main__":
    verdict = check(os.path.abspath(sys.argv[1]))
    print(json.dumps(verdict))
    sys.exit(1 if verdict["mismatches"] else 0)
