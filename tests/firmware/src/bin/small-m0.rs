//! Image `small-m0`: model `small` on QEMU mps2-an385 (ARMv6-M code on its Cortex-M3).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v6m"))]
compile_error!("small-m0 is built for thumbv6m-none-eabi (see run.sh)");

use bpt_firmware::gen::small as model;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    bpt_firmware::run(bpt_firmware::Image {
        name: "small-m0",
        blob: model::BLOB,
        clouds: &model::CLOUDS,
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    })
}
