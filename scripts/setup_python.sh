#!/usr/bin/env bash
# Sets up the two Python environments used around the Rust maniflow server.
#
#   .venv-metaworld : MetaWorld v3 + MuJoCo + zarr + the `maniflow_envs` package (python/, editable)
#                     -> demo generation, evaluation client, fake server, tests.
#   .venv-openpi    : openpi-client 0.1.2 (pins numpy<2) -> ONLY for the wire compatibility tests.
#   .venv-lerobot   : lerobot 0.4.4 (torch, ~8 GB) -> ONLY the peer of maniflow's LeRobot reader in
#                     the dataset tests (python/tests/test_lerobot.py).
#
# maniflow decodes LeRobot's camera videos (AV1, H.264) with the ffmpeg program: Debian's is
# installed with apt-get when it is missing and we are root.
#
# Idempotent: a venv is created only if missing; packages are (re)installed only when the pinned
# requirement files changed (a stamp file in each venv records their hash). Nothing is set
# globally; the only system change is `apt-get install libosmesa6`, and only if EGL rendering does
# not work and we are root.
#
# Rendering backend: MuJoCo offscreen rendering is probed with MUJOCO_GL=egl first, then
# MUJOCO_GL=osmesa (installing libosmesa6 via apt if needed and possible). The backend that works
# is written to .venv-metaworld/maniflow_mujoco_gl; maniflow_envs reads it when MUJOCO_GL is not
# set in the environment (an explicit MUJOCO_GL always wins).
#
# Usage: scripts/setup_python.sh [--force]     (--force reinstalls the pinned packages)
# Env:   PYTHON=python3.11 to choose the interpreter (default: python3).
#        MANIFLOW_MUJOCO_GL=egl|osmesa to force a backend instead of probing (egl first).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python3}"
FORCE=0
[[ "${1:-}" == "--force" ]] && FORCE=1

MW_VENV="$ROOT/.venv-metaworld"
OP_VENV="$ROOT/.venv-openpi"
MW_REQ="$ROOT/python/requirements-metaworld.txt"
OP_REQ="$ROOT/python/requirements-openpi.txt"
LR_VENV="$ROOT/.venv-lerobot"
LR_REQ="$ROOT/python/requirements-lerobot.txt"

log() { echo "[setup_python] $*"; }
die() { echo "[setup_python] ERROR: $*" >&2; exit 1; }

command -v "$PY" >/dev/null 2>&1 || die "interpreter '$PY' not found (set PYTHON=...)"
"$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' \
  || die "$PY is $("$PY" -V 2>&1); need Python >= 3.10 (3.11 is what was tested)"
"$PY" -c 'import venv, ensurepip' 2>/dev/null \
  || die "$PY lacks venv/ensurepip (Debian: apt-get install python3-venv)"
[[ -f "$MW_REQ" && -f "$OP_REQ" && -f "$LR_REQ" ]] || die "requirement files missing under $ROOT/python"

make_venv() {  # $1 = venv dir
  local v="$1"
  if [[ -x "$v/bin/python" ]] && "$v/bin/python" -c 'import sys' 2>/dev/null; then
    log "venv exists: $v"
  else
    [[ -e "$v" ]] && { log "venv broken, recreating: $v"; rm -rf "$v"; }
    log "creating venv: $v ($("$PY" -V 2>&1))"
    "$PY" -m venv "$v" || die "python -m venv $v failed"
  fi
}

apt_install() {  # $1 = Debian package, $2 = what it is for; needs root and apt-get
  if [[ "$(id -u)" == "0" ]] && command -v apt-get >/dev/null; then
    log "installing $1 via apt-get (root): $2"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$1") \
      || die "apt-get install $1 failed"
  else
    die "$1 is missing and cannot be installed with apt-get (not root); it is needed for $2"
  fi
}

stamp_of() { cat "$@" | sha256sum | cut -d' ' -f1; }

install_reqs() {  # $1 venv, $2 stamp hash, rest: pip install args
  local v="$1" h="$2"; shift 2
  local stamp="$v/.maniflow_stamp"
  if [[ $FORCE -eq 0 && -f "$stamp" && "$(cat "$stamp")" == "$h" ]]; then
    log "pinned packages already installed in $(basename "$v") (stamp matches)"
    return 0
  fi
  log "installing into $(basename "$v"): $*"
  "$v/bin/python" -m pip install --disable-pip-version-check -q "$@" \
    || die "pip install failed in $v (network to PyPI needed)"
  echo "$h" > "$stamp"
}

# ---------------------------------------------------------------- .venv-metaworld
make_venv "$MW_VENV"
MW_HASH="$(stamp_of "$MW_REQ" "$ROOT/python/pyproject.toml")"
if [[ $FORCE -eq 1 || ! -f "$MW_VENV/.maniflow_stamp" || "$(cat "$MW_VENV/.maniflow_stamp")" != "$MW_HASH" ]]; then
  install_reqs "$MW_VENV" "$MW_HASH-reqs" -r "$MW_REQ"
  log "installing maniflow_envs (editable, --no-deps) from $ROOT/python"
  "$MW_VENV/bin/python" -m pip install --disable-pip-version-check -q --no-deps -e "$ROOT/python" \
    || die "pip install -e python/ failed"
  echo "$MW_HASH" > "$MW_VENV/.maniflow_stamp"
else
  log "pinned packages already installed in .venv-metaworld (stamp matches)"
