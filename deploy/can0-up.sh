#!/bin/sh
# can0-up.sh IFACE BITRATE: (re)configure a SocketCAN interface; idempotent.
set -eu
IF="${1:-can0}"
BR="${2:-1000000}"
ip link set "$IF" down 2>/dev/null || true
ip link set "$IF" up type can bitrate "$BR" restart-ms 100
ip link set "$IF" txqueuelen 1000
