#!/usr/bin/env bash
# Run a command inside a QEMU guest that has a real SocketCAN vcan0.
#
#   scripts/vcan_vm.sh [--out DIR] [--mem MiB] [--cpus N] [--timeout S] -- COMMAND [ARGS...]
#
# For machines whose kernel has no CAN support at all (this project's CI): the
# guest boots the stock Debian kernel (resolved at run time from the
# linux-image-amd64 metapackage, so security updates do not break it) with a
# busybox initramfs, loads the virtio/9p and CAN modules, mounts this machine's
# root file system read-only over 9p and chroots into it (tmpfs on /tmp), brings
# up vcan0 and lo, and runs COMMAND from the current directory. The command's
# output goes to this terminal; its exit status becomes this script's.
# --out DIR is mounted read-write at /mnt/out in the guest (results to keep).
#
# Software emulation (TCG): a KVM guest hangs at boot on these machines, and
# everything runs 10-30x slower than on the host, so tests in the guest use
# lock-step time, never wall-clock deadlines.
#
# Needs: qemu-system-x86_64, busybox (static), apt-get + dpkg-deb (to fetch the
# kernel once; cached in ${OPENER_VM_CACHE:-~/.cache/opener-vcan-vm}).
# On a machine whose kernel has CAN, use scripts/setup_vcan.sh instead.
set -euo pipefail

OUT=""
MEM=3072
CPUS=2
TIMEOUT=3600
while [ $# -gt 0 ]; do
  case "$1" in
    --out) OUT=$(realpath "$2"); shift 2 ;;
    --mem) MEM=$2; shift 2 ;;
    --cpus) CPUS=$2; shift 2 ;;
    --timeout) TIMEOUT=$2; shift 2 ;;
    --) shift; break ;;
    *) break ;;
  esac
done
[ $# -gt 0 ] || { echo "usage: $0 [--out DIR] [--mem MiB] [--cpus N] [--timeout S] -- COMMAND [ARGS...]" >&2; exit 2; }

die() { echo "vcan_vm: $*" >&2; exit 3; }
command -v qemu-system-x86_64 >/dev/null || die "qemu-system-x86_64 not found (Debian: apt-get install qemu-system-x86)"
BUSYBOX=$(command -v busybox || true)
[ -n "$BUSYBOX" ] || die "busybox not found (Debian: apt-get install busybox-static)"
case "$(ldd "$BUSYBOX" 2>&1 || true)" in
  *"not a dynamic"*) ;;
  *) die "$BUSYBOX is not statically linked (Debian: apt-get install busybox-static)" ;;
esac

