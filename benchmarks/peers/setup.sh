#!/usr/bin/env bash
# Install the peer renderers, one virtual environment each, under benchmarks/.peers/ (git-ignored).
#
#   bash benchmarks/peers/setup.sh [PEER ...]    PEER in: jaxrenderer deodr mitsuba moderngl (default: all)
#
# Idempotent: a peer whose environment was installed (marker file .ok-<pins>) is skipped.
# A peer that fails to install is recorded in benchmarks/.peers/<peer>.error (with the log
# tail) and the script goes on with the next one; it always exits 0, run_all.py reads the
# markers. System libraries (Debian) are installed with apt-get when missing (needs root).
# PyTorch3D is probed once (pip download --no-deps pytorch3d); the answer goes to
# benchmarks/.peers/pytorch3d.txt.
set -u
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)/.peers"
PY="${PEERS_PYTHON:-python3}"
mkdir -p "$ROOT"

declare -A PINS APT CHECK
PINS[jaxrenderer]="jaxrenderer==0.3.2 jax[cpu]==0.4.38 numpy<2.3"
PINS[deodr]="deodr==0.2.3 numpy>=2 typing_extensions trimesh"  # deodr imports both without declaring them
PINS[mitsuba]="mitsuba==3.9.1 numpy"
PINS[moderngl]="moderngl==5.13.0 numpy"
APT[mitsuba]="libllvm19"
APT[moderngl]="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
# jaxrenderer 0.3.2 calls jax.config.update("jax_array", True), an option jax 0.4.38 no longer has:
# the runner (and this check) ignore that one call before importing it.
CHECK[jaxrenderer]="import warnings; warnings.simplefilter('ignore'); import jax; u = jax.config.update; jax.config.update = lambda k, v: None if k == 'jax_array' else u(k, v); import renderer; print('jax', jax.__version__)"
CHECK[deodr]="import deodr, numpy; print('deodr', deodr.__version__ if hasattr(deodr, '__version__') else '?', 'numpy', numpy.__version__)"
CHECK[mitsuba]="import mitsuba as mi, drjit as dr; mi.set_variant('llvm_ad_rgb'); print('mitsuba', mi.__version__, 'drjit', dr.__version__)"
CHECK[moderngl]="import moderngl; ctx = moderngl.create_context(standalone=True, backend='egl'); print('moderngl', moderngl.__version__, ctx.info['GL_RENDERER'])"
export DRJIT_LIBLLVM_PATH="${DRJIT_LIBLLVM_PATH:-/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1}"

apt_install() {  # install the Debian packages that are missing
    local missing=()
    for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
    [ ${#missing[@]} -eq 0 ] && return 0
    command -v apt-get >/dev/null || { echo "apt-get not found; install ${missing[*]} by hand"; return 1; }
    # refresh the package lists unless they are less than a day old
    [ -n "$(find /var/lib/apt/lists -maxdepth 1 -name '*Packages*' -mmin -1440 2>/dev/null | head -n 1)" ] \
        || apt-get update -qq || return 1
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
}

install_peer() {
    local peer="$1" env="$ROOT/$1" log="$ROOT/$1.log"
    local key; key="$(echo "${PINS[$peer]} ${APT[$peer]:-}" | md5sum | cut -c1-10)"
    if [ -f "$env/.ok-$key" ]; then echo "[$peer] installed (skip)"; return 0; fi
    echo "[$peer] installing: ${PINS[$peer]} ${APT[$peer]:+(apt: ${APT[$peer]})}"
    rm -f "$ROOT/$peer.error" "$env"/.ok-*
    (
        set -e
        [ -z "${APT[$peer]:-}" ] || apt_install ${APT[$peer]}
        [ -x "$env/bin/python" ] || "$PY" -m venv "$env"
        "$env/bin/python" -m pip install -q --upgrade pip
        # shellcheck disable=SC2086
        "$env/bin/python" -m pip install -q ${PINS[$peer]}
        "$env/bin/python" -c "${CHECK[$peer]}"
    ) >"$log" 2>&1
    if [ $? -eq 0 ]; then
        touch "$env/.ok-$key"; echo "[$peer] ok: $(tail -n 1 "$log")"
    else
        tail -n 20 "$log" >"$ROOT/$peer.error"; echo "[$peer] FAILED (see $ROOT/$peer.error):"; tail -n 3 "$log"
    fi
}

probe_pytorch3d() {
    [ -f "$ROOT/pytorch3d.txt" ] && return 0
    local tmp; tmp="$(mktemp -d)"
    if (cd "$tmp" && "$PY" -m pip download -q --no-deps pytorch3d) >"$tmp/log" 2>&1; then
        echo "downloadable: $(ls "$tmp" | grep -v '^log$' | head -n 1)" >"$ROOT/pytorch3d.txt"
    else
        echo "not installable from the registries: $(grep -m1 ERROR "$tmp/log")" >"$ROOT/pytorch3d.txt"
    fi
    rm -rf "$tmp"
    echo "[pytorch3d] $(cat "$ROOT/pytorch3d.txt")"
}

PEERS=("$@"); [ ${#PEERS[@]} -eq 0 ] && PEERS=(jaxrenderer deodr mitsuba moderngl)
for p in "${PEERS[@]}"; do
    if [ -z "${PINS[$p]:-}" ]; then echo "unknown peer $p (choose from ${!PINS[*]})"; continue; fi
    ( install_peer "$p" )
done
probe_pytorch3d
exit 0
