# Sourced by the Makefile's recipes and usable by hand: `source env.sh`.
# Build cache and Python environment live outside the clone, shared by every clone on the machine.
export DEFGRASP_CACHE="${DEFGRASP_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/defgrasp}"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$DEFGRASP_CACHE/target}"
export VIRTUAL_ENV="${VIRTUAL_ENV:-$DEFGRASP_CACHE/venv}"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export LIBTORCH_USE_PYTORCH=1
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
