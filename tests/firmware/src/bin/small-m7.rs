//! Image `small-m7`: model `small` on QEMU mps2-an500 (Cortex-M7).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("small-m7 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::gen::small as model;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    bpt_firmware::run(bpt_firmware::Image {
        name: "small-m7",
        blob: model::BLOB,
        clouds: &model::CLOUDS,
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    })
}
