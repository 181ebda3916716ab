#!/usr/bin/env bash
# The Cortex-M7 firmware under QEMU mps2-an500: scripts/qemu-cortex-m.sh
# --cpu cortex-m7 (its header says what is printed and checked).
exec bash "$(dirname "$0")/qemu-cortex-m.sh" --cpu cortex-m7 "$@"
