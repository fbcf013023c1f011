//! Image `submap-m4`: a raw real LiDAR scan in flash, streamed in chunks
//! through `bpt_rt::submap::SubmapBuilder` on the device, the submap compared
//! with the host's bit for bit, then described with the `default` model on
//! QEMU mps2-an386 (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("submap-m4 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::gen::submap;
use bpt_firmware::gen::submap::model;

/// Points per `push`, as a driver delivers them (the scan is 32 x 1024).
const CHUNK_POINTS: usize = 512;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    let image = bpt_firmware::Image {
        name: "submap-m4",
        blob: model::BLOB,
        clouds: &[],
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    };
    bpt_firmware::run_submap(
        image,
        bpt_firmware::Submap {
            cfg: submap::CFG,
            scan_name: submap::SCAN_NAME,
            scan: submap::SCAN,
            chunk_points: CHUNK_POINTS,
            scratch_bytes: submap::SCRATCH_BYTES,
            scratch: submap::SCRATCH.take(),
            out: submap::OUT.take(),
            expected_points: submap::POINTS,
            expected_stats: submap::STATS,
            arena_bytes: submap::ARENA_BYTES,
            expected: &submap::EXPECTED,
        },
    )
}
