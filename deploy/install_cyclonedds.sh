#!/usr/bin/env bash
# Install CycloneDDS 0.10.2 (C library from Debian, Python binding built from source) into
# a venv, for the `unitree` robot backend (services/robot/unitree.py). Idempotent.
#
#   deploy/install_cyclonedds.sh [VENV]        (default: .venv; run as root for apt-get)
#
# Why the symlink prefix: the binding's build script (setup.py of cyclonedds 0.10.2) looks
# for the C library only under CYCLONEDDS_HOME/{include,lib,bin}; Debian puts it in the
# multiarch dir /usr/lib/<triplet>/, which it does not search. The prefix mirrors Debian's
# files with symlinks. At run time the extension finds libddsc through the normal loader.
# The PyPI package `unitree-sdk2` is not used (1.0.1 is broken as published); bifrost
# declares the unitree_hg types itself (services/robot/unitree_idl.py).
set -euo pipefail

VENV=${1:-.venv}
VERSION=0.10.2
PREFIX=${CYCLONEDDS_PREFIX:-/opt/cyclonedds-$VERSION}
PY="$VENV/bin/python"

if [[ ! -x "$PY" ]]; then
  echo "install_cyclonedds: no python at $PY (create the venv first: make setup)" >&2
  exit 2
fi

if "$PY" - "$VERSION" <<'PYEOF' 2>/dev/null; then
import sys
from importlib.metadata import version
import cyclonedds.domain  # noqa: F401  (loads libddsc)
sys.exit(0 if version("cyclonedds") == sys.argv[1] else 1)
PYEOF
  echo "install_cyclonedds: cyclonedds $VERSION already works in $VENV"
  exit 0
fi

# 1. The C library and headers (Debian bookworm ships 0.10.2, matching the binding).
if ! dpkg-query -W -f='${Status}' cyclonedds-dev 2>/dev/null | grep -q "install ok installed"; then
  SUDO=""; [[ $(id -u) -ne 0 ]] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends cyclonedds-dev >/dev/null
fi
deb_version=$(dpkg-query -W -f='${Version}' cyclonedds-dev)
if [[ "$deb_version" != "$VERSION"* ]]; then
  echo "install_cyclonedds: Debian's cyclonedds-dev is $deb_version, the binding needs $VERSION" >&2
  exit 3
fi

# 2. A prefix with include/, lib/, bin/ of symlinks into Debian's layout.
MULTIARCH=$(dpkg-architecture -qDEB_HOST_MULTIARCH 2>/dev/null || gcc -dumpmachine)
LIBDIR=/usr/lib/$MULTIARCH
SUDO=""; [[ -w "$(dirname "$PREFIX")" ]] || SUDO="sudo"
$SUDO mkdir -p "$PREFIX/lib" "$PREFIX/bin"
$SUDO ln -sfn /usr/include "$PREFIX/include"
for f in "$LIBDIR"/libddsc.so* "$LIBDIR"/libcycloneddsidl.so* ; do
  $SUDO ln -sfn "$f" "$PREFIX/lib/$(basename "$f")"
done
$SUDO ln -sfn "$LIBDIR/cmake" "$PREFIX/lib/cmake"
for tool in idlc ddsperf; do
  [[ -e /usr/bin/$tool ]] && $SUDO ln -sfn "/usr/bin/$tool" "$PREFIX/bin/$tool"
done

# 3. The Python binding, built against that prefix.
CYCLONEDDS_HOME="$PREFIX" "$PY" -m pip install --quiet --disable-pip-version-check --no-binary cyclonedds "cyclonedds==$VERSION"
"$PY" -c "import cyclonedds.domain, cyclonedds.idl; from importlib.metadata import version; print('install_cyclonedds: cyclonedds', version('cyclonedds'), 'ready in $VENV')"
