# Solves world and sun strengths by least squares from closed.py's light-group passes, per pixel and
# on block means:  .venv-bpy/bin/python docs/notebook/2026-12-24-light-groups/solve.py OUT_CLAMP0 OUT_CLAMP1
import os, sys, glob
import bpy
import numpy as np
def load(out, tag, name):
    path = glob.glob(os.path.join(out, tag, name + "*.exr"))[0]
    img = bpy.data.images.load(path)
    return np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], 4)[..., :3]
def png_linear(out, tag):
    path = glob.glob(os.path.join(out, tag, "png*.png"))[0]
    img = bpy.data.images.load(path); img.colorspace_settings.name = "Non-Color"
    x = np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], 4)[..., :3]
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4), x
def srgb(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055) * 255.0
truth = (0.35, 5.5); base = (0.6, 3.0)
for out in sys.argv[1:]:
    T = load(out, "target", "Image"); T2 = load(out, "target_s2", "Image")
    TL, Tpng = png_linear(out, "target")
    print(out, "floor (target seeds 100 vs 101), display rms %.2f levels" % np.sqrt(np.mean((srgb(T) - srgb(T2)) ** 2)))
    for tag in ["right_s1", "right_s2", "wrong_rough", "wrong_gray", "wrong_angle"]:
        W = load(out, tag, "Combined_world"); S = load(out, tag, "Combined_sun")
        for src, Y, keep in [("exr", T, np.ones(T.shape, bool)), ("png", TL, Tpng < 0.999)]:
            A = np.stack([W[keep], S[keep]], 1); y = Y[keep]
            (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
            P = a * W + b * S
            r = np.sqrt(np.mean((srgb(P) - srgb(T)) ** 2))
            print("  %-12s %s: world %.4f (truth %.2f, %+.1f %%)  sun %.3f (truth %.1f, %+.1f %%)  display rms vs target %.2f" % (
                tag, src, a * base[0], truth[0], 100 * (a * base[0] / truth[0] - 1), b * base[1], truth[1], 100 * (b * base[1] / truth[1] - 1), r))
    C16 = load(out, "truth16_s1", "Image")
    print("  the truth at 16 spp, display rms vs target %.2f" % np.sqrt(np.mean((srgb(C16) - srgb(T)) ** 2)))
print("--- on block means (linear light)")
def blocks(x, k):
    H, W_ = x.shape[0] // k * k, x.shape[1] // k * k
    return x[:H, :W_].reshape(H // k, k, W_ // k, k, 3).mean(axis=(1, 3))
for out in sys.argv[1:]:
    T = load(out, "target", "Image")
    for k in (4, 8, 16, 32):
        row = []
        for tag in ["right_s1", "right_s2", "wrong_rough", "wrong_gray", "wrong_angle"]:
            W = load(out, tag, "Combined_world"); S = load(out, tag, "Combined_sun")
            A = np.stack([blocks(W, k).ravel(), blocks(S, k).ravel()], 1); y = blocks(T, k).ravel()
            (a, b), *_ = np.linalg.lstsq(A, y, rcond=None)
            row.append("%s w%+.0f%% s%+.0f%%" % (tag[:9], 100 * (a * base[0] / truth[0] - 1), 100 * (b * base[1] / truth[1] - 1)))
        print(out, "blocks", k, " | ".join(row))
