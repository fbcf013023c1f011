//! Image `placedb-m4`: loop closure on the device. The shipped trained model
//! (`models/default.bpt`) describes a few submaps of the shipped sample
//! sequence in order; each descriptor is checked bit for bit against the
//! host's, queries a `bpt_rt::placedb::PlaceDb` for the nearest stored place
//! (the result must equal the host's) and is then added. QEMU mps2-an386
//! (Cortex-M4F).
#![no_std]
#![no_main]

#[cfg(not(fw_arch = "v7em"))]
compile_error!("placedb-m4 is built for thumbv7em-none-eabihf (see run.sh)");

use bpt_firmware::gen::placedb;
use bpt_firmware::gen::placedb::model;
use bpt_rt::placedb::PlaceDb;

#[cortex_m_rt::entry]
fn main() -> ! {
    let mut out = [0f32; model::D_OUT];
    // One place per frame: FRAMES x (4 D_OUT + 4) bytes, on the stack.
    let mut db = PlaceDb::<{ placedb::FRAMES }, { model::D_OUT }>::new();
    let image = bpt_firmware::Image {
        name: "placedb-m4",
        blob: model::BLOB,
        clouds: &model::CLOUDS,
        arena: model::ARENA.take(),
        out: &mut out,
        yaws: &model::YAWS,
    };
    bpt_firmware::run_placedb(
        image,
        bpt_firmware::Places {
            db: &mut db,
            exclude_recent: placedb::EXCLUDE_RECENT,
            ratio: placedb::RATIO,
            gt_radius_m: placedb::GT_RADIUS_M,
            poses: &placedb::POSES,
            expected: &placedb::EXPECTED,
        },
    )
}
