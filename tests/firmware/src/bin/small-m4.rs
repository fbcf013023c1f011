//! Image `small-m4`: model `small` on QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("small-m4 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::gen::small as model;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    bpt_firmware::run(bpt_firmware::Image {
        name: "small-m4",
        blob: model::BLOB,
        clouds: &model::CLOUDS,
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    })
}
