#!/bin/sh
# make aarch64-check: install the receiver on an emulated arm64 Debian the documented way, run the
# receiver's tests and `make demo` there, and compare onnxruntime's outputs with this machine's.
#
#   sh scripts/aarch64-check.sh [bookworm|trixie ...]      (default: bookworm trixie)
#
# Needs root, debootstrap, qemu-user-static and binfmt-support (the aarch64 binfmt handler
# enabled: update-binfmts --enable qemu-aarch64).  The root file systems are built once under
# $AARCH64_ROOT (default /tmp/occ-arm64) and reused.  Raspberry Pi OS's python3-picamera2 is not
# in Debian's archive: the check installs what it brings that matters here, apt's python3-numpy,
# and the receiver's tests use the picamera2 stand-in as on any machine without a Pi camera.
# TESTS=... runs those test files instead of all of tests/receiver (a shorter check); SYSFS=0 does
# not mount /sys in the root (see the mount below); JOBS=N runs
# N test files at a time (default 2, one pytest each); COMPARE=0
# leaves out the onnxruntime comparison (about a minute under emulation; it runs as the queue's last job
# and fails the check above onnx_outputs' tolerance, 1e-4).  The check fails when a
# receiver test or make demo fails.  The tests run with OCC_RX_TEST_SLOWDOWN=10: their limits on waiting for a
# subprocess stretch tenfold (tests/receiver/tools_support.py), as Python under qemu-user is slow.
# qemu emulates a Raspberry Pi 4's core (QEMU_CPU=cortex-a72; cortex-a76 is a Pi 5's): its default,
# "max", offers SVE and SME, which no Pi has, and onnxruntime ran a CAE window 1.4x slower on it.
# Log: $AARCH64_ROOT/<suite>.check.log; summary in docs/pi.md.  Bookworm takes about 40 min on 2 idle
# x86-64 cores (a reused root file system; debootstrap adds about 4 min); Trixie several times that.
set -eu
SRC=$(cd "$(dirname "$0")/.." && pwd)
ROOTS=${AARCH64_ROOT:-/tmp/occ-arm64}
SUITES=${*:-bookworm trixie}
PY=${PYTHON:-$SRC/.venv/bin/python}
mkdir -p "$ROOTS"

need() { command -v "$1" >/dev/null || { echo "aarch64-check: $1 is missing: apt-get install -y debootstrap qemu-user-static binfmt-support" >&2; exit 2; }; }
need debootstrap; need qemu-aarch64-static
if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
  mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc 2>/dev/null || true
  update-binfmts --enable qemu-aarch64 >/dev/null 2>&1 || true
fi
[ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ] || { echo "aarch64-check: the kernel's aarch64 binfmt handler cannot be enabled here" >&2; exit 2; }

[ "${COMPARE:-1}" != 1 ] || "$PY" -m receiver.tools.onnx_outputs save "$ROOTS/onnx-host.npz"

for suite in $SUITES; do
  root=$ROOTS/$suite
  log=$root.check.log
  t0=$(date +%s)
  if [ ! -f "$root/.second-stage-done" ]; then
    rm -rf "$root"
    debootstrap --arch=arm64 --foreign --variant=minbase --include=ca-certificates "$suite" "$root" http://deb.debian.org/debian
    cp /usr/bin/qemu-aarch64-static "$root/usr/bin/"
    chroot "$root" /debootstrap/debootstrap --second-stage
    touch "$root/.second-stage-done"
  fi
  t1=$(date +%s)
  cp /etc/resolv.conf "$root/etc/resolv.conf"
  # this machine's CA bundle, for a network whose proxy re-signs TLS (pip then trusts what the host trusts)
  cp /etc/ssl/certs/ca-certificates.crt "$root/etc/ssl/certs/host-ca-certificates.crt"
  mountpoint -q "$root/proc" || mount -t proc proc "$root/proc"
  # onnxruntime's cpuinfo reads /sys.  SYSFS=0 leaves it out, for a host that has only Debian 12's
  # qemu 7.2 (docs/pi.md asks for bookworm-backports' 10.0.2).  On 2026-12-23, with 7.2 on this
  # VM, every `import onnxruntime` segfaulted in cpuinfo's start-up when /sys was there.  Without
  # it onnxruntime warns (cpuinfo_initialize failed) and runs its generic kernels; the output
  # comparison below still holds it to 1e-4.
  if [ "${SYSFS:-1}" = 1 ]; then mountpoint -q "$root/sys" || mount -t sysfs sysfs "$root/sys"; fi
  mountpoint -q "$root/dev" || mount --rbind /dev "$root/dev"
  rm -rf "$root/tmp/occ-rx" && mkdir -p "$root/tmp/occ-rx"
  (cd "$SRC" && git ls-files -co --exclude-standard | tar -cf - -T -) | tar -xf - -C "$root/tmp/occ-rx"
  [ "${COMPARE:-1}" != 1 ] || cp "$ROOTS/onnx-host.npz" "$root/tmp/onnx-host.npz"
  # what runs inside: the README's "Install on a Raspberry Pi" commands (apt's picamera2 replaced
  # by the numpy it depends on), then the receiver's tests, make demo, and the model outputs
  cat > "$root/tmp/check-inside.sh" <<'INSIDE'
