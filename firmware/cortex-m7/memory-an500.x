/* QEMU `mps2-an500` (Cortex-M7), as its memory tree shows (`info mtree`):
 *   0x00000000..0x003fffff  ZBT SSRAM1, 4 MiB: code and read-only data
 *                           (the vector table is read at 0x0; mirrored at 0x00400000)
 *   0x20000000..0x203fffff  ZBT SSRAM2&3, 4 MiB: data, .bss and the stack
 *                           (mirrored at 0x20400000)
 * QEMU loads the ELF straight into SSRAM1, so "FLASH" is RAM there; on a
 * real part it is the on-chip flash the weights are programmed into. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
