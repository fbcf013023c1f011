/* QEMU mps2-an386 (Cortex-M4F), checked with `info mtree`:
 *   0x0000_0000 4 MiB ZBT SSRAM1 (code; mirrored at 0x0040_0000)
 *   0x0100_0000 16 KiB block RAM (mirrored x4)
 *   0x2000_0000 4 MiB ZBT SSRAM2&3 (data; mirrored at 0x2040_0000)
 *   0x2100_0000 16 MiB PSRAM
 * Images use SSRAM1 as flash and SSRAM2&3 as RAM. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
