//! Shared body of the `selftest-*` images: bpt-core's kernel self-test
//! (every kernel path on this target against its naive twin), timed.

use bpt_core::kernels::selftest::{self, Event};
use bpt_firmware::hw;
use cortex_m_semihosting::hprintln;

pub fn run() -> ! {
    let Some(p) = cortex_m::Peripherals::take() else {
        hprintln!("error: core peripherals already taken");
        hw::fail_exit()
    };
    let (cpu, cpuid) = hw::cpu(&p.CPUID);
    let clock = hw::Clock::start(p.SYST);
    hprintln!("cpu: {cpu} (cpuid {cpuid:#010x})");
    let t0 = clock.instructions();
    let result = selftest::run_all_with(&mut |e| match e {
        Event::Passed { path, cases } => hprintln!("path: {} passed {cases} cases", path.name()),
        Event::Skipped { path } => hprintln!("path: {} skipped (not on this target)", path.name()),
        Event::Dispatch { path, cases } => {
            hprintln!("dispatch: {} passed {cases} cases", path.name())
        }
        #[allow(unreachable_patterns)]
        _ => {}
    });
    let instructions = clock.instructions() - t0;
    let layout = hw::layout();
    hprintln!("instructions: {instructions}");
    hprintln!("stack_bytes: {}", hw::stack_top() - hw::stack_low_water());
    hprintln!("flash_bytes: {}", layout.flash);
    match result {
        Ok(cases) => {
            hprintln!("selftest_cases: {cases}");
            hprintln!("result: PASS");
            hw::pass_exit()
        }
        Err(f) => {
            hprintln!("error: selftest: {f}");
            hprintln!("result: FAIL");
            hw::fail_exit()
        }
    }
}
