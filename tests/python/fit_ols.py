"""tether fit's per-recording statistics against an independent OLS.

Reads one recording exported by `tether fit --export-recording K` (its
phase vector and forces) and the coefficient table tether computed, fits
eq (4.2) again with NumPy (lstsq for the coefficients, QR for their
covariance) and checks coefficients, standard errors, p-values and 95%
confidence intervals to 1e-6. Student's t tail areas come from the
regularised incomplete beta function written out here, so nothing is
shared with the Rust side (statrs) but the data.

usage: fit_ols.py RECORDING.csv RECORDING-fit.csv
"""

import math
import sys

import numpy as np


def betacf(a, b, x):
    """Continued fraction of the incomplete beta (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10000):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return h


def betainc(a, b, x):
    """Regularised incomplete beta I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(ln_front) * betacf(a, b, x) / a
    return 1.0 - math.exp(ln_front) * betacf(b, a, 1.0 - x) / b


def t_two_sided_p(t, dof):
    return betainc(dof / 2.0, 0.5, dof / (dof + t * t))


def t_quantile_975(dof):
    lo, hi = 0.0, 20.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_two_sided_p(mid, dof) > 0.05:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def main():
    data = np.loadtxt(sys.argv[1], delimiter=",", skiprows=1)
    rows = [line.strip().split(",") for line in open(sys.argv[2]).readlines()[1:]]
    phase = data[:, 0]
    columns = {"X": data[:, 1], "Z": data[:, 2], "M": data[:, 3]}
    p = 1 + max(int(r[1]) for r in rows)
    h = (p - 1) // 2
    design = np.empty((len(phase), p))
    design[:, 0] = 1.0
    for n in range(1, h + 1):
        design[:, 2 * n - 1] = np.cos(n * phase)
        design[:, 2 * n] = np.sin(n * phase)
    _, r_factor = np.linalg.qr(design)
    r_inverse = np.linalg.inv(r_factor)
    unscaled = r_inverse @ r_inverse.T
    dof = len(phase) - p
    t975 = t_quantile_975(dof)
    worst = {"coefficient": 0.0, "se": 0.0, "p": 0.0, "ci": 0.0}
    checked = 0
    failures = []
    for name, y in columns.items():
        beta, _, _, _ = np.linalg.lstsq(design, y, rcond=None)
        residual = y - design @ beta
        sigma2 = residual @ residual / dof
        se = np.sqrt(sigma2 * np.diag(unscaled))
        for r in (r for r in rows if r[0] == name):
            i = int(r[1])
            coef, rse, rp, lo, hi, rdof = map(float, r[2:])
            assert int(rdof) == dof, f"{name}[{i}] dof {rdof} vs {dof}"
            t = beta[i] / se[i]
            p_value = t_two_sided_p(abs(t), dof)
            scale = max(abs(beta[i]), se[i])
            errors = {
                "coefficient": abs(coef - beta[i]) / scale,
                "se": abs(rse - se[i]) / se[i],
                "p": abs(rp - p_value),
                "ci": max(abs(lo - (beta[i] - t975 * se[i])),
                          abs(hi - (beta[i] + t975 * se[i]))) / scale,
            }
            for key, value in errors.items():
                worst[key] = max(worst[key], value)
                if not value <= 1e-6:
                    failures.append(f"{name}[{i}] {key}: off by {value:.3e}")
            checked += 1
    print(f"{checked} coefficients of {len(phase)} samples (h = {h}, dof {dof}) against NumPy: "
          + ", ".join(f"{k} worst {v:.2e}" for k, v in worst.items()))
    if failures:
        print("\n".join(failures))
        print(f"0 passed, {len(failures)} failed")
        sys.exit(1)
    print(f"{checked} passed, 0 failed")


if __name__ == "__main__":
    main()
