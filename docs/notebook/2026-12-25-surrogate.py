"""Offline: from an align journal, estimators of the truth other than the best render.

usage: surrogate.py JOURNAL SCENE TRUTH
Prints each estimator's mean / worst parameter error in % of the ranges.
"""
import json
import sys

import numpy as np

journal, scene, truth = sys.argv[1:4]
spec = json.load(open(scene))["parameters"]
names = [p["name"] for p in spec]
lo = np.array([p["min"] for p in spec])
hi = np.array([p["max"] for p in spec])
t = json.load(open(truth))
t_phys = np.array([t.get(n, p["default"]) for n, p in zip(names, spec)])
t_act = 2 * (t_phys - lo) / (hi - lo) - 1

lines = open(journal).read().splitlines()
X, y = [], []
for line in lines[1:]:
    b = json.loads(line)
    for p, d in zip(b["points"], b["per_capture"]):
        X.append(np.clip(p, -1, 1))
        y.append(float(np.sum(d)))
X, y = np.array(X), np.array(y)
n, dim = X.shape
print(f"{n} renders, best distance {y.min():.5f}")


def err(a):
    e = np.abs(np.clip(a, -1, 1) - t_act) / 2
    return 100 * e.mean(), 100 * e.max()


def features(Z):
    cols = [np.ones(len(Z))] + [Z[:, i] for i in range(dim)]
    for i in range(dim):
        for j in range(i, dim):
            cols.append(Z[:, i] * Z[:, j])
    return np.stack(cols, 1)


def quad_min(Xs, ys, start):
    F = features(Xs)
    coef, *_ = np.linalg.lstsq(F, ys, rcond=None)
    b = coef[1 : 1 + dim]
    H = np.zeros((dim, dim))
    k = 1 + dim
    for i in range(dim):
        for j in range(i, dim):
            if i == j:
                H[i, i] = 2 * coef[k]
            else:
                H[i, j] = H[j, i] = coef[k]
            k += 1
    ev = np.linalg.eigvalsh(H)
    # projected gradient descent on the box, from the best sample
    a = start.copy()
    step = 1.0 / max(np.abs(ev).max(), 1e-9)
    for _ in range(5000):
        g = b + H @ a
        a = np.clip(a - step * g, -1, 1)
    return a, ev


print(f"truth's error 0; middle of every range: {err(np.zeros(dim))[0]:.1f} % mean")
order = np.argsort(y)
best = X[order[0]]
print("best render:        mean %.1f %%, worst %.1f %%" % err(best))
for k in (5, 20, 50):
    print(f"mean of the {k:>3} best: mean %.1f %%, worst %.1f %%" % err(X[order[:k]].mean(0)))
last = X[-100:]
print("mean of the last 100 asked (CMA-ES's mean): mean %.1f %%, worst %.1f %%" % err(last.mean(0)))
for m in (150, 300, 500, 1000):
    m = min(m, n)
    sel = order[:m]
    a, ev = quad_min(X[sel], y[sel], best)
    print(f"quadratic on the {m:>4} best: mean %.1f %%, worst %.1f %%" % err(a), f"(H eig {ev.min():+.3g}..{ev.max():+.3g})")
for m in (300, 500):
    sel = np.arange(n - m, n)
    a, ev = quad_min(X[sel], y[sel], best)
    print(f"quadratic on the last {m:>4}: mean %.1f %%, worst %.1f %%" % err(a), f"(H eig {ev.min():+.3g}..{ev.max():+.3g})")
# per-parameter errors of the best and the 300-best quadratic
a, _ = quad_min(X[order[:300]], y[order[:300]], best)
for i, nm in enumerate(names):
    print(f"  {nm:<20} best {50*abs(best[i]-t_act[i]):5.1f} %  quad {50*abs(a[i]-t_act[i]):5.1f} %")

# A local model: the points within radius r of the best, a ridge-regularised quadratic,
# minimised inside that ball (a trust region).
print("local, ridge-regularised quadratic inside a trust region around the best render:")
for r in (0.2, 0.35, 0.5, 0.8):
    near = np.linalg.norm(X - best, axis=1) <= r
    Xs, ys = X[near], y[near]
    if len(Xs) < 30:
        print(f"  r {r}: {len(Xs)} points, too few")
        continue
    F = features(Xs - best)
    lam = 1e-3 * len(Xs)
    A = F.T @ F + lam * np.eye(F.shape[1])
    A[0, 0] -= lam
    coef = np.linalg.solve(A, F.T @ ys)
    b = coef[1 : 1 + dim]
    H = np.zeros((dim, dim)); k = 1 + dim
    for i in range(dim):
        for j in range(i, dim):
            H[i, j] = H[j, i] = 2 * coef[k] if i == j else coef[k]
            k += 1
    d = np.zeros(dim)
    step = 1.0 / max(np.abs(np.linalg.eigvalsh(H)).max(), 1e-9)
    for _ in range(5000):
        d = d - step * (b + H @ d)
        nd = np.linalg.norm(d)
        if nd > r:
            d *= r / nd
        d = np.clip(best + d, -1, 1) - best
    print(f"  r {r}: {len(Xs):4d} points: mean %.1f %%, worst %.1f %%" % err(best + d))
