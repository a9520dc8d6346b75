"""Locust G's NLTP model (seed eqs 4.10, 5.1-5.4) in SciPy, written
independently of the Rust code from the same model file, integrated with
solve_ivp(method="DOP853") at rtol 1e-10, atol 1e-12 for 1 s.

Usage: scipy_nltp.py MODEL.toml Y0_JSON REPEATS -> prints one JSON object.
"""
import json
import math
import sys
import time
import tomllib

import numpy as np
from scipy.integrate import solve_ivp


def load(path):
    with open(path, "rb") as f:
        m = tomllib.load(f)
    scale = [float(u.split()[0]) for u in m["table2"]["c_units"]]
    rows = m["table2"]["rows"]
    # series[s] = (c0, [(c_n, phi_n)])
    series = []
    for s in range(9):
        c0 = rows[0][1 + 2 * s] * scale[s]
        harmonics = [(r[1 + 2 * s] * scale[s], r[2 + 2 * s]) for r in rows[1:]]
        series.append((c0, harmonics))
    return dict(
        series=series,
        mass=m["body"]["mass_kg"]["value"],
        inertia=m["body"]["pitch_inertia_kg_m2"]["value"],
        omega=2 * math.pi * m["wingbeat"]["frequency_hz"]["value"],
        alpha_ref=math.radians(m["reference"]["alpha_ref_deg"]),
        speed_ref=m["reference"]["U_ref_m_per_s"],
        g=m["reference"]["g_m_per_s2"],
    )


def make_rhs(p):
    series, omega = p["series"], p["omega"]
    mass, inertia, g = p["mass"], p["inertia"], p["g"]
    alpha_ref, speed_ref = p["alpha_ref"], p["speed_ref"]

    def value(s, t):
        c0, harmonics = series[s]
        return c0 + sum(c * math.sin(n * omega * t + phi) for n, (c, phi) in enumerate(harmonics, start=1))

    def rhs(t, y):
        u, w, q, theta = y
        alpha = math.atan2(w, u)
        speed = math.hypot(u, w)
        da, du = alpha - alpha_ref, speed - speed_ref
        x = value(0, t) + value(3, t) * da + value(6, t) * du
        z = value(1, t) + value(4, t) * da + value(7, t) * du
        m = value(2, t) + value(5, t) * da + value(8, t) * du
        return [-w * q + x / mass - g * math.sin(theta), u * q + z / mass + g * math.cos(theta), m / inertia, q]

    return rhs


def main():
    model_path, y0_json, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
    y0 = json.loads(y0_json)
    rhs = make_rhs(load(model_path))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        sol = solve_ivp(rhs, (0.0, 1.0), y0, method="DOP853", rtol=1e-10, atol=1e-12)
        times.append(time.perf_counter() - start)
    times.sort()
    print(json.dumps(dict(final=list(sol.y[:, -1]), median_s=times[len(times) // 2], nfev=int(sol.nfev), success=bool(sol.success))))


if __name__ == "__main__":
    main()
