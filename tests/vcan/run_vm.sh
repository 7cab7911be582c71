#!/usr/bin/env bash
# Run tests/vcan against real SocketCAN inside a qemu VM (virtme-ng, Debian's kernel).
#
# Why: the host kernel has no CAN, Debian's kernel ships vcan.ko; virtme-ng boots it over the
# host's own file system (read-only; .vcan-out/ is shared read-write for results).
#
# Usage: tests/vcan/run_vm.sh [pytest args...]     e.g. tests/vcan/run_vm.sh -k filters -x
#        tests/vcan/run_vm.sh --python ARGS...      runs the venv's python ARGS in the guest
#                                                   instead (e.g. -m hil_bridge.bench_heartbeat)
# Exit status: pytest's, from inside the guest; 2 when prerequisites are missing; 124 when the
# VM does not boot or the run exceeds its time limit; 3 when the guest ends without a result.
#
# Environment (all optional):
#   VCAN_OUT            results folder (default <repo>/.vcan-out): junit.xml, pytest.log, pytest.rc
#   VCAN_TIMEOUT        seconds for the whole VM run (default 3600: a last resort)
#   VCAN_IDLE_TIMEOUT   seconds the tests may print nothing before the VM is stopped (default 900)
#   VCAN_BOOT_TIMEOUT   seconds until the guest must have started its script (default 180)
#   VCAN_KERNEL         kernel image to boot (default: that of the installed linux-image-<arch>)
#   VCAN_CPUS, VCAN_MEMORY   guest size (default 2, 2G)
# Internal: run with --in-guest by the VM itself.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo_root="$(cd "$here/../.." && pwd)"
venv_bin="$repo_root/.venv/bin"

say() { echo "run_vm.sh: $*" >&2; }

# --- inside the guest ---------------------------------------------------------------------------
if [[ "${1:-}" == --in-guest ]]; then
    out_dir="$2"
    shift 2
    echo "$(date +%s.%N)" >"$out_dir/booted"
    guest_fail() { echo "$*" | tee "$out_dir/guest-error" >&2; exit 3; }
    modprobe vcan || guest_fail "modprobe vcan failed in the guest ($(uname -r))"
    if ! ip link show vcan0 >/dev/null 2>&1; then
        ip link add dev vcan0 type vcan || guest_fail "ip link add dev vcan0 type vcan failed"
    fi
    ip link set up vcan0 || guest_fail "ip link set up vcan0 failed"
    cd "$repo_root"
    # No test here touches MDF 4: keep python-can from importing asammdf in every guest Python
    export PYTHONPATH="$here/without_asammdf${PYTHONPATH:+:$PYTHONPATH}"
    # When Python was launched: tests/vcan/guest_timing.py derives start-up limits from it.
    VCAN_PYTHON_LAUNCHED="$(date +%s.%N)"
    export VCAN_PYTHON_LAUNCHED
    if [[ "${1:-}" == --python ]]; then
        # A script instead of the tests (e.g. a benchmark): run_vm.sh --python -m MODULE ARGS
        shift
        set +e
        PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 "$venv_bin/python" "$@" 2>&1 \
            | tee "$out_dir/pytest.log"
        status=${PIPESTATUS[0]}
        set -e
        echo "$status" >"$out_dir/pytest.rc"
        exit "$status"
    fi
    # The guest's root is the host's, read-only: no caches, no bytecode. VCAN_REQUIRED makes the
    # conftest fail (not skip) if SocketCAN is not usable, so a broken VM cannot pass silently.
    # Hypothesis's plugin alone costs ~10 s of start-up in the emulated guest; VM tests do
    # without it.
    set +e
    VCAN_REQUIRED=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
        "$venv_bin/python" -m pytest -p no:cacheprovider -p no:hypothesispytest \
        -o console_output_style=classic \
        --junitxml="$out_dir/junit.xml" "$here" "$@" 2>&1 | tee "$out_dir/pytest.log"
    status=${PIPESTATUS[0]}
    set -e
    echo "$status" >"$out_dir/pytest.rc"
    exit "$status"
fi

# --- on the host: prerequisites -------------------------------------------------------------------
missing_hint="install them with: sudo bash tests/vcan/install_deps.sh   (or: make vcan-deps)"
problems=()

