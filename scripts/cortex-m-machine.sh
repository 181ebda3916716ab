# Sourced by scripts/qemu-cortex-m.sh and scripts/profile-cortex-m.sh: the
# Rust target and the QEMU machine of a Cortex-M CPU, as TARGET and MACHINE
# (returns 1 for a CPU the firmware is not built for).
cortex_m_machine() {
  case "$1" in
    cortex-m7) TARGET=thumbv7em-none-eabihf MACHINE=mps2-an500 ;;
    cortex-m33) TARGET=thumbv8m.main-none-eabihf MACHINE=mps2-an505 ;;
    *) return 1 ;;
  esac
}
