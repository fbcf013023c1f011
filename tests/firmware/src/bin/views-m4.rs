//! Image `views-m4`: model `small` over three yaw views (`Model::describe_views`) on QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("views-m4 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::gen::small_views as model;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    bpt_firmware::run(bpt_firmware::Image {
        name: "views-m4",
        blob: model::BLOB,
        clouds: &model::CLOUDS,
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    })
}