case "$(uname -m)" in
    x86_64) kernel_package=linux-image-amd64; qemu_binary=qemu-system-x86_64 ;;
    aarch64) kernel_package=linux-image-arm64; qemu_binary=qemu-system-aarch64 ;;
    *) say "unsupported machine '$(uname -m)': only x86_64 and aarch64 are provided for"; exit 2 ;;
esac

# The kernel that the metapackage currently depends on; else the newest one that ships vcan.ko.
pick_kernel() {
    local depends version image
    depends="$(dpkg-query -W -f='${Depends}' "$kernel_package" 2>/dev/null || true)"
    version="$(grep -oE 'linux-image-[^ ,]+' <<<"$depends" | head -n1 | sed 's/^linux-image-//')"
    if [[ -n "$version" && -e "/boot/vmlinuz-$version" ]]; then
        echo "/boot/vmlinuz-$version"
        return
    fi
    for image in $(ls /boot/vmlinuz-* 2>/dev/null | sort -rV); do
        version="${image#/boot/vmlinuz-}"
        if compgen -G "/lib/modules/$version/kernel/drivers/net/can/vcan.ko*" >/dev/null; then
            echo "$image"
            return
        fi
    done
}

kernel="${VCAN_KERNEL:-$(pick_kernel)}"
if [[ -z "$kernel" ]]; then
    problems+=("no kernel with vcan.ko in /boot (package $kernel_package)")
elif [[ ! -e "$kernel" ]]; then
    problems+=("kernel $kernel does not exist")
elif [[ ! -r "$kernel" ]]; then
    problems+=("kernel $kernel is not readable (run as root)")
else
    kernel_version="${kernel##*/vmlinuz-}"
    compgen -G "/lib/modules/$kernel_version/kernel/drivers/net/can/vcan.ko*" >/dev/null \
        || problems+=("kernel $kernel has no vcan.ko under /lib/modules/$kernel_version")
fi
command -v "$qemu_binary" >/dev/null || problems+=("$qemu_binary not found (qemu)")
[[ -x "$venv_bin/vng" ]] || problems+=("virtme-ng (vng) not in $venv_bin")
# virtme-ng needs a static busybox for the initramfs that loads 9p from Debian's modules.
is_static_busybox() {
    local busybox linkage
    busybox="$(command -v busybox)" || return 1
    linkage="$(LC_ALL=C ldd "$busybox" 2>&1 || true)"
    [[ "$linkage" == *"not a dynamic executable"* ]]
}
is_static_busybox || problems+=("no statically linked busybox (package busybox-static)")
command -v candump >/dev/null && command -v cansend >/dev/null || problems+=("can-utils not found")
[[ -x "$venv_bin/python" ]] || problems+=("no project venv at $venv_bin (run make setup)")

