//! The view decoder and resize: arbitrary bytes as a PNG/JPEG view (any claimed size), decoded
//! under lastmeter's limits and brought to 640 x 480 as `step`/`serve` do.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lastmeter::pipeline::views::{VIEW_HEIGHT, VIEW_WIDTH, decode_view};

fuzz_target!(|data: &[u8]| {
    if let Ok(img) = decode_view(data, std::path::Path::new("fuzz")) {
        assert_eq!((img.height() as usize, img.width() as usize), (VIEW_HEIGHT, VIEW_WIDTH));
    }
});