set -eu
export DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
echo "== $(. /etc/os-release; echo "$PRETTY_NAME") $(uname -m), $(python3 --version 2>/dev/null || echo no python yet)"
t=$(date +%s)
apt-get update -q >/dev/null
apt-get install -y -q python3-numpy python3-venv git make systemd procps >/dev/null  # test_systemd runs systemd-analyze (as .ci/run installs it) on a unit whose ExecReload is /bin/kill (procps; minbase lacks both, a Pi OS has them)
# the MQTT and AX.25 sinks' tests need a real broker and direwolf's kissutil, as .ci/run installs them
# (strace is left out: qemu-user cannot ptrace, so the system-call trace test is skipped here)
apt-get install -y -q --no-install-recommends mosquitto direwolf openssl >/dev/null
echo "== apt: $(dpkg-query -W -f='python3 ${Version}' python3), $(dpkg-query -W -f='python3-numpy ${Version}' python3-numpy) ($(( $(date +%s) - t )) s)"
t=$(date +%s)
rm -rf /opt/occ-rx  # a fresh install each time, as on a new Pi
sh /tmp/occ-rx/scripts/install-pi.sh /opt/occ-rx
echo "== install ($(( $(date +%s) - t )) s)"
/opt/occ-rx/bin/pip list 2>/dev/null | grep -iE '^(numpy|opencv[a-z-]*|onnxruntime|pyserial|torch) ' || true
echo "== entry points"
ls /opt/occ-rx/bin | grep '^occ-' | tr '\n' ' '; echo
/opt/occ-rx/bin/occ-train --help >/dev/null 2>/tmp/train.err && echo "occ-train runs (unexpected)" || echo "occ-train says: $(cat /tmp/train.err)"
t=$(date +%s)
cd /tmp/occ-rx
# the receiver's test extras (pyproject.toml's [project.optional-dependencies] test: pytest,
# hypothesis, mypy, paho-mqtt, onnx; tx-test: pioasm; no torch), numpy held at the system's as install-pi.sh holds it
/opt/occ-rx/bin/python - > /tmp/test-extra.txt <<'PY'
import tomllib
extras = tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]
print("\n".join(extras["test"] + extras["tx-test"]))  # tx-test: occ-tx's PIO assembler (pure Python)
PY
echo "numpy==$(python3 -c 'import numpy; print(numpy.__version__)')" > /tmp/numpy-system.txt
echo "== test extra: $(tr '\n' ' ' < /tmp/test-extra.txt)"
# and setuptools >= 77, as the Makefile's receiver venv has: test_packaging builds the wheel without
# build isolation (apt's Python 3.11 venv brings setuptools 66, which cannot build this pyproject.toml)
/opt/occ-rx/bin/pip install -q --constraint /tmp/numpy-system.txt -r /tmp/test-extra.txt 'setuptools>=77'
/opt/occ-rx/bin/pip list 2>/dev/null | grep -iE '^(numpy|onnx|pytest|hypothesis|mypy|paho-mqtt|setuptools) ' | tr -s ' ' | tr '\n' ';'; echo
# one pytest per test file, JOBS at a time (default 2), longest first: a crash of the emulated
# interpreter (qemu-user has aborted one) then costs one file, not the rest of the suite, and both
# cores work.  Each file's output: /tmp/pytest/<file>.log; one line a file in /tmp/pytest/summary.
files=${TESTS:-$(ls tests/receiver/test_*.py)}
echo "== receiver tests: python -m pytest -q -p no:cacheprovider -rfEs FILE ${TEST_ARGS:-}, $(echo $files | wc -w) files, ${JOBS:-2} at a time"
rm -rf /tmp/pytest /tmp/pt && mkdir -p /tmp/pytest /tmp/pt
for f in $files; do echo "$f"; done | sort -t/ -k3 > /tmp/test-files.txt
# the files that take longest first, so that the last one to start is short.  SPLIT: test
# cases that run as jobs of their own, so that both cores share their file (the paper's cae2 over 760
# frames is most of test_pipeline_accuracy under emulation); their file's job deselects them.
SPLIT="tests/receiver/test_pipeline_accuracy.py::test_cae_444us_20db_ber_below_1e4_and_plain_clearly_worse[cae2]"
for id in $SPLIT; do grep -qxF "${id%%::*}" /tmp/test-files.txt && echo "$id"; done > /tmp/test-split.txt || true  # (not $t: it times the tests)
cp /tmp/test-split.txt /tmp/test-order.txt
# (the order of the last emulated run's times, docs/pi.md)
for f in test_pipeline_accuracy test_false_packets test_pipeline_hard test_evaluation test_tx_link test_bench \
         test_general_cae test_camera_replays test_golden test_messages test_fast_paths test_soak; do
  grep "/$f.py$" /tmp/test-files.txt || true
