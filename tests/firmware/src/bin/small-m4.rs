//! Image `small-m4`: model `small` on QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("small-m4 is built for thumbv7em-none-eabihf (see run.sh)");

bpt_firmware::model_image!("small-m4", small);
