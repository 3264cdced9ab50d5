# Source me: puts the project virtualenv on PATH and on the ament prefix path.
_fp_repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_fp_venv="${FOLDPATH_VENV:-$_fp_repo/.venv}"
export VIRTUAL_ENV="$_fp_venv"
export PATH="$_fp_venv/bin:$PATH"
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$_fp_venv:"*) ;;
    *) export AMENT_PREFIX_PATH="$_fp_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
unset _fp_repo _fp_venv
# OpenMP threads that spin while waiting starve each other on a loaded 2-core machine (torch on
# the main thread ran the small network ~6x slower); passive waiting costs little when idle.
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
