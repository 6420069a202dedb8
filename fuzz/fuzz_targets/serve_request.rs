//! `lastmeter serve`'s transport and request parser: arbitrary bytes as the input stream, split
//! into bounded lines (a 4 KiB limit here, 64 MiB in the server), each parsed as a request
//! (UTF-8, JSON object, `cmd`, prompt, views as paths or base64 images, decoded).
#![no_main]

use lastmeter::serve::{Line, parse_line, parse_request, read_line_bounded};
use libfuzzer_sys::fuzz_target;

const LIMIT: usize = 4096;

fuzz_target!(|data: &[u8]| {
    let mut input = std::io::BufReader::with_capacity(64, data);
    let mut buf = Vec::new();
    loop {
        match read_line_bounded(&mut input, &mut buf, LIMIT).expect("reading from memory cannot fail") {
            Line::Complete => {
                assert!(buf.len() <= LIMIT);
                if let Ok(req) = parse_line(&buf) {
                    let _ = parse_request(&req);
                }
            }
            Line::TooLong(n) => assert!(n > LIMIT && buf.len() <= LIMIT),
            Line::Truncated(_) | Line::End => break,
        }
    }
});
