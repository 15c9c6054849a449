# Reads render.py's EXRs (linear light) and compares a*W + b*S of one render's light-group
# passes with renders made at those strengths. Needs numpy and a bpy that reads EXR:
#   .venv-bpy/bin/python docs/notebook/2026-12-24-light-groups/analyse.py OUT
import os, sys, glob
import bpy
import numpy as np
out = sys.argv[-1]

def load(tag, name):
    path = glob.glob(os.path.join(out, tag, name + "*.exr"))[0]
    img = bpy.data.images.load(path)
    a = np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], 4)[..., :3]
    return a

def srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055) * 255.0

def rms(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))

W, S, C = load("base_s1", "Combined_world"), load("base_s1", "Combined_sun"), load("base_s1", "Image")
print("linear: Combined vs W+S rms %.3g (mean level %.3g)" % (rms(C, W + S), C.mean()))
print("world share of the light: %.3f" % (W.mean() / C.mean()))
for tag, (a, b) in {"mixed_s1": (0.35 / 0.5, 5.5 / 3.0), "other_s1": (2.0, 2.0)}.items():
    M = load(tag, "Image")
    P = a * W + b * S
    print("%s: linear rms %.4g (target mean %.3g); display rms %.3f levels, p99 %.3f; saturated %.2f %%" % (
        tag, rms(P, M), M.mean(), rms(srgb(P), srgb(M)), np.percentile(np.abs(srgb(P) - srgb(M)), 99),
        100 * np.mean(M >= 1.0)))
B2, O3 = load("base_s2", "Image"), load("other_s3", "Image")
print("floor (seed 1 vs 2 at the base): display rms %.3f levels" % rms(srgb(C), srgb(B2)))
print("floor (seed 1 vs 3 at (1, 6)):  display rms %.3f levels" % rms(srgb(load("other_s1", "Image")), srgb(O3)))
print("the change itself (base to mixed): display rms %.3f levels" % rms(srgb(C), srgb(load("mixed_s1", "Image"))))
