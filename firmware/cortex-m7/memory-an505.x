/* QEMU `mps2-an505` (Cortex-M33, secure state, where the core boots), as its
 * memory tree shows (`info mtree -f`, address space cpu-secure-memory-0):
 *   0x10000000..0x103fffff  ZBT SSRAM1, 4 MiB, secure alias: code and
 *                           read-only data (the secure vector table is read
 *                           at 0x10000000, the SSE-200's INITSVTOR0)
 *   0x38000000..0x383fffff  ZBT SSRAM2 and SSRAM3, 2 MiB each, secure
 *                           aliases, contiguous: data, .bss and the stack
 * As on mps2-an500, QEMU loads the ELF straight into SSRAM1. */
MEMORY
{
  FLASH : ORIGIN = 0x10000000, LENGTH = 4M
  RAM   : ORIGIN = 0x38000000, LENGTH = 4M
}
