#!/bin/sh
# PID 1 of the User-Mode Linux guest that scripts/uml/run.sh boots.
#
# The guest's root is the host's / (hostfs, read-only). This script gives it the
# writable places a test run needs, loads the kernel modules the lab uses (the guest
# kernel has sch_netem as a module; the host kernel has none), runs the job that run.sh
# put on the kernel command line, writes its exit status into the checkout (UML's own
# exit status is always 0) and powers off.
#
# Kernel command-line parameters it reads (the kernel hands unknown ones to init as
# environment variables): nmpc_checkout, nmpc_job (base64 of a shell command line),
# nmpc_rc (file for the exit status), nmpc_modules (comma-separated module names).

export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export HOME=/root LANG=C.UTF-8
bb=/bin/busybox

finish() {
    echo "$1" > "$nmpc_rc"
    sync
    $bb poweroff -f
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mountpoint -q /dev || mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/pts /dev/shm
mount -t devpts devpts /dev/pts
mount -t tmpfs tmpfs /dev/shm
mount -t tmpfs tmpfs /tmp
mount -t tmpfs tmpfs /run
# HOME is read-only here: without a writable cache, matplotlib and fontconfig rebuild
# theirs in every process that plots (seconds each on the guest's one slow CPU).
export XDG_CACHE_HOME=/tmp/cache MPLCONFIGDIR=/tmp/matplotlib
mkdir -p "$XDG_CACHE_HOME" "$MPLCONFIGDIR"
mount -t hostfs -o "$nmpc_checkout" none "$nmpc_checkout" || {
    echo "uml guest: cannot mount $nmpc_checkout read-write" >&2
    finish 125
}

# Each module after the ones it depends on, as modules.dep lists them (a module's line
# names every module it needs, the one to load first last).
moddir=/usr/lib/uml/modules/$(uname -r)
loaded=" "
load() {
    case "$loaded" in *" $1 "*) return 0 ;; esac
    line=$(grep -E "(^|/)$1\.ko:" "$moddir/modules.dep") || {
        grep -qE "(^|/)$1\.ko\$" "$moddir/modules.builtin" 2>/dev/null && return 0
        echo "uml guest: no module $1 in $moddir" >&2
        return 1
    }
    path=${line%%:*}
    deps=${line#*:}
    rev=""
    for d in $deps; do rev="$d $rev"; done
    for d in $rev; do
        name=$(basename "$d" .ko)
        case "$loaded" in *" $name "*) continue ;; esac
        $bb insmod "$moddir/$d" || return 1
        loaded="$loaded$name "
    done
    $bb insmod "$moddir/$path" || return 1
    loaded="$loaded$1 "
}
for m in $(echo "$nmpc_modules" | tr ',' ' '); do
    load "$m" || finish 125
done

ip link set lo up
cd "$nmpc_checkout" || finish 125
job=$(echo "$nmpc_job" | $bb base64 -d)
echo "uml guest: $(uname -r), modules: $nmpc_modules"
echo "uml guest: running: $job"
/bin/bash -c "$job" </dev/null
finish $?
