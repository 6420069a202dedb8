//! Every integration test in one binary: each test file is a module here, so
//! the burn + wgpu stack is linked once, not once per file (CI's disk and time).

mod common;

mod cli;
mod decoder;
mod dinov2;
mod e2e;
mod e2e_track;
mod fetch;
mod half;
mod inputs;
mod interpolate;
mod object_embedding;
mod owlv2;
mod robot;
mod sam2;
mod sam2_video;
mod serve;
mod sim;
mod stitch;
mod track;
mod train;
