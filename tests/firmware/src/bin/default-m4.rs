//! Image `default-m4`: model `default` on QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("default-m4 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::gen::default as model;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    bpt_firmware::run(bpt_firmware::Image {
        name: "default-m4",
        blob: model::BLOB,
        clouds: &model::CLOUDS,
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    })
}