done >> /tmp/test-order.txt
grep -vxF -f /tmp/test-order.txt /tmp/test-files.txt >> /tmp/test-order.txt || true
# the onnxruntime comparison is one more job in the same queue, started last: it then runs on the
# core that the longest test file leaves idle, not after the whole suite
[ "${COMPARE:-1}" != 1 ] || echo COMPARE >> /tmp/test-order.txt
cat > /tmp/run-one.sh <<'ONE'
set -f  # no globbing: a test id holds [ ]
f=$1; n=$(basename "${f%%::*}" .py); s=$(date +%s)
deselect=""
case "$f" in
  *::*) n="$n-$(echo "${f#*::}" | tr -c 'A-Za-z0-9_.\n-' '_')" ;;  # one test case of a split file
  *) for t in $(grep -F "$f::" /tmp/test-split.txt); do deselect="$deselect --deselect $t"; done ;;
esac
if [ "$f" = COMPARE ]; then
  { /opt/occ-rx/bin/python -m receiver.tools.onnx_outputs save /tmp/onnx-aarch64.npz &&
    /opt/occ-rx/bin/python -m receiver.tools.onnx_outputs compare /tmp/onnx-host.npz /tmp/onnx-aarch64.npz; } > /tmp/compare.log 2>&1
  rc=$?; echo $rc > /tmp/compare.rc
  echo "== onnx outputs compared, exit $rc, $(( $(date +%s) - s )) s" >> /tmp/compare.log
  exit 0
fi
/opt/occ-rx/bin/python -m pytest -q -p no:cacheprovider -rfEs --basetemp=/tmp/pt/$n "$f" $deselect ${TEST_ARGS:-} > /tmp/pytest/$n.log 2>&1
rc=$?
echo "$n exit $rc, $(( $(date +%s) - s )) s: $(grep -E '(passed|failed|error|skipped)' /tmp/pytest/$n.log | tail -1 | tr -d '=')" >> /tmp/pytest/summary
ONE
xargs -P "${JOBS:-2}" -n 1 sh /tmp/run-one.sh < /tmp/test-order.txt
sort /tmp/pytest/summary
tests=0
grep -q ' exit [^0]' /tmp/pytest/summary && tests=1
if [ $tests -ne 0 ]; then for n in $(grep ' exit [^0]' /tmp/pytest/summary | cut -d' ' -f1); do echo "-- $n"; tail -30 /tmp/pytest/$n.log; done; fi
passed=$(grep -oE '[0-9]+ passed' /tmp/pytest/summary | awk '{s+=$1} END {print s+0}')
failed=$(grep -oE '[0-9]+ failed' /tmp/pytest/summary | awk '{s+=$1} END {print s+0}')
skipped=$(grep -oE '[0-9]+ skipped' /tmp/pytest/summary | awk '{s+=$1} END {print s+0}')
echo "== tests exit $tests: $passed passed, $failed failed, $skipped skipped in $(wc -l < /tmp/pytest/summary) files ($(( $(date +%s) - t )) s; each file's output: /tmp/pytest/ in the root file system)"
t=$(date +%s)
echo "== make demo"
touch /opt/occ-rx/.installed
demo=0
make demo VENV=/opt/occ-rx > /tmp/demo.log 2>&1 || demo=$?
grep -v '"class": "packet"' /tmp/demo.log | tail -6  # its summary (stderr), not the packet lines
echo "== demo exit $demo ($(( $(date +%s) - t )) s)"
[ $tests -ne 0 ] || tests=$demo
if [ "${COMPARE:-1}" = 1 ]; then
  echo "== onnx outputs, aarch64 vs this host"
  cat /tmp/compare.log
  [ "$(cat /tmp/compare.rc 2>/dev/null)" = 0 ] || tests=1
fi
exit $tests
INSIDE
  echo "== $suite: root file system $(( t1 - t0 )) s" | tee "$log"
  status=0
  chroot "$root" /usr/bin/env -i QEMU_CPU="${QEMU_CPU:-cortex-a72}" PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root TEST_ARGS="${TEST_ARGS:-}" TESTS="${TESTS:-}" COMPARE="${COMPARE:-1}" JOBS="${JOBS:-2}" OCC_RX_TEST_SLOWDOWN=10 \
    PIP_CERT=/etc/ssl/certs/host-ca-certificates.crt \
    sh /tmp/check-inside.sh >> "$log" 2>&1 || status=$?
  umount -R "$root/dev" 2>/dev/null || true
  umount "$root/proc" "$root/sys" 2>/dev/null || true
  echo "== $suite: exit $status, $(( $(date +%s) - t0 )) s in all" | tee -a "$log"
  [ $status -eq 0 ] || { echo "aarch64-check: $suite failed, see $log" >&2; exit 1; }
done