CACHE=${OPENER_VM_CACHE:-$HOME/.cache/opener-vcan-vm}
mkdir -p "$CACHE"
# Resolve the kernel package now: the ABI number changes with security updates.
PKG=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
[ -n "$PKG" ] || die "cannot resolve the kernel package behind linux-image-amd64 (apt-get update?)"
ABI=${PKG#linux-image-}
KDIR="$CACHE/$PKG"
if [ ! -f "$KDIR/boot/vmlinuz-$ABI" ]; then
  echo "vcan_vm: fetching $PKG (once)" >&2
  tmp=$(mktemp -d)
  (cd "$tmp" && apt-get download "$PKG" >/dev/null) || die "apt-get download $PKG failed"
  rm -rf "$KDIR.part" && mkdir -p "$KDIR.part"
  dpkg-deb -x "$tmp"/*.deb "$KDIR.part"
  rm -rf "$tmp" "$KDIR" && mv "$KDIR.part" "$KDIR"
fi
MODDIR="$KDIR/lib/modules/$ABI/kernel"

WORK=$(mktemp -d "$CACHE/run.XXXXXX")
trap 'rm -rf "$WORK"' EXIT
INITRD_DIR="$WORK/initrd"
mkdir -p "$INITRD_DIR"/{bin,dev,proc,sys,host,mods,out}
cp "$BUSYBOX" "$INITRD_DIR/bin/busybox"
# Load order matters: each module needs the ones before it.
MODS="virtio_ring virtio virtio_pci_modern_dev virtio_pci_legacy_dev virtio_pci 9pnet 9pnet_virtio netfs fscache 9p can can-raw can-dev vcan"
for m in $MODS; do
  f=$(find "$MODDIR" \( -name "$m.ko" -o -name "$m.ko.xz" -o -name "$m.ko.zst" \) | head -1)
  [ -n "$f" ] || { [ "$m" = fscache ] || [ "$m" = netfs ] && continue; die "module $m not found in $PKG"; }
  case "$f" in
    *.xz) xz -dc "$f" > "$INITRD_DIR/mods/$m.ko" ;;
    *.zst) zstd -qdc "$f" > "$INITRD_DIR/mods/$m.ko" ;;
    *) cp "$f" "$INITRD_DIR/mods/$m.ko" ;;
  esac
done

# /tmp in the guest: a fresh tmpfs, unless this checkout itself lives under /tmp
# (a CI clone), which a tmpfs would hide; then /tmp stays (read-only) and
# TMPDIR points at a tmpfs under /mnt.
case "$PWD/" in
  /tmp/*) TMP_TMPFS=0; GUEST_TMP=/mnt/tmp ;;
  *) TMP_TMPFS=1; GUEST_TMP=/tmp ;;
esac

# The command and its environment, run inside the chroot.
{
  echo "#!/bin/bash"
  echo "cd $(printf '%q' "$PWD") || exit 97"
  echo "export PATH=$(printf '%q' "$PATH") HOME=$GUEST_TMP TMPDIR=$GUEST_TMP PYTHONDONTWRITEBYTECODE=1 OPENER_IN_VCAN_VM=1"
  [ -n "${VIRTUAL_ENV:-}" ] && echo "export VIRTUAL_ENV=$(printf '%q' "$VIRTUAL_ENV")"
  [ -n "$OUT" ] && echo "export OPENER_VM_OUT=/mnt/out"
  printf 'exec'
  printf ' %q' "$@"
  echo
} > "$INITRD_DIR/cmd.sh"
chmod +x "$INITRD_DIR/cmd.sh"

cat > "$INITRD_DIR/init" <<EOF
#!/bin/busybox sh
/bin/busybox --install -s /bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for m in $MODS; do [ -f /mods/\$m.ko ] && insmod /mods/\$m.ko; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144,cache=loose host /host || { echo "VCANVM: 9p mount failed"; poweroff -f; }
for d in proc sys dev; do mount --bind /\$d /host/\$d; done
[ $TMP_TMPFS = 1 ] && mount -t tmpfs -o size=1536m tmpfs /host/tmp
mount -t tmpfs -o size=1536m tmpfs /host/mnt
mkdir -p /host/mnt/out /host/mnt/tmp
[ -e /sys/bus/virtio/drivers/9pnet_virtio ] && mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 out /host/mnt/out 2>/dev/null
mount -t tmpfs tmpfs /host/run 2>/dev/null
mount -t devpts devpts /host/dev/pts 2>/dev/null
mount -t tmpfs tmpfs /host/dev/shm 2>/dev/null
cp /cmd.sh /host/mnt/.vcanvm_cmd.sh
chroot /host /bin/sh -c 'ip link set lo up; ip link add dev vcan0 type vcan && ip link set vcan0 txqueuelen 10000 && ip link set vcan0 up' || echo "VCANVM: vcan0 setup failed"
chroot /host /bin/bash /mnt/.vcanvm_cmd.sh
rc=\$?
echo "VCANVM_RC=\$rc"
sync
poweroff -f
EOF
chmod +x "$INITRD_DIR/init"
(cd "$INITRD_DIR" && find . | "$BUSYBOX" cpio -o -H newc 2>/dev/null | gzip -1) > "$WORK/initrd.gz"

SHARE_OUT=()
[ -n "$OUT" ] && SHARE_OUT=(-virtfs "local,path=$OUT,mount_tag=out,security_model=none,multidevs=remap")
LOG="$WORK/console.log"
set +e
timeout --foreground "$TIMEOUT" qemu-system-x86_64 \
  -accel tcg,thread=multi -cpu max -m "$MEM" -smp "$CPUS" -nographic -no-reboot \
  -fw_cfg name=etc/sercon-port,string=0 \
  -kernel "$KDIR/boot/vmlinuz-$ABI" -initrd "$WORK/initrd.gz" \
  -append "console=ttyS0 quiet loglevel=3 panic=-1 rdinit=/init" \
  -virtfs "local,path=/,mount_tag=host,security_model=none,readonly=on,multidevs=remap" \
  "${SHARE_OUT[@]}" -nic none 2> >(grep -v "externally provided fw_cfg" >&2) \
  | tee "$LOG" | grep --line-buffered -a -v '^VCANVM_RC='
qrc=${PIPESTATUS[0]}
set -e
rc=$(grep -a -o 'VCANVM_RC=[0-9]*' "$LOG" | tail -1 | cut -d= -f2)
if [ -z "$rc" ]; then
  [ "$qrc" = 124 ] && die "the guest did not finish within $TIMEOUT s"
  die "the guest ended without an exit status (qemu rc $qrc)"
fi
exit "$rc"
