#!/usr/bin/env bash
# Installs what a fresh Debian machine lacks for defgrasp, idempotently; a second run only checks
# and returns in seconds.
#   - Debian packages the build needs (pkg-config, g++, fontconfig/freetype headers for plot text);
#   - a Python virtual environment with torch==2.13.0 (the libtorch tch 0.26 expects) and numpy,
#     at $VENV (default ~/.cache/defgrasp/venv, beside the build cache, shared by clones on this
#     machine), linked from the project as .venv;
#   - the readers the end-to-end tests open the outputs with, as users do: polars, pyarrow,
#     duckdb and meshio (pinned below) in the same environment;
#   - the project's `target` link to the build cache ($CARGO_TARGET_DIR).
set -euo pipefail

TORCH_VERSION=2.13.0
VENV=${VENV:?VENV must be set (the Makefile sets it)}
CARGO_TARGET_DIR=${CARGO_TARGET_DIR:?CARGO_TARGET_DIR must be set (the Makefile sets it)}
here=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

say() { echo "setup: $*" >&2; }

# 1. Debian packages.
need=()
for p in pkg-config g++ libfontconfig1-dev libfreetype-dev fonts-dejavu-core; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  say "installing Debian packages: ${need[*]}"
  sudo_cmd=""
  [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${need[@]}"
fi

# 2. Python environment with torch.
py=${PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ]; then
  say "creating virtual environment at $VENV"
  mkdir -p "$(dirname "$VENV")"
  "$py" -m venv "$VENV"
fi
READERS=(polars==2.2.0 pyarrow==26.0.1 duckdb==2.0.1 meshio==5.3.5)
# installed versions, one Python start for all: "name version" lines ("-" when missing)
version() {
  sed -n "s/^$1 //p" <<<"$installed"
}
list_installed() {
  installed=$("$VENV/bin/python" - torch numpy "${READERS[@]%%==*}" <<'PY' 2>/dev/null || true
import importlib.metadata as m, sys
for p in sys.argv[1:]:
    try:
        print(p, m.version(p))
    except m.PackageNotFoundError:
        print(p, "-")
PY
)
}
list_installed
if [ "$(version torch)" != "$TORCH_VERSION" ] || [ "$(version numpy)" = "-" ] || [ -z "$(version numpy)" ]; then
  say "installing torch==$TORCH_VERSION and numpy into $VENV (about 5 GB with the CUDA runtime wheels)"
  "$VENV/bin/pip" install --quiet "torch==$TORCH_VERSION" numpy
fi

# 3. The readers users open the outputs with (tests/python/read_outputs.py checks them).
missing=()
for r in "${READERS[@]}"; do
  [ "$(version "${r%%==*}")" = "${r##*==}" ] || missing+=("$r")
done
if [ ${#missing[@]} -gt 0 ]; then
  say "installing ${missing[*]} into $VENV"
  "$VENV/bin/pip" install --quiet "${missing[@]}"
fi

# 4. Links from the project to the environment and the build cache.
link() { # link NAME DEST: make NAME a symlink to DEST unless NAME is a real directory
  local name=$1 dest=$2
  if [ -L "$here/$name" ] || [ ! -e "$here/$name" ]; then
    [ "$(readlink "$here/$name" 2>/dev/null)" = "$dest" ] || ln -sfn "$dest" "$here/$name"
  fi
}
mkdir -p "$CARGO_TARGET_DIR"
link .venv "$VENV"
link target "$CARGO_TARGET_DIR"
say "ok (torch $TORCH_VERSION and the readers ${READERS[*]} in $VENV, build cache $CARGO_TARGET_DIR)"
