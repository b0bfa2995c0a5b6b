//! Fuzzes the Ply reader: any bytes must give a cloud or a typed error, never a panic, and whatever is read
//! must write and read back with the same number of points.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use se3et_cloud::io::{self, Format};

fuzz_target!(|data: &[u8]| {
    let name = Path::new("fuzz-input");
    if let Ok(file) = io::decode(data, Format::Ply, name) {
        let bytes = io::encode(
            &file.cloud,
            Format::Ply,
            Format::Ply.default_encoding(),
            name,
        )
        .expect("a cloud that was read can be written");
        let again = io::read_bytes(&bytes, Format::Ply, name).expect("what was written reads back");
        assert_eq!(again.len(), file.cloud.len());
    }
});
