//! Empty: it exists so that the `[build-dependencies]` of this crate, which settle the
//! features of proc-macro crates on the host, take part in feature resolution.
fn main() {}
