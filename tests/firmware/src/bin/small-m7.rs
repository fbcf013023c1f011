//! Image `small-m7`: model `small` on QEMU mps2-an500 (Cortex-M7).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("small-m7 is built for thumbv7em-none-eabihf (see run.sh)");

bpt_firmware::model_image!("small-m7", small);
