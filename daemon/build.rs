//! Records the Cargo profile `lampd` is built with, so that the benchmarks can say it
//! (`lampd bench infer`, `lampd bench ipc`): Cargo gives build scripts the profile's
//! optimisation level and name, the crate itself only `cfg!(debug_assertions)`.

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    // OPT_LEVEL: the opt-level of this package in the profile being built ("0" to "3",
    // "s", "z"); PROFILE: "release" for the release profile and those inheriting from
    // it, "debug" otherwise.
    for (var, name) in [
        ("OPT_LEVEL", "LAMPD_BUILD_OPT_LEVEL"),
        ("PROFILE", "LAMPD_BUILD_PROFILE"),
    ] {
        let value = std::env::var(var).unwrap_or_else(|_| "unknown".to_string());
        println!("cargo:rustc-env={name}={value}");
    }
}
