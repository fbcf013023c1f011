//! Image `selftest-m0`: bpt-core's kernel self-test on QEMU mps2-an385 (ARMv6-M code on its Cortex-M3).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v6m"))]
compile_error!("selftest-m0 is built for thumbv6m-none-eabi (see run.sh)");

#[path = "../selftest_image.rs"]
mod selftest_image;

#[cortex_m_rt::entry]
fn main() -> ! {
    selftest_image::run()
}