if ((${#problems[@]})); then
    say "cannot run the SocketCAN VM tests; missing prerequisites:"
    for problem in "${problems[@]}"; do say "  - $problem"; done
    say "$missing_hint"
    exit 2
fi

# --- on the host: boot, watch, collect ------------------------------------------------------------
results_dir="${VCAN_OUT:-$repo_root/.vcan-out}"
mkdir -p "$results_dir"
results_dir="$(cd "$results_dir" && pwd)"
rm -f "$results_dir"/{booted,guest-error,pytest.rc,junit.xml,pytest.log}

# virtme-ng passes --rwdir to the guest unquoted, on the kernel command line: a path with spaces
# or other specials breaks the boot. Such a results folder is staged in a plain one and copied.
out_dir="$results_dir"
if [[ ! "$results_dir" =~ ^[A-Za-z0-9_./+-]+$ ]]; then
    out_dir="$(mktemp -d /var/tmp/hil-vcan-out.XXXXXX)"
fi

# On any exit (also Ctrl-C or CI's SIGTERM) stop the VM, which `timeout` keeps in a process
# group of its own, and hand back staged results.
vm_pid=""
cleanup() {
    if [[ -n "$vm_pid" ]] && kill -0 "$vm_pid" 2>/dev/null; then
        kill -TERM "$vm_pid" 2>/dev/null || true
        wait "$vm_pid" 2>/dev/null || true
    fi
    if [[ "$out_dir" != "$results_dir" ]]; then
        cp -p "$out_dir"/* "$results_dir"/ 2>/dev/null || true
        rm -rf "$out_dir"
    fi
}
trap cleanup EXIT
trap 'say "interrupted; stopping the VM"; exit 130' INT
trap 'say "terminated; stopping the VM"; exit 143' TERM

# Hang guards, not estimates of the run's length: that length depends on what else loads the
# host (130 s idle, 427 s and more loaded). A hung run is caught by its silence: no new line in
# the guest's log for VCAN_IDLE_TIMEOUT (the slowest single step, a child Python's start-up plus
# a lap in a loaded guest, takes a few minutes); VCAN_TIMEOUT only bounds the whole.
total_timeout="${VCAN_TIMEOUT:-3600}"
idle_timeout="${VCAN_IDLE_TIMEOUT:-900}"
boot_timeout="${VCAN_BOOT_TIMEOUT:-180}"

# The exec line is run by the guest's /bin/sh: single-quote every word so any path works.
sh_quote() { local word="${1//\'/\'\\\'\'}"; printf "'%s' " "$word"; }
guest_command=""
for word in bash "$here/run_vm.sh" --in-guest "$out_dir" "$@"; do
    guest_command+="$(sh_quote "$word")"
done

# vng finds virtme-run and friends on PATH.
export PATH="$venv_bin:$PATH"
say "booting $kernel (software emulation; boot takes 15-45 s, limit ${boot_timeout} s; silence limit ${idle_timeout} s, total ${total_timeout} s)"
started=$SECONDS

# stdin is /dev/null on purpose: CI has none, and qemu must never wait on or grab a terminal.
# The guest's console goes through a pipe of its own (cat): qemu reopens or alters its stdout
# (a redirected log file got overwritten from the start, interleaved with this script's lines).
# KVM is disabled: on these machines qemu aborts under KVM ("failed to set MSR 0x10a") or the
# guest hangs at boot. virtiofsd does not start here, hence 9p.
timeout --kill-after=20 "$total_timeout" \
    vng --run "$kernel" --disable-kvm --force-9p \
    --memory "${VCAN_MEMORY:-2G}" --cpus "${VCAN_CPUS:-2}" \
    --rwdir "$out_dir" --cwd / \
    --exec "$guest_command" </dev/null > >(cat) 2>&1 &
vm_pid=$!

boot_reported=0
log_size=0
last_output=$SECONDS
while kill -0 "$vm_pid" 2>/dev/null; do
    if ((!boot_reported)) && [[ -e "$out_dir/booted" ]]; then
        say "guest up after $((SECONDS - started)) s"
        boot_reported=1
        last_output=$SECONDS
    fi
    if ((!boot_reported && SECONDS - started > boot_timeout)); then
        say "the VM did not boot within ${boot_timeout} s; stopping it"
        exit 124
    fi
    if ((boot_reported)); then
        size="$(stat -c %s "$out_dir/pytest.log" 2>/dev/null || echo 0)"
        if ((size != log_size)); then
            log_size=$size
            last_output=$SECONDS
        elif ((SECONDS - last_output > idle_timeout)); then
            say "the guest printed nothing for ${idle_timeout} s; stopping the VM (log: $results_dir/pytest.log)"
            exit 124
        fi
    fi
    sleep 1
done
set +e
wait "$vm_pid"
vm_status=$?
set -e

elapsed=$((SECONDS - started))
if [[ -e "$out_dir/pytest.rc" ]]; then
    status="$(cat "$out_dir/pytest.rc")"
    say "pytest in the VM exited $status after ${elapsed} s total (results in $results_dir)"
    exit "$status"
fi
if ((vm_status == 124 || vm_status == 137)); then
    say "the VM run exceeded ${total_timeout} s and was stopped (log so far: $results_dir/pytest.log)"
    exit 124
fi
if [[ -s "$out_dir/guest-error" ]]; then
    say "setting up SocketCAN in the guest failed: $(cat "$out_dir/guest-error")"
elif [[ ! -e "$out_dir/booted" ]]; then
    say "the VM exited ($vm_status) before the guest started its script: boot failed"
else
    say "the guest ended without a pytest result (vng exit $vm_status)"
fi
exit 3
