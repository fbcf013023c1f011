//! Image `small-m0`: model `small` on QEMU mps2-an385 (ARMv6-M code on its Cortex-M3).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v6m"))]
compile_error!("small-m0 is built for thumbv6m-none-eabi (see run.sh)");

bpt_firmware::model_image!("small-m0", small);
