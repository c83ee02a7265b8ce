#!/usr/bin/env python3
"""Reference fit of the homogeneous BRDF with scipy, on the sample sets that
`paintdome bench fit --export DIR` writes: the same model (eq. 1, AxF Beckmann,
Cook-Torrance G, Schlick F, flash as L weighted point lights), the same smoothed eq. 7
objective and reparametrisation, the same three steps (diffuse+glitter on set 1, gloss on
set 2, alternated), scipy.optimize.minimize(method="trust-constr", hess=SR1()).
Prints the time and the final mean |log| error per set.

Usage: python3 benches/fit_scipy.py DIR [--starts N] [--rounds N]
(`paintdome bench fit --scipy` runs it on the same sets, after its own fit.)
"""
import argparse
import json
import time

import numpy as np
from scipy.optimize import SR1, minimize


def load(d, name, hdr):
    l = hdr["sets"][name]["flash_points"]
    raw = np.fromfile(f"{d}/{name}.f32", dtype="<f4").astype(np.float64)
    rec = raw.reshape(-1, 4 + 4 * l)
    psi = rec[:, 0]
    wo = rec[:, 1:4]
    probes = rec[:, 4:].reshape(-1, l, 4)
    return psi, wo, probes[:, :, :3], probes[:, :, 3]


def lobe(wi, wo, ks, m, f0):
    """(k_s/pi) F D G / (cos_i cos_o) on arrays wi (N, L, 3), wo (N, 1, 3)."""
    nl, nv = wi[..., 2], wo[..., 2]
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    nh = h[..., 2]
    vh = np.sum(wo * h, axis=-1)
    c2 = nh * nh
    tan2 = (1 - c2) / c2
    d = np.exp(-tan2 / (m * m)) / (m * m * c2 * c2)
    g = np.minimum(1.0, 2 * nh * np.minimum(nv, nl) / vh)
    f = f0 + (1 - f0) * (1 - np.clip(vh, 0, 1)) ** 5
    out = ks / np.pi * f * d * g / (nl * nv)
    return np.where((nl > 0) & (nv > 0) & (nh > 0) & (vh > 0), out, 0.0)


def flash_mean(s, kd, lobes):
    psi, wo, wi, w = s
    wo3 = wo[:, None, :]
    v = np.full(wi.shape[:2], kd / np.pi)
    for ks, m, f0 in lobes:
        v = v + lobe(wi, wo3, ks, m, f0)
    return np.mean(w * v, axis=1)


def unpack(x):
    return [(np.exp(x[i]), np.exp(x[i + 1]), 1 / (1 + np.exp(-x[i + 2]))) for i in range(0, len(x), 3)]


def cost(s, fixed, kd_fn, lobes_fn, eps, delta):
    def f(x):
        kd, lobes = kd_fn(x), lobes_fn(x)
        if any(not (2e-4 <= m <= 3.0) or ks > 10 for ks, m, _ in lobes) or kd > 10:
            return 1e3
        mm = fixed + flash_mean(s, kd, lobes)
        r = np.log((s[0] + eps) / (mm + eps))
        return float(np.mean(np.sqrt(r * r + delta * delta) - delta))

    return f


def mean_abs_log(s, kd, lobes, eps):
    return float(np.mean(np.abs(np.log((s[0] + eps) / (flash_mean(s, kd, lobes) + eps)))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    hdr = json.load(open(f"{a.dir}/samples.json"))
    k, eps, delta = hdr["lobes"], hdr["epsilon"], hdr["delta"]
    s1, s2 = load(a.dir, "diffuse", hdr), load(a.dir, "gloss", hdr)
    rng = np.random.default_rng(1)
    level = np.quantile(s1[0], 0.1) * np.pi
    g = k - 1
    kd = level
    glitter = [(0.1, np.exp(np.log(1.0) + (j / max(g - 1, 1)) * (np.log(0.1) - np.log(1.0))), 0.2) for j in range(g)]
    gloss = (0.0, 0.1, 0.1)
    logit = lambda p: np.log(p / (1 - p))
    secs = [0.0, 0.0]
    iters = 0
    for rnd in range(a.rounds):
        # Step 1: k_d and glitter lobes on set 1, gloss fixed.
        t = time.time()
        fixed = flash_mean(s1, 0.0, [gloss]) if gloss[0] > 0 else np.zeros(len(s1[0]))
        best = None
        starts = [(kd, glitter)]
        if rnd == 0:
            for _ in range(a.starts - 1):
                ms = sorted(np.exp(rng.uniform(np.log(0.05), np.log(1.5), g)), reverse=True)
                starts.append((level * rng.uniform(0.2, 1.0),
                               [(np.exp(rng.uniform(np.log(0.02), np.log(0.4))), m, rng.uniform(0.05, 0.75)) for m in ms]))
        for kd0, gl0 in starts:
            x0 = [np.log(kd0)] + [v for ks, m, f0 in gl0 for v in (np.log(ks), np.log(m), logit(f0))]
            f = cost(s1, fixed, lambda x: np.exp(x[0]), lambda x: unpack(x[1:]), eps, delta)
            r = minimize(f, x0, method="trust-constr", jac="2-point", hess=SR1(), options={"maxiter": 300})
            iters += r.nit
            if best is None or r.fun < best.fun:
                best = r
        kd, glitter = np.exp(best.x[0]), unpack(best.x[1:])
        secs[0] += time.time() - t
        # Step 2: the gloss lobe on set 2, the rest fixed.
        t = time.time()
        fixed = flash_mean(s2, kd, glitter)
        if rnd == 0:
            starts = [(0.1, 0.005, 0.1)] + [
                (np.exp(rng.uniform(np.log(0.01), 0.0)), np.exp(rng.uniform(np.log(5e-4), np.log(0.05))),
                 0.02 + 0.3 * rng.uniform()) for _ in range(a.starts - 1)]
        else:
            starts = [gloss]
        best = None
        for ks, m, f0 in starts:
            f = cost(s2, fixed, lambda x: 0.0, lambda x: unpack(x), eps, delta)
            r = minimize(f, [np.log(ks), np.log(m), logit(f0)], method="trust-constr", jac="2-point", hess=SR1(),
                         options={"maxiter": 300})
            iters += r.nit
            if best is None or r.fun < best.fun:
                best = r
        gloss = unpack(best.x)[0]
        secs[1] += time.time() - t
    lobes = glitter + [gloss]
    print(f"scipy trust-constr + SR1 (2-point gradients): {sum(secs):.2f} s (diffuse+glitter steps {secs[0]:.2f} s, "
          f"gloss steps {secs[1]:.2f} s), {iters} iterations, {a.rounds} rounds, {a.starts} start(s)")
    print(f"  diffuse/glitter set: {len(s1[0])} samples (L = {hdr['sets']['diffuse']['flash_points']}), "
          f"mean |log| {mean_abs_log(s1, kd, lobes, eps):.5f}")
    print(f"  gloss set: {len(s2[0])} samples (L = {hdr['sets']['gloss']['flash_points']}), "
          f"mean |log| {mean_abs_log(s2, kd, lobes, eps):.5f}")
    print(f"  k_d = {kd:.6f}")
    for i, (ks, m, f0) in enumerate(lobes):
        print(f"  lobe {i}: k_s = {ks:.6f}, m = {m:.6f}, F0 = {f0:.6f}")


if __name__ == "__main__":
    main()
