//! Everything that touches the machine: the instruction clock (SysTick), the
//! painted stack, the static arena, linker figures, and the fault handlers.
//! All of the crate's `unsafe` is here.

use core::cell::UnsafeCell;
use core::fmt::Write as _;
use core::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use cortex_m::peripheral::{syst::SystClkSource, CPUID, SCB, SYST};
use cortex_m_rt::{exception, ExceptionFrame};
use cortex_m_semihosting::{debug, hio};

use crate::Aligned;

/// SysTick runs from the MPS2 core clock, 25 MHz; with `-icount shift=0` one
/// instruction is 1 ns, so one tick is 40 instructions.
pub const INSTRUCTIONS_PER_TICK: u64 = 40;

/// SysTick reload: the full 24-bit counter, one wrap every 2^24 ticks.
const RELOAD: u32 = 0x00ff_ffff;

/// SysTick wraps so far (only the SysTick handler writes it).
static WRAPS: AtomicU32 = AtomicU32::new(0);

#[exception]
fn SysTick() {
    // Load + store, not fetch_add: ARMv6-M has no atomic read-modify-write,
    // and this handler is the only writer.
    WRAPS.store(
        WRAPS.load(Ordering::Relaxed).wrapping_add(1),
        Ordering::Relaxed,
    );
}

/// A free-running tick counter extended past 24 bits by counting wraps.
pub struct Clock {
    _syst: SYST,
}

impl Clock {
    /// Starts SysTick on the core clock with the wrap interrupt enabled.
    pub fn start(mut syst: SYST) -> Self {
        syst.disable_counter();
        syst.set_clock_source(SystClkSource::Core);
        syst.set_reload(RELOAD);
        syst.clear_current();
        syst.enable_interrupt();
        syst.enable_counter();
        Clock { _syst: syst }
    }

    /// Ticks since [`Clock::start`].
    pub fn ticks(&self) -> u64 {
        cortex_m::interrupt::free(|_| {
            let mut wraps = u64::from(WRAPS.load(Ordering::Relaxed));
            let mut current = SYST::get_current();
            // A wrap whose interrupt is still pending (masked here): count it,
            // and read the counter again, surely after the wrap now.
            if SCB::is_pendst_pending() {
                wraps += 1;
                current = SYST::get_current();
            }
            wraps * (u64::from(RELOAD) + 1) + u64::from(RELOAD - current)
        })
    }

    /// Instructions since [`Clock::start`] (to within one tick).
    pub fn instructions(&self) -> u64 {
        self.ticks() * INSTRUCTIONS_PER_TICK
    }
}

/// Runs exactly `2 * iterations` instructions (a `subs`/`bne` loop), to check
/// the clock against a known count.
#[inline(never)]
pub fn spin(iterations: u32) {
    if iterations == 0 {
        return;
    }
    // SAFETY: the loop only decrements r0 (declared clobbered) and branches;
    // it touches no memory and no stack.
    unsafe {
        core::arch::asm!(
            "2:",
            "subs r0, #1",
            "bne 2b",
            inout("r0") iterations => _,
            options(nomem, nostack),
        );
    }
}

/// Core name and raw CPUID of the core QEMU emulates.
pub fn cpu(cpuid: &CPUID) -> (&'static str, u32) {
    let id = cpuid.base.read();
    let name = match (id >> 4) & 0xfff {
        0xc20 => "cortex-m0",
        0xc60 => "cortex-m0+",
        0xc23 => "cortex-m3",
        0xc24 => "cortex-m4",
        0xc27 => "cortex-m7",
        _ => "unknown",
    };
    (name, id)
}

/// Makes unaligned word and halfword accesses fault (CCR.UNALIGN_TRP), as
/// they do on an ARMv6-M core: run on a Cortex-M3, v6m code would otherwise
/// get away with them.
pub fn trap_unaligned(scb: &mut SCB) {
    // SAFETY: setting UNALIGN_TRP (bit 3) changes only whether unaligned
    // accesses fault; compiled ARMv6-M code never makes one.
    unsafe { scb.ccr.modify(|v| v | (1 << 3)) }
}

/// A zero-initialised (.bss), 16-byte aligned buffer handed out once.
pub struct ArenaCell<const N: usize> {
    taken: AtomicBool,
    buf: UnsafeCell<Aligned<[u8; N]>>,
}

// SAFETY: the buffer is reachable only through `take`, which hands it out at
// most once (checked in a critical section), so it is never shared.
unsafe impl<const N: usize> Sync for ArenaCell<N> {}

impl<const N: usize> ArenaCell<N> {
    /// An untaken, zeroed buffer.
    #[allow(clippy::new_without_default)]
    pub const fn new() -> Self {
        ArenaCell {
            taken: AtomicBool::new(false),
            buf: UnsafeCell::new(Aligned([0; N])),
        }
    }