fi
"$MW_VENV/bin/python" -m pip check --disable-pip-version-check >/dev/null \
  || die "pip check reports broken requirements in .venv-metaworld (rerun with --force)"
"$MW_VENV/bin/python" - <<'EOF' || die "import check failed in .venv-metaworld"
import importlib
for m in ("metaworld", "mujoco", "gymnasium", "numpy", "zarr", "numcodecs", "msgpack", "websockets", "maniflow_envs"):
    importlib.import_module(m)
EOF

# ---------------------------------------------------------------- rendering backend
probe_gl() {  # $1 = backend; succeeds if a 16x16 depth + rgb render works
  MUJOCO_GL="$1" PYOPENGL_PLATFORM="$1" timeout 120 "$MW_VENV/bin/python" - <<'EOF' >/dev/null 2>&1
import mujoco, numpy as np
m = mujoco.MjModel.from_xml_string(
    '<mujoco><worldbody><light pos="0 0 3"/><geom type="box" size=".1 .1 .1"/>'
    '<camera name="c" pos="0 0 1"/></worldbody></mujoco>')
d = mujoco.MjData(m); mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 16, 16)
r.update_scene(d, camera="c"); rgb = r.render()
r.enable_depth_rendering(); r.update_scene(d, camera="c"); dep = r.render()
r.close()
assert rgb.shape == (16, 16, 3) and dep.shape == (16, 16)
assert abs(float(dep[8, 8]) - 0.9) < 1e-3, dep[8, 8]   # box top at z=0.1, camera at z=1
EOF
}

GL=""
FORCED_GL="${MANIFLOW_MUJOCO_GL:-}"
if [[ -n "$FORCED_GL" && "$FORCED_GL" != egl && "$FORCED_GL" != osmesa ]]; then
  die "MANIFLOW_MUJOCO_GL must be egl or osmesa (got '$FORCED_GL')"
fi
if [[ "$FORCED_GL" != osmesa ]] && probe_gl egl; then
  GL=egl
  log "MuJoCo offscreen rendering: EGL works -> MUJOCO_GL=egl"
else
  [[ "$FORCED_GL" == egl ]] && die "MANIFLOW_MUJOCO_GL=egl but EGL rendering does not work"
  [[ "$FORCED_GL" == osmesa ]] && log "MANIFLOW_MUJOCO_GL=osmesa: skipping the EGL probe" \
    || log "EGL rendering does not work here; trying OSMesa"
  if ! probe_gl osmesa; then
    if ! ldconfig -p 2>/dev/null | grep libOSMesa >/dev/null; then
      apt_install libosmesa6 "MuJoCo rendering (neither EGL nor OSMesa works)"
    fi
    probe_gl osmesa || die "neither MUJOCO_GL=egl nor MUJOCO_GL=osmesa can render"
  fi
  GL=osmesa
  log "MuJoCo offscreen rendering: MUJOCO_GL=osmesa"
fi
echo "$GL" > "$MW_VENV/maniflow_mujoco_gl"

# ---------------------------------------------------------------- .venv-openpi
make_venv "$OP_VENV"
install_reqs "$OP_VENV" "$(stamp_of "$OP_REQ")" -r "$OP_REQ"
"$OP_VENV/bin/python" -c 'import openpi_client.msgpack_numpy, openpi_client.websocket_client_policy' \
  || die "openpi_client import failed in .venv-openpi"

# ---------------------------------------------------------------- .venv-lerobot
make_venv "$LR_VENV"
install_reqs "$LR_VENV" "$(stamp_of "$LR_REQ")" -r "$LR_REQ"
"$LR_VENV/bin/python" -c 'from lerobot.datasets.lerobot_dataset import LeRobotDataset' \
  || die "lerobot import failed in .venv-lerobot"

# ---------------------------------------------------------------- ffmpeg (LeRobot videos)
command -v ffmpeg >/dev/null || apt_install ffmpeg "decoding and encoding LeRobot camera videos"
ffmpeg -hide_banner -decoders 2>/dev/null | grep libdav1d >/dev/null \
  || die "this ffmpeg cannot decode AV1 (no libdav1d), LeRobot 0.4's default camera codec"

# ---------------------------------------------------------------- summary
log "done."
log "  .venv-metaworld: $("$MW_VENV/bin/python" -c 'import metaworld, mujoco, numpy, zarr, numcodecs, msgpack, websockets, gymnasium
from importlib.metadata import version as v
print(" ".join(f"{p}=={v(p)}" for p in ("metaworld","mujoco","gymnasium","numpy","zarr","numcodecs","msgpack","websockets")))')"
log "  .venv-openpi:    $("$OP_VENV/bin/python" -c 'from importlib.metadata import version as v
print(" ".join(f"{p}=={v(p)}" for p in ("openpi-client","numpy","msgpack","websockets")))')"
log "  .venv-lerobot:   $("$LR_VENV/bin/python" -c 'from importlib.metadata import version as v
print(" ".join(f"{p}=={v(p)}" for p in ("lerobot","torch","av","pyarrow","numpy")))')"
log "  ffmpeg: $(ffmpeg -hide_banner -version | head -1)"
log "  rendering backend: MUJOCO_GL=$GL (recorded in .venv-metaworld/maniflow_mujoco_gl)"
log "  run: .venv-metaworld/bin/python -m maniflow_envs.demos --help ; scripts/test_python.sh"
