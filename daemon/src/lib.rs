//! lamp-daemon: `lampd`, the LAMP prediction daemon, as a library the binary drives.
//!
//! Each subcommand of `lampd` lives in its own module with its `clap` arguments and a
//! `run(args) -> anyhow::Result<()>` entry point.
//!
//! (Doc comment to be completed: serve loop, config, predictors, benches, eval, plots.)

pub mod bench_infer;
pub mod bench_ipc;
pub mod config;
pub mod demo;
pub mod eval;
pub mod inproc;
pub mod plot_map;
pub mod plot_primitives;
pub mod plot_scene;
pub mod predictors;
pub mod serve;
pub mod soak;
pub mod train;
