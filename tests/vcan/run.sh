#!/usr/bin/env bash
# Run BINARY [ARGS...] inside a throwaway qemu VM whose Debian kernel has
# SocketCAN, with vcan0 up in CAN FD mode (mtu 72). Needed because the host
# kernel has no AF_CAN. Exits with the binary's exit status.
#
# Environment:
#   TETHER_VCAN_CACHE    kernel cache dir (default ~/.cache/tether-vcan)
#   TETHER_VCAN_TIMEOUT  seconds before the VM is killed (default 300)
#   TETHER_VCAN_NATIVE=1 run natively (host must have SocketCAN)
#   TETHER_VCAN_MEM      guest RAM in MiB (default: sized from the initramfs)
#   TETHER_VCAN_SMP      guest vCPUs (default 1)
#   TETHER_VCAN_ENV      space-separated NAME=VALUE pairs exported in the guest
#   TETHER_VCAN_FILES    space-separated host paths copied into the guest at
#                        the same absolute path (data files a test reads)
#   TETHER_VCAN_BZIMAGE=1 boot the bzImage instead of the extracted vmlinux
#   TETHER_VCAN_APPEND   extra kernel command-line arguments
set -euo pipefail

log() { printf 'tether-vcan: %s\n' "$*" >&2; }
t0=$(date +%s.%N)
since() { awk -v a="$1" -v b="$(date +%s.%N)" 'BEGIN{printf "%.2f", b-a}'; }
die() { log "error: $*"; exit 125; }

