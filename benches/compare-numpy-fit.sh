#!/usr/bin/env bash
# Side-by-side benchmark: the full series of `tether fit` (15 angle, 15
# reference and 7 speed recordings of 15 s at 10 kHz) against NumPy's
# lstsq on the same design matrices, in one run on one machine. Installs
# NumPy into a venv under target/.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=target/bench-venv-numpy
if ! "$venv/bin/python" -c 'import numpy' 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet numpy
fi
dump=target/fit-bench.bin
rust=$(cargo bench --quiet --bench fit -- --json --dump "$dump" 2>/dev/null | tail -n 1)
numpy=$("$venv/bin/python" benches/numpy_fit.py "$dump" "${REPEATS:-3}")
rm -f "$dump"
RUST="$rust" NUMPY="$numpy" "$venv/bin/python" - <<'PY'
import json, os
r, n = json.loads(os.environ["RUST"]), json.loads(os.environ["NUMPY"])
assert r["samples"] >= n["samples"]
diff = max(abs(a - b) for a, b in zip(r["first_z_coefficients"], n["first_z_coefficients"]))
print(f"full series, {r['recordings']} recordings, {n['samples']} samples in whole beats")
print(f"  tether, whole section 4 pipeline:         {r['pipeline_median_s']:8.3f} s")
print(f"  tether, per-recording fits (h = 10, 8):   {r['fourier_median_s']:8.3f} s")
print(f"  NumPy lstsq, same design matrices:        {n['lstsq_median_s']:8.3f} s "
      f"(+ {n['design_build_s']:.3f} s building them)")
print(f"  ratio NumPy lstsq / tether fits: {n['lstsq_median_s'] / r['fourier_median_s']:.1f}x; "
      f"NumPy lstsq / tether's whole pipeline: {n['lstsq_median_s'] / r['pipeline_median_s']:.1f}x")
print(f"  recording 0, Z, h = 8: coefficients differ by at most {diff:.2e} N")
assert diff < 1e-9
PY
