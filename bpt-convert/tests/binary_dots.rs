//! The popcount path gives exactly the integer dot products of the float
//! reference, for every binary layer of the default model.

mod common;
use bpt_convert::reference::binary_dots;
use bpt_core::format::{Binarizer, Transformer};
use bpt_core::{bits, Precision};
use common::*;

#[test]
fn popcount_equals_float_sums_on_every_layer() {
    let bytes = blob("default.safetensors", &default_opts(Precision::Binary));
    let model = bpt_rt::Model::from_bytes(bytes.bytes()).unwrap();
    let Transformer::Binary(t) = model.blob().transformer else {
        panic!("binary blob expected")
    };
    let mut layers = vec![t.pt[0], t.pt[1], t.fuse];
    for sa in t.sa.iter().take(model.config().n_sa as usize) {
        layers.extend([sa.q, sa.v, sa.t]);
    }
    let mut s = 0x9E37_79B9u32;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        (s as f32 / u32::MAX as f32) * 2.0 - 1.0
    };
    for layer in layers {
        let rows: Vec<Vec<f32>> = (0..8)
            .map(|_| (0..layer.c_in).map(|_| rnd()).collect())
            .collect();
        let want = binary_dots(&layer, &rows);
        for (r, w) in rows.iter().zip(&want) {
            let mut packed = vec![0u32; bits::words(layer.c_in)];
            bpt_rt::binary_linear::binarize(&layer, r, &mut packed);
            let mut got = vec![0i32; layer.c_out];
            bpt_rt::binary_linear::dots(&layer, &packed, &mut got);
            assert!(
                w.iter().all(|v| v.fract() == 0.0),
                "float sums of +-1 must be integers"
            );
            let w: Vec<i32> = w.iter().map(|&v| v as i32).collect();
            assert_eq!(got, w, "layer with binarizer {:?}", layer.binarizer);
            assert!(layer.binarizer == Binarizer::Sign || got.iter().any(|&v| v != 0));
        }
    }
}
