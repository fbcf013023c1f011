//! Image `fault-m4`: must fail. Executes an undefined instruction, so the
//! HardFault handler has to report it and exit 1 (run.sh checks both): the
//! harness can fail.
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("fault-m4 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::hw;
use cortex_m_semihosting::hprintln;

#[cortex_m_rt::entry]
fn main() -> ! {
    let (cpu, _) = hw::cpu(&cortex_m::Peripherals::take().unwrap().CPUID);
    hprintln!("fault: executing udf on {cpu}, expecting a HardFault");
    cortex_m::asm::udf()
}
