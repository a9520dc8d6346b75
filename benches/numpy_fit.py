"""The NumPy side of compare-numpy-fit.sh: the per-recording Fourier fits
of `cargo bench --bench fit` (h = 10 and h = 8 for X, Z and M) done with
numpy.linalg.lstsq on the same design matrices, built from the phase
vectors the Rust side dumped.

usage: numpy_fit.py DUMP REPEATS  -> one JSON line
"""

import json
import sys
import time

import numpy as np


def read(path):
    raw = np.fromfile(path, dtype="<u8", count=1)
    count = int(raw[0])
    offset = 8
    recordings = []
    with open(path, "rb") as f:
        f.seek(offset)
        for _ in range(count):
            n = int(np.frombuffer(f.read(8), dtype="<u8")[0])
            block = np.frombuffer(f.read(8 * 4 * n), dtype="<f8").reshape(4, n)
            recordings.append((block[0], block[1:].T.copy()))
    return recordings


def design(phase, h):
    x = np.empty((len(phase), 1 + 2 * h))
    x[:, 0] = 1.0
    for n in range(1, h + 1):
        x[:, 2 * n - 1] = np.cos(n * phase)
        x[:, 2 * n] = np.sin(n * phase)
    return x


def main():
    recordings = read(sys.argv[1])
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    start = time.perf_counter()
    matrices = [(design(p, 10), design(p, 8), y) for p, y in recordings]
    build_s = time.perf_counter() - start
    times = []
    first = None
    for _ in range(repeats):
        start = time.perf_counter()
        for x10, x8, y in matrices:
            np.linalg.lstsq(x10, y, rcond=None)
            beta8 = np.linalg.lstsq(x8, y, rcond=None)[0]
            if first is None:
                first = beta8[:, 1].tolist()
        times.append(time.perf_counter() - start)
    times.sort()
    print(json.dumps({
        "lstsq_median_s": times[len(times) // 2],
        "design_build_s": build_s,
        "samples": int(sum(len(p) for p, _ in recordings)),
        "first_z_coefficients": first,
    }))


if __name__ == "__main__":
    main()
