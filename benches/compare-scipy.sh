#!/usr/bin/env bash
# Side-by-side benchmark: 1 s of locust G's NLTP model at rtol 1e-10 in
# tether (DOPRI5 and extrapolation) and in SciPy's solve_ivp(DOP853), in
# one run on one machine. Installs SciPy into a venv under target/.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=target/bench-venv
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet scipy
fi
rust=$(cargo bench --quiet --bench physics -- --json 2>/dev/null | tail -n 1)
y0=$(echo "$rust" | "$venv/bin/python" -c 'import json,sys; print(json.dumps(json.load(sys.stdin)["y0"]))')
scipy=$("$venv/bin/python" benches/scipy_nltp.py rig-config/models/locust-G.toml "$y0" "${REPEATS:-7}")
RUST="$rust" SCIPY="$scipy" "$venv/bin/python" - <<'PY'
import json, os
r, s = json.loads(os.environ["RUST"]), json.loads(os.environ["SCIPY"])
assert s["success"]
print("locust G NLTP, 1 s from equilibrium, rtol 1e-10, atol 1e-12")
print(f"  SciPy DOP853:          {s['median_s']*1e3:9.2f} ms  ({s['nfev']} evaluations)")
for key, name in (("dopri5", "tether DOPRI5"), ("extrapolation", "tether extrapolation")):
    diff = max(abs(a - b) for a, b in zip(r[f"{key}_final"], s["final"]))
    print(f"  {name+':':22} {r[key+'_median_s']*1e3:9.3f} ms  ({r[key+'_evaluations']} evaluations)  "
          f"{s['median_s']/r[key+'_median_s']:7.0f}x faster, final state differs by {diff:.2e}")
PY