    /// The buffer, the first time; `None` after.
    // The singleton pattern: the flag, not the borrow, makes it unique.
    #[allow(clippy::mut_from_ref)]
    pub fn take(&'static self) -> Option<&'static mut [u8]> {
        // Load + store in a critical section: ARMv6-M has no compare-and-swap.
        let first = cortex_m::interrupt::free(|_| {
            let taken = self.taken.load(Ordering::Relaxed);
            self.taken.store(true, Ordering::Relaxed);
            !taken
        });
        // SAFETY: `first` is true once only (the flag is set in the same
        // critical section that read it), so no other reference exists.
        first.then(|| unsafe { &mut (&mut *self.buf.get()).0[..] })
    }
}

extern "C" {
    // cortex-m-rt: the stack runs from `_stack_start` (top) down to `_stack_end`.
    static _stack_start: u32;
    static _stack_end: u32;
    // fw.x: absolute symbols whose address is the figure.
    static _fw_flash_start: u8;
    static _fw_flash_end: u8;
    static _fw_text_bytes: u8;
    static _fw_rodata_bytes: u8;
    static _fw_ram_static_bytes: u8;
}

/// What the image occupies, from the linker.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    /// Vector table + `.text`.
    pub text: usize,
    /// `.rodata` (the blob and the clouds are here).
    pub rodata: usize,
    /// Everything in flash: text, rodata and `.data`'s initial values.
    pub flash: usize,
    /// Static RAM: `.data`, `.bss` (the arena), `.uninit`.
    pub ram_static: usize,
    /// The stack region's size (top of RAM down to the end of the statics).
    pub stack_region: usize,
}

/// The linker's figures for this image.
pub fn layout() -> Layout {
    // Only the symbols' addresses are taken, never their contents.
    let a = |p: *const u8| p as usize;
    Layout {
        text: a(&raw const _fw_text_bytes),
        rodata: a(&raw const _fw_rodata_bytes),
        flash: a(&raw const _fw_flash_end) - a(&raw const _fw_flash_start),
        ram_static: a(&raw const _fw_ram_static_bytes),
        stack_region: (&raw const _stack_start) as usize - (&raw const _stack_end) as usize,
    }
}

/// cortex-m-rt's paint (feature `paint-stack`).
pub const STACK_PAINT: u32 = cortex_m_rt::STACK_PAINT_VALUE;

/// The lowest stack address written since the region was painted: the scan
/// goes up from the bottom to the first word that lost its paint.
pub fn stack_low_water() -> usize {
    // SAFETY: `_stack_end..SP` is RAM of the stack region that no live frame
    // occupies; it is only read, word by word, with volatile loads.
    unsafe {
        let mut p = &raw const _stack_end;
        let sp = cortex_m::register::msp::read() as usize as *const u32;
        while p < sp && core::ptr::read_volatile(p) == STACK_PAINT {
            p = p.add(1);
        }
        p as usize
    }
}

/// Top of the stack (its initial SP).
pub fn stack_top() -> usize {
    (&raw const _stack_start) as usize
}

/// Paints the stack again from `low_water` (below it the paint is intact) up
/// to a little below the current SP, so the next [`stack_low_water`]
/// measures what runs after this.
#[inline(never)]
pub fn repaint_stack(low_water: usize) {
    // SAFETY: the words written lie below SP minus a margin, where no live
    // frame is: this function's own frame is above SP, and it calls nothing
    // while painting (an interrupt frame pushed meanwhile only scrubs paint).
    unsafe {
        let sp = cortex_m::register::msp::read() as usize;
        let end = ((sp - 64) & !3) as *mut u32;
        let bottom = (&raw const _stack_end) as usize;
        let mut p = (low_water.max(bottom) & !3) as *mut u32;
        while p < end {
            core::ptr::write_volatile(p, STACK_PAINT);
            p = p.add(1);
        }
    }
}

/// The current stack pointer.
pub fn sp() -> usize {
    cortex_m::register::msp::read() as usize
}

/// Prints straight to the host's stdout, without the shared stream (usable
/// from a fault or a panic, whatever state the printing code was left in).
fn emergency_print(args: core::fmt::Arguments) {
    if let Ok(mut out) = hio::hstdout() {
        let _ = out.write_fmt(args);
    }
}

/// Exits QEMU with status 1.
pub fn fail_exit() -> ! {
    debug::exit(debug::EXIT_FAILURE);
    #[allow(clippy::empty_loop)]
    loop {}
}

/// Exits QEMU with status 0.
pub fn pass_exit() -> ! {
    debug::exit(debug::EXIT_SUCCESS);
    #[allow(clippy::empty_loop)]
    loop {}
}

#[exception]
unsafe fn HardFault(ef: &ExceptionFrame) -> ! {
    emergency_print(format_args!(
        "error: HardFault at pc {:#010x} (lr {:#010x}, xpsr {:#010x})\n",
        ef.pc(),
        ef.lr(),
        ef.xpsr()
    ));
    #[cfg(fw_arch = "v7em")]
    {
        // SAFETY: reads of the v7-M fault status registers (CFSR, HFSR,
        // MMFAR, BFAR), which have no side effects.
        let (cfsr, hfsr, bfar) = unsafe {
            let r = |a: usize| core::ptr::read_volatile(a as *const u32);
            (r(0xe000_ed28), r(0xe000_ed2c), r(0xe000_ed38))
        };
        emergency_print(format_args!(
            "error: cfsr {cfsr:#010x} hfsr {hfsr:#010x} bfar {bfar:#010x}\n"
        ));
    }
    fail_exit()
}

#[exception]
unsafe fn DefaultHandler(irqn: i16) {
    emergency_print(format_args!("error: unexpected exception {irqn}\n"));
    fail_exit()
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    emergency_print(format_args!("error: panic: {info}\n"));
    fail_exit()
}
