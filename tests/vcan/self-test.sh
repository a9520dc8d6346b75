#!/usr/bin/env bash
# Self-test of the vcan runner: builds can_probe with gcc (outside the cargo
# build), pushes 100000 classic + 100000 CAN FD frames through vcan0 in the VM,
# then checks that failures inside the VM reach run.sh's exit status.
# usage: tests/vcan/self-test.sh [N]   (default N=100000)
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
n=${1:-100000}
tmp=$(mktemp -d "${TMPDIR:-/tmp}/tether-vcan-selftest.XXXXXX")
trap 'rm -rf "$tmp"' EXIT

# The probe needs a C compiler and the linux/can headers (libc6-dev pulls them).
if ! command -v gcc >/dev/null || [[ ! -f /usr/include/linux/can/raw.h ]]; then
  [[ $EUID -eq 0 ]] || { echo "self-test: need gcc and libc6-dev" >&2; exit 1; }
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends gcc libc6-dev >/dev/null
fi
# Dynamically linked on purpose: exercises run.sh's ldd/loader copying.
gcc -O2 -Wall -Wextra -Werror -o "$tmp/can_probe" "$here/can_probe.c"

pass=0 fail=0
echo "== self-test 1: can_probe $n through vcan0 in the VM"
if "$here/run.sh" "$tmp/can_probe" "$n"; then
  echo "self-test 1: ok"; pass=$((pass + 1))
else
  echo "self-test 1: FAILED (exit $?)"; fail=$((fail + 1))
fi

# Failures in the guest must come back as the same non-zero status.
expect_status() {  # WANT DESCRIPTION BINARY [ARGS...]
  local want=$1 what=$2 rc=0; shift 2
  echo "== self-test: $what (want exit $want)"
  "$here/run.sh" "$@" || rc=$?
  if [[ $rc == "$want" ]]; then echo "self-test: $what: ok"; pass=$((pass + 1))
  else echo "self-test: $what: FAILED (exit $rc, want $want)"; fail=$((fail + 1)); fi
}
expect_status 2 "probe with a bad argument" "$tmp/can_probe" not-a-number
cp /bin/false "$tmp/false"
expect_status 1 "/bin/false" "$tmp/false"

echo "$pass passed, $fail failed"
[[ $fail == 0 ]]
