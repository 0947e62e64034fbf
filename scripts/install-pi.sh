#!/bin/sh
# Install the occ-rx receiver on Raspberry Pi OS (Bookworm or Trixie, 64-bit): docs/pi.md.
#
#   sudo sh scripts/install-pi.sh [PREFIX]        (default PREFIX /opt/occ-rx)
#
# A virtual environment that sees the system's packages (picamera2 and its numpy come from apt),
# the receiver installed into it without torch, and numpy held at the version apt installed, so
# that picamera2's compiled modules keep the numpy ABI they were built for (numpy 1.24 on
# Bookworm, 2.x on Trixie).  OpenCV follows through the 'pi' extra's version markers.
set -eu
SRC=$(cd "$(dirname "$0")/.." && pwd)
PREFIX=${1:-/opt/occ-rx}

case "$(uname -m)" in
  aarch64|x86_64) ;;
  *) echo "install-pi.sh: a 64-bit OS is required (onnxruntime has no wheel for $(uname -m)); install Raspberry Pi OS 64-bit" >&2
     exit 2 ;;
esac
if ! python3 -c 'import numpy' 2>/dev/null; then
  echo "install-pi.sh: the system's numpy is missing: sudo apt install -y python3-picamera2 (or python3-numpy)" >&2
  exit 2
fi
NUMPY=$(python3 -c 'import numpy; print(numpy.__version__)')
python3 -m venv --system-site-packages "$PREFIX"
"$PREFIX/bin/pip" install -q --upgrade pip
CONSTRAINTS=$(mktemp)
echo "numpy==$NUMPY" > "$CONSTRAINTS"
"$PREFIX/bin/pip" install -q --constraint "$CONSTRAINTS" "$SRC[pi]"
rm -f "$CONSTRAINTS"
"$PREFIX/bin/python" - <<'PY'
import cv2, numpy, onnxruntime
print(f"occ-rx installed: numpy {numpy.__version__} (the system's), OpenCV {cv2.__version__}, "
      f"onnxruntime {onnxruntime.__version__}")
PY
"$PREFIX/bin/occ-rx" --version
