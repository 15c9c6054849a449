import json, glob, sys
import numpy as np
from PIL import Image
s = json.load(open('scene.json')); P = s['parameters']
lo = np.array([p['min'] for p in P]); hi = np.array([p['max'] for p in P])
def par(name):
    d = json.load(open(f'p/{name}.json')); return (np.array([d[p['name']] for p in P]) - lo) / (hi - lo)
def load(f): return np.asarray(Image.open(f)).astype(np.float64)
def to_lin(v):
    v = v / 255.0; return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
def to_srgb(l):
    l = np.clip(l, 0, None); v = np.where(l <= 0.0031308, 12.92 * l, 1.055 * l ** (1 / 2.4) - 0.055); return v * 255.0
def blur(img, sig):
    if sig <= 0: return img
    r = int(np.ceil(3 * sig)); x = np.arange(-r, r + 1); k = np.exp(-x**2 / (2 * sig**2)); k /= k.sum()
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode='reflect')
    a = sum(k[i] * p[:, i:i + img.shape[1], :] for i in range(len(k)))
    return sum(k[i] * a[i:i + img.shape[0], :, :] for i in range(len(k)))
M = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], float)
def noise(img):
    h, w, _ = img.shape
    r = sum(M[dy, dx] * img[dy:h - 2 + dy, dx:w - 2 + dx, :] for dy in range(3) for dx in range(3))
    return np.median(np.abs(r)) / (6 * 0.67448975)
def hist(img):
    q = np.clip(np.round(img), 0, 255).astype(int)
    h = np.concatenate([np.bincount(q[..., c].ravel(), minlength=256) for c in range(3)]).astype(float)
    return h / h.sum()
def kl(q, p):
    m = q > 0; return float(np.sum(q[m] * np.log(q[m] / (p[m] + 1e-8))))
rng = np.random.default_rng(0)
NOISE = rng.standard_normal((96, 128, 3))
def matched(img, sig, sig_t):
    b = to_srgb(blur(to_lin(img), sig))
    sb = noise(b)
    add = np.sqrt(max(sig_t**2 - sb**2, 0.0))
    return b + add * NOISE
xs = sorted(glob.glob('r/x*.png'), key=lambda f: int(f[3:-4]))
names = [f[2:-4] for f in xs]
X = [load(f) for f in xs]; XP = np.array([par(n) for n in names])
variants = [('plain', None)] + [(f'matched s{sg}', sg) for sg in (0.7, 1.0, 1.5, 2.0)]
for vname, sg in variants:
    ranks, errs, truthkl, bestkl, corr = [], [], [], [], []
    for k in range(6):
        T = load(f'r/t{k}_32.png'); tp = par(f't{k}'); st = noise(T); hT = hist(T)
        f = (lambda im: hist(im)) if sg is None else (lambda im: hist(matched(im, sg, st)))
        d = np.array([kl(hT, f(im)) for im in X])
        dt = np.mean([kl(hT, f(load(f'r/t{k}_s{sd}.png'))) for sd in (1, 2)])
        e = np.abs(XP - tp).mean(axis=1)
        ranks.append(int((d < dt).sum())); errs.append(e[np.argmin(d)]); truthkl.append(dt); bestkl.append(d.min())
        # rank correlation of distance with parameter error
        rd = np.argsort(np.argsort(d)); re = np.argsort(np.argsort(e)); corr.append(np.corrcoef(rd, re)[0, 1])
    print(f'{vname:14s} truth rank {ranks} | truth/best {[round(a/b,2) for a,b in zip(truthkl,bestkl)]} | argmin err {np.mean(errs):.3f} {[round(x,2) for x in errs]} | spearman {np.mean(corr):.2f}')
print('noise: targets', [round(noise(load(f"r/t{k}_32.png")),1) for k in range(6)], 'truth4', [round(noise(load(f"r/t{k}_s1.png")),1) for k in range(6)])
