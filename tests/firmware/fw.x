/* Figures from the final layout, read by the image (src/hw.rs). Passed after
 * cortex-m-rt's link.x, so the sections named here exist. */
_fw_flash_start = ORIGIN(FLASH);
_fw_text_bytes = ABSOLUTE(SIZEOF(.vector_table) + SIZEOF(.text));
_fw_rodata_bytes = ABSOLUTE(SIZEOF(.rodata));
/* Everything loaded into flash: vectors, code, rodata, .data's initial values. */
_fw_flash_end = LOADADDR(.data) + SIZEOF(.data);
_fw_ram_static_bytes = ABSOLUTE(_stack_end - ORIGIN(RAM));
