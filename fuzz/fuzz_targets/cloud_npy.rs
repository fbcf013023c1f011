//! The Npy cloud reader (`bpt_convert::cloud::parse_cloud`): never panics,
//! never allocates more than the input justifies (libFuzzer's -rss_limit_mb
//! and -malloc_limit_mb catch that), and a cloud it accepts is non-empty
//! with finite coordinates.
#![no_main]

use bpt_convert::cloud::{parse_cloud, CloudFormat};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(points) = parse_cloud(data, CloudFormat::Npy) {
        assert!(!points.is_empty(), "empty cloud accepted");
        assert!(
            points.iter().flatten().all(|v| v.is_finite()),
            "non-finite coordinate accepted"
        );
    }
    // Format sniffing (npy and pcd have signatures) must not panic either.
    let _ = parse_cloud(data, CloudFormat::Auto);
});
