#!/bin/sh
# bus_defs: init of a User-Mode Linux guest with a vcan bus (generated from acldt_opt/bus_host/uml/init.sh;
# deleted after the run). @NAME@ placeholders are filled in, shell-quoted, by acldt_opt.bus_host.uml.script.
PATH=@SETUP_PATH@
export PATH
halt_now() {
    sync
    halt -f >/dev/null 2>&1 || poweroff -f >/dev/null 2>&1 ||
        @PYTHON@ -c 'import ctypes; ctypes.CDLL(None).reboot(0x4321FEDC)' >/dev/null 2>&1 ||
        echo o >/proc/sysrq-trigger
    while :; do sleep 60; done
}
fail() {
    echo "$1" >@FAILED@
    halt_now
}
exec >>@SETUP_LOG@ 2>&1
mount -t proc proc /proc || fail 'mounting /proc'
mount -t sysfs sysfs /sys || fail 'mounting /sys'
# /dev is the guest's own devtmpfs; only then may we add mount points under it.
devtmpfs=
while read -r fs dir _; do [ "$fs $dir" = "devtmpfs /dev" ] && devtmpfs=yes; done </proc/mounts
if [ -n "$devtmpfs" ] || mount -t devtmpfs devtmpfs /dev; then
    mkdir -p /dev/pts /dev/shm
    mount -t devpts -o ptmxmode=0666 devpts /dev/pts
    mount -t tmpfs -o mode=1777 tmpfs /dev/shm
else
    fail 'mounting the guest /dev'
fi
@TTY_SETUP@
# One modprobe (module root: a symlink farm in our folder) is much faster than six insmods.
if ! modprobe -q -d @MODROOT@ -S @KERNEL_VERSION@ -a @MODULE_NAMES@; then
@INSMODS@
fi
ip link set lo up
ip link add dev @CHANNEL@ type vcan || fail @FAIL_ADD@
ip link set up @CHANNEL@ || fail @FAIL_UP@
# every reader of the bus keeps a whole lockstep run without asking (acldt_opt/bus_host/observe.py)
echo @RCVBUF@ >/proc/sys/net/core/rmem_max && echo @RCVBUF@ >/proc/sys/net/core/rmem_default ||
    echo 'init: could not raise the default receive buffer: observers may lose frames'
# no real-time throttling inside the guest: its scheduler clock counts in ticks, so a node that wakes at
# each 10 ms deadline is booked a whole tick, the nodes "use" 950 ms a second and the kernel stops them
# for 50-70 ms (docs/timing.md, "Stalls the host did not cause"); the host still throttles the guest
echo -1 >/proc/sys/kernel/sched_rt_runtime_us ||
    echo 'init: could not turn off the guest real-time throttling: real-time runs may stall'
cd @CWD@ || fail @FAIL_CD@
@LAUNCH@
rc=$?
@DRAIN@
echo "$rc" >@STATUS@
halt_now
