#!/usr/bin/env python3
"""Per-view PCA with numpy (LAPACK) on the matrices `paintdome bench btf` wrote.

Usage: btf_numpy.py FILE VIEWS ROWS COLS K

FILE holds VIEWS row-major ROWS x COLS little-endian float32 matrices. Per view, the
same work as paintdome's gram-eigen method: column mean, centring in float64, the Gram
matrix A^T A, `numpy.linalg.eigh` (ascending), the top K eigenvectors and the weights
A C. A thin SVD (`numpy.linalg.svd(A, full_matrices=False)`) is timed on a few views.
Prints "numpy eigh: T s ..." and "numpy svd: ..." lines.
"""
import sys
import time

import numpy as np


def main() -> None:
    path, views, rows, cols, k = sys.argv[1], *map(int, sys.argv[2:6])
    data = np.memmap(path, dtype="<f4", mode="r", shape=(views, rows, cols))
    total = 0.0
    energy = 0.0
    for v in range(views):
        x = np.asarray(data[v])
        t = time.perf_counter()
        a = x.astype(np.float64)
        a -= a.mean(axis=0)
        g = a.T @ a
        lam, u = np.linalg.eigh(g)
        c = u[:, ::-1][:, :k]
        w = a @ c
        total += time.perf_counter() - t
        energy += lam[::-1][:k].sum() / lam.sum()
        del w
    print(
        f"numpy eigh: {total:.2f} s for {views} views ({total / views:.3f} s/view), "
        f"captured energy {energy / views:.4f}, numpy {np.__version__}"
    )
    n_svd = min(views, 2)
    t = time.perf_counter()
    for v in range(n_svd):
        a = np.asarray(data[v]).astype(np.float64)
        a -= a.mean(axis=0)
        np.linalg.svd(a, full_matrices=False)
    s = time.perf_counter() - t
    print(f"numpy svd: {s / n_svd:.3f} s/view over {n_svd} views")


if __name__ == "__main__":
    main()
