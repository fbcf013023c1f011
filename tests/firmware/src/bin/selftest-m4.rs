//! Image `selftest-m4`: bpt-core's kernel self-test on QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("selftest-m4 is built for thumbv7em-none-eabihf (see run.sh)");

#[path = "../selftest_image.rs"]
mod selftest_image;

#[cortex_m_rt::entry]
fn main() -> ! {
    selftest_image::run()
}
