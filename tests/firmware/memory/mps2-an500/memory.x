/* QEMU mps2-an500 (Cortex-M7), checked with `info mtree`:
 *   0x0000_0000 4 MiB ZBT SSRAM1 (code; mirrored at 0x0040_0000)
 *   0x0100_0000 block RAM: not modelled (reserved I/O, unlike AN385/AN386)
 *   0x2000_0000 4 MiB ZBT SSRAM2&3 (data; mirrored at 0x2040_0000)
 *   0x2100_0000 reserved (AN385/AN386 have PSRAM here)
 *   0x6000_0000 16 MiB PSRAM
 * Images use SSRAM1 as flash and SSRAM2&3 as RAM; neither block RAM nor
 * PSRAM is used, so the same regions as the other boards apply. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
