//! Instructions per word of the software popcount schemes on Cortex-M,
//! counted by QEMU (`-icount shift=0`: SysTick counts 40 instructions a tick
//! on the MPS2 boards). Its own workspace, not part of `cargo bench`:
//!
//! ```text
//! cd bpt-core/benches/cortex-m
//! cargo run --release                               # Cortex-M4 (mps2-an386)
//! cargo run --release --target thumbv6m-none-eabi   # ARMv6-M code (mps2-an385)
//! ```
#![no_std]
#![no_main]
use bpt_core::kernels::{scalar, selftest::Rng, swar};
use core::hint::black_box;
use cortex_m::peripheral::{syst::SystClkSource, SYST};
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}

static mut W: [u32; 40 * 64] = [0; 40 * 64];

fn u32_rows(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    for (o, row) in out.iter_mut().zip(w.chunks_exact(stride)) {
        let mut pc = 0;
        for (a, b) in x.iter().zip(row) {
            pc += (a ^ b).count_ones();
        }
        *o = nbits as i32 - 2 * pc as i32;
    }
}

static LUT: [u8; 256] = {
    let mut t = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        t[i] = (i as u32).count_ones() as u8;
        i += 1;
    }
    t
};
fn lut_rows(x: &[u32], w: &[u32], stride: usize, nbits: usize, out: &mut [i32]) {
    for (o, row) in out.iter_mut().zip(w.chunks_exact(stride)) {
        let mut pc = 0u32;
        for (a, b) in x.iter().zip(row) {
            let v = a ^ b;
            pc += LUT[(v & 0xff) as usize] as u32
                + LUT[((v >> 8) & 0xff) as usize] as u32
                + LUT[((v >> 16) & 0xff) as usize] as u32
                + LUT[(v >> 24) as usize] as u32;
        }
        *o = nbits as i32 - 2 * pc as i32;
    }
}

#[entry]
fn main() -> ! {
    let p = cortex_m::Peripherals::take().unwrap();
    let mut syst = p.SYST;
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(0x00ff_ffff);
    syst.clear_current();
    syst.enable_counter();
    let mut rng = Rng::new(3);
    #[allow(static_mut_refs)]
    let w: &mut [u32] = unsafe { &mut W };
    for v in w.iter_mut() {
        *v = rng.next_u32();
    }
    let w: &[u32] = w;
    let x: [u32; 40] = core::array::from_fn(|_| rng.next_u32());
    let mut out = [0i32; 64];
    type F = fn(&[u32], &[u32], usize, usize, &mut [i32]);
    let fs: [(&str, F); 4] = [
        ("swar", swar::xor_dots),
        ("scalar_u64x4", scalar::xor_dots),
        ("u32_count_ones", u32_rows),
        ("byte_lut", lut_rows),
    ];
    for stride in [2usize, 8, 40] {
        for (name, f) in fs {
            let reps = 4;
            let t0 = SYST::get_current();
            for _ in 0..reps {
                f(
                    black_box(&x[..stride]),
                    black_box(&w[..64 * stride]),
                    stride,
                    stride * 32,
                    &mut out,
                );
                black_box(&mut out);
            }
            let t1 = SYST::get_current();
            let instr = (t0.wrapping_sub(t1) & 0xff_ffff) as u64 * 40;
            let words = (reps * 64 * stride) as u64;
            hprintln!(
                "stride {:>2} {:<15} {:>5} instr/word (x100)",
                stride,
                name,
                instr * 100 / words
            );
        }
    }
    debug::exit(debug::EXIT_SUCCESS);
    loop {}
}
