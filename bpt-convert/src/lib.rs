//! # bpt-convert: the host side of bpt
//!
//! Converts trained PCT/BPT checkpoints (safetensors) into model blobs and
//! runs them: `convert`, `describe`, and the float references the tests
//! compare the runtime against.
/// `println!` that returns an error instead of panicking when stdout is gone
/// (`bpt-convert report X | head`): the `?` hands an `io::Error` of kind
/// `BrokenPipe` up to `main`, which ends quietly (see [`is_broken_pipe`]).
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use ::std::io::Write as _;
        writeln!(::std::io::stdout(), $($arg)*)?
    }};
}

/// Whether an error came from writing to a closed pipe (the reader, such as
/// `head`, has gone): then the output is no longer wanted and the command
/// ends without an error message.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

pub mod accumulate;
pub mod baseline;
pub mod bench;
pub mod blobfile;
pub mod checkpoint;
pub mod cloud;
pub mod convert;
pub mod csv;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod reference;
pub mod report;
pub mod submap_cmd;
pub mod views;