[[ $# -ge 1 ]] || { echo "usage: $0 BINARY [ARGS...]" >&2; exit 2; }
bin=$1; shift
[[ -f $bin && -x $bin ]] || die "not an executable file: $bin"
bin=$(readlink -f -- "$bin")

# --- native mode: the host has SocketCAN, no VM needed ----------------------
if [[ ${TETHER_VCAN_NATIVE:-0} == 1 ]]; then
  if ! ip link show vcan0 >/dev/null 2>&1; then
    modprobe vcan 2>/dev/null || true
    ip link add dev vcan0 type vcan || die "TETHER_VCAN_NATIVE=1 but vcan0 cannot be created"
  fi
  # CAN FD needs mtu 72; set it only if needed (may need root).
  if [[ $(cat /sys/class/net/vcan0/mtu) != 72 ]]; then
    if ! { ip link set vcan0 down && ip link set vcan0 mtu 72; }; then die "cannot set vcan0 mtu 72"; fi
  fi
  ip link set vcan0 up 2>/dev/null || true
  exec "$bin" "$@"
fi

cache=${TETHER_VCAN_CACHE:-$HOME/.cache/tether-vcan}
timeout_s=${TETHER_VCAN_TIMEOUT:-300}
mkdir -p "$cache"

# --- host tools --------------------------------------------------------------
# shellcheck disable=SC2317  # called through quiet()
as_root() { if [[ $EUID -eq 0 ]]; then "$@"; else sudo "$@"; fi; }
quiet() {  # run quietly, but show the output if it fails
  local out rc=0
  out=$("$@" 2>&1) || rc=$?
  [[ $rc == 0 ]] || { printf '%s\n' "$out" >&2; die "failed ($rc): $*"; }
}
apt_updated=0
apt_update() {  # at most once per run; fresh CI machines have empty lists
  [[ $apt_updated == 1 ]] && return 0
  quiet as_root apt-get update -qq
  apt_updated=1
}
need=()
for pkg in qemu-system-x86 busybox-static cpio xz-utils; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'ok installed' || need+=("$pkg")
done
if [[ ${#need[@]} -gt 0 ]]; then
  log "installing ${need[*]}"
  apt_update
  # No recommends: skips the qemu GUI/OVMF stack we do not need.
  quiet as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
    --no-install-recommends "${need[@]}"
  log "installed in $(since "$t0") s"
fi

# --- kernel: download + extract once, shared by concurrent runs ---------------
exec 9>"$cache/.lock"
flock 9
kdir=""
[[ -f $cache/current ]] && kdir=$cache/$(cat "$cache/current")
if [[ -z $kdir || ! -f $kdir/ok ]]; then
  kpkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-/{print $2; exit}' || true)
  if [[ -z $kpkg ]]; then apt_update
    kpkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-/{print $2; exit}' || true)
  fi
  [[ -n $kpkg ]] || die "cannot resolve the kernel package behind linux-image-amd64"
  log "downloading $kpkg into $cache (once)"
  kdir=$cache/$kpkg
  rm -rf "$kdir" && mkdir -p "$kdir/dl"
  # The sandbox option silences apt's "unsandboxed as root" warning.
  (cd "$kdir/dl" && quiet apt-get download -qq -o APT::Sandbox::User=root "$kpkg")
  mkdir -p "$kdir/x"
  # Only the kernel and the CAN modules are needed; skip the other ~400 MB.
  dpkg-deb --fsys-tarfile "$kdir"/dl/*.deb | tar -x -C "$kdir/x" --wildcards \
    '*/boot/vmlinuz-*' '*/kernel/net/can/*' '*/kernel/drivers/net/can/dev/*' \
    '*/kernel/drivers/net/can/vcan.ko*'
  rm -rf "$kdir/dl"
  mkdir -p "$kdir/modules"
  while IFS= read -r ko; do
    name=$(basename "$ko")
    # busybox insmod cannot read compressed modules.
    case $name in
      *.ko.xz)  xz -dc "$ko" >"$kdir/modules/${name%.xz}" ;;
      *.ko.zst) zstd -qdc "$ko" >"$kdir/modules/${name%.zst}" ;;
      *.ko.gz)  gzip -dc "$ko" >"$kdir/modules/${name%.gz}" ;;
      *)        cp "$ko" "$kdir/modules/$name" ;;
    esac
  done < <(find "$kdir/x" -name '*.ko*')
  for m in can can-raw can-dev vcan; do
    [[ -f $kdir/modules/$m.ko ]] || die "module $m.ko missing from $kpkg"
  done
  cp "$(find "$kdir/x" -name 'vmlinuz-*' | head -n1)" "$kdir/bzImage"
  # Booting the ELF vmlinux via its PVH entry skips the in-guest decompression
  # (~2.5 s under TCG). Same method as the kernel's scripts/extract-vmlinux.
  off=$(LC_ALL=C grep -obUaP '\xfd7zXZ\x00' "$kdir/bzImage" | head -n1 | cut -d: -f1 || true)
  if [[ -n $off ]]; then
    tail -c +$((off + 1)) "$kdir/bzImage" | xz -dcq >"$kdir/vmlinux" 2>/dev/null || true
    # xz stops with an error at the trailing bzImage bytes; keep it if it is ELF.
    if [[ $(head -c 4 "$kdir/vmlinux" | od -An -tx1 | tr -d ' ') != 7f454c46 ]]; then
      rm -f "$kdir/vmlinux"
    fi
  fi
  rm -rf "$kdir/x"
  touch "$kdir/ok"
  log "kernel ready in $(since "$t0") s since start ($(du -sh "$kdir" | cut -f1) cached)"
  basename "$kdir" >"$cache/current"
fi
exec 9>&-

kernel=$kdir/bzImage
[[ ${TETHER_VCAN_BZIMAGE:-0} != 1 && -f $kdir/vmlinux ]] && kernel=$kdir/vmlinux

# --- initramfs for this binary --------------------------------------------------
work=$(mktemp -d "${TMPDIR:-/tmp}/tether-vcan.XXXXXX")
trap 'rm -rf "$work"' EXIT
root=$work/root
# No tmpfs on /tmp: the rootfs is already RAM, and a mount would hide a binary
# that lives under /tmp on the host.
mkdir -p "$root"/{bin,dev,proc,sys,tmp,run,root,lib/modules}
chmod 1777 "$root/tmp"
cp /bin/busybox "$root/bin/busybox"
cp "$kdir"/modules/*.ko "$root/lib/modules/"

copy_in() {  # copy a host path to the same absolute path in the guest
  mkdir -p "$root$(dirname "$1")"
  cp -L "$1" "$root$1"
}
copy_in "$bin"
# Shared libraries + dynamic loader; a static binary makes ldd fail, that is fine.
while read -r lib; do
  [[ -n $lib ]] && copy_in "$lib"
done < <(ldd "$bin" 2>/dev/null | awk '/=> \//{print $3} /^[ \t]*\//{print $1}' | sort -u)
for f in ${TETHER_VCAN_FILES:-}; do  # files or directories
  f=$(readlink -f -- "$f")
  mkdir -p "$root$(dirname "$f")"
  cp -rL -- "$f" "$root$f"
done

# Quote for POSIX sh (busybox ash): 'it'\''s'
shq() { local s=${1//\'/\'\\\'\'}; printf "'%s'" "$s"; }
cmd=$(shq "$bin")
for a in "$@"; do cmd+=" $(shq "$a")"; done
envs=""
for e in ${TETHER_VCAN_ENV:-}; do envs+="export $(shq "$e")"$'\n'; done
nonce=$(od -An -N6 -tx1 /dev/urandom | tr -d ' \n')
cwd=$PWD

cat >"$root/init" <<EOF
#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin HOME=/root TMPDIR=/tmp
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
# Pseudo-terminals (the serial path) and shared memory (iceoryx2).
mkdir -p /dev/pts /dev/shm
mount -t devpts devpts /dev/pts
mount -t tmpfs shm /dev/shm
# Raw output: no \\n -> \\r\\n on the serial line, so the host sees bytes as written.
stty -F /dev/console -opost 2>/dev/null
echo "TETHER_VCAN_INIT uptime=\$(cut -d' ' -f1 /proc/uptime)"
fail() { echo "tether-vcan guest: \$*"; echo "TETHER_VCAN_EXIT=125 run=$nonce"; poweroff -f; }
# Dependency order: can-dev <- vcan, can <- can-raw/can-bcm/can-isotp.
for m in can-dev can can-raw vcan; do
  insmod /lib/modules/\$m.ko || fail "insmod \$m failed"
done
for m in can-bcm can-gw can-isotp can-j1939; do
  [ -f /lib/modules/\$m.ko ] && insmod /lib/modules/\$m.ko 2>/dev/null
done
ip link set lo up
ip link add dev vcan0 type vcan || fail "cannot create vcan0"
ip link set vcan0 mtu 72 || fail "cannot set vcan0 mtu 72 (CAN FD)"
ip link set vcan0 up || fail "cannot bring vcan0 up"
$envs
mkdir -p $(shq "$cwd") && cd $(shq "$cwd")
$cmd </dev/null 2>&1
rc=\$?
echo "TETHER_VCAN_EXIT=\$rc run=$nonce"
poweroff -f
EOF
chmod +x "$root/init"
# Uncompressed cpio: building and unpacking it is faster than compressing.
(cd "$root" && find . | cpio -o -H newc --quiet) >"$work/initrd.cpio"

initrd_mb=$(( $(stat -c %s "$work/initrd.cpio") / 1048576 ))
# The guest holds the cpio and its unpacked copy in RAM, plus the test's needs.
mem=${TETHER_VCAN_MEM:-$(( initrd_mb * 3 + 384 > 512 ? initrd_mb * 3 + 384 : 512 ))}

# --- boot -------------------------------------------------------------------------
log "booting $(basename "$kdir")/$(basename "$kernel") with $(basename "$bin"): initrd ${initrd_mb} MiB, ${mem} MiB RAM, timeout ${timeout_s}s"
start=$(date +%s.%N)
set +e
# stdin from /dev/null: qemu must not put a developer's terminal into raw mode.
timeout -k 5 "$timeout_s" qemu-system-x86_64 -accel tcg -cpu max -m "$mem" \
  -smp "${TETHER_VCAN_SMP:-1}" -nodefaults -display none -serial stdio -no-reboot \
  -kernel "$kernel" -initrd "$work/initrd.cpio" \
  -append "console=ttyS0 panic=-1 quiet loglevel=3 ${TETHER_VCAN_APPEND:-}" </dev/null | tee "$work/console.log"
qemu_rc=${PIPESTATUS[0]}
set -e
end=$(date +%s.%N)

boot=$(tr -d '\r' <"$work/console.log" | sed -n 's/^TETHER_VCAN_INIT uptime=\([0-9.]*\).*/\1/p' | tail -n1)
rc=$(tr -d '\r' <"$work/console.log" | sed -n "s/^TETHER_VCAN_EXIT=\([0-9]*\) run=$nonce\$/\1/p" | tail -n1)
log "VM step took $(awk -v a="$start" -v b="$end" 'BEGIN{printf "%.2f", b-a}') s (guest init reached at ${boot:-?} s uptime)"
if [[ -z $rc ]]; then
  if [[ $qemu_rc == 124 || $qemu_rc == 137 ]]; then
    log "error: timed out after ${timeout_s}s (TETHER_VCAN_TIMEOUT) without an exit marker"
  else
    log "error: no TETHER_VCAN_EXIT marker (kernel panic, guest crash or qemu failure; qemu exit $qemu_rc)"
  fi
  exit 125
fi
log "binary exited with status $rc"
exit "$rc"
