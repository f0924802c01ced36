//! lamp-daemon: `lampd`, the LAMP prediction daemon, as a library the binary drives.
//!
//! Each subcommand of `lampd` lives in its own module with its `clap` arguments and a
//! `run(args) -> anyhow::Result<()>` entry point.
//!
//! - [`serve`]: the serve loop (iceoryx2 services, WaitSet or busy-poll IPC thread,
//!   crossbeam workers each publishing into shared memory, heartbeat, signals), driven
//!   by [`config::ServeConfig`] (`configs/default.toml` compiled in).
//! - [`status`]: `lampd status`, the live heartbeat of a namespace for an operator.
//! - [`predictors`]: the one factory from a predictor name (`lamp`, `mtr`, `lane`,
//!   `kinematic`, `noop`) to a [`lamp_predict::Predictor`], used by serve, eval and demo.
//! - [`demo`], [`inproc`]: the whole path in one process for a few seconds.
//! - [`bench_ipc`], [`bench_infer`], [`soak`]: benchmarks that print percentiles;
//!   [`chaos`]: `lampd soak --chaos`, kills and restarts with every scene accounted for.
//! - [`eval`], [`train`]: the paper's table over a data set; training stage 1 and 2.
//! - [`plot_map`], [`plot_scene`], [`plot_primitives`]: PNG figures with plotters.
//!
//! ```no_run
//! // What `lampd serve` does with the built-in defaults: the embedded lamp-s model.
//! let config = lamp_daemon::config::ServeConfig::builtin();
//! let predictor = lamp_daemon::predictors::build_predictor(&config.predictor.name, &config);
//! assert!(predictor.is_ok());
//! ```

#![warn(missing_docs)]

pub mod allocator;
pub mod bench_infer;
pub mod bench_ipc;
pub mod chaos;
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
pub mod status;
pub mod train;
