#!/usr/bin/env bash
# Install what tests/vcan/run_vm.sh needs: qemu, a Debian kernel that ships vcan.ko, can-utils
# (Debian packages, as root) and virtme-ng (into the project's venv).
#
# Why a VM at all: the host kernels here are built without CAN, so real SocketCAN exists only
# inside a guest booted with Debian's own kernel (see docs/vcan.md).
#
# Idempotent: when everything is present it changes nothing and touches no network; apt-get
# update runs only when a package must be installed and apt's lists cannot provide it.
set -euo pipefail

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv_bin="${VENV_BIN:-$repo_root/.venv/bin}"

die() { echo "install_deps.sh: $*" >&2; exit 1; }

case "$(uname -m)" in
    x86_64) packages=(qemu-system-x86 linux-image-amd64 can-utils busybox-static) ;;
    aarch64) packages=(qemu-system-arm linux-image-arm64 can-utils busybox-static) ;;
    *) die "unsupported machine '$(uname -m)': only x86_64 and aarch64 are provided for" ;;
esac

# Debian packages -----------------------------------------------------------------------------
is_installed() {
    [[ "$(dpkg-query -W -f='${db:Status-Status}' "$1" 2>/dev/null)" == installed ]]
}

has_candidate() {
    local candidate
    candidate="$(apt-cache policy "$1" 2>/dev/null | awk '/Candidate:/ {print $2}')"
    [[ -n "$candidate" && "$candidate" != "(none)" ]]
}

missing=()
for package in "${packages[@]}"; do
    is_installed "$package" || missing+=("$package")
done

if ((${#missing[@]})); then
    if [[ $EUID -eq 0 ]]; then
        as_root=()
    elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
        as_root=(sudo -n)
    else
        die "missing Debian packages (${missing[*]}); run this script as root to install them"
    fi
    command -v apt-get >/dev/null || die "apt-get not found: install ${missing[*]} by hand"
    export DEBIAN_FRONTEND=noninteractive
    apt_install=("${as_root[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}")

    need_update=0
    for package in "${missing[@]}"; do
        has_candidate "$package" || need_update=1
    done
    if ((need_update)); then
        echo "install_deps.sh: apt-get update (lists lack ${missing[*]})"
        "${as_root[@]}" apt-get update -q
    fi
    echo "install_deps.sh: installing ${missing[*]}"
    if ! "${apt_install[@]}"; then
        # Stale lists point at files the mirror no longer has: refresh once and retry.
        echo "install_deps.sh: install failed; refreshing apt lists and retrying"
        "${as_root[@]}" apt-get update -q
        "${apt_install[@]}"
    fi
else
    echo "install_deps.sh: Debian packages present (${packages[*]})"
fi

# virtme-ng in the venv ------------------------------------------------------------------------
[[ -x "$venv_bin/python" ]] || die "no venv at $venv_bin: run 'make setup' first"
if vng_version="$("$venv_bin/vng" --version 2>&1)"; then
    echo "install_deps.sh: virtme-ng present (${vng_version%%$'\n'*})"
else
    echo "install_deps.sh: installing virtme-ng into $venv_bin"
    "$venv_bin/python" -m pip install -q -c "$repo_root/constraints.txt" 'virtme-ng>=1.30'
    "$venv_bin/vng" --version >/dev/null || die "virtme-ng installed but 'vng --version' fails"
fi
