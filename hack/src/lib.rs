//! Feature unification for the LAMP workspace (a "workspace hack", as `cargo hakari`
//! keeps one): it has no code, only dependencies whose features it turns on, so that the
//! daemon's build and the test build resolve the same features and share every compiled
//! dependency. See `Cargo.toml` beside this file for how to keep it current.
#![warn(missing_docs)]
