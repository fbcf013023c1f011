//! Image `views-m4`: model `small` over three yaw views (`Model::describe_views`) on QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("views-m4 is built for thumbv7em-none-eabihf (see run.sh)");

bpt_firmware::model_image!("views-m4", small_views);
