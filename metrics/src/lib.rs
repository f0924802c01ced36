//! lamp-metrics: the paper's metrics, one definition used everywhere (DESIGN.md
//! section 7).
//!
//! For each scored agent, a forecast of [`MODES`](lamp_shared::MODES) = 6 trajectories
//! ([`Modes`]) of 60 points with probabilities is scored against its [`GroundTruth`]:
//! - [`accuracy`](mod@accuracy): minADE6, minFDE6 (best mode k* by final displacement), miss (> 2 m),
//!   brier-minADE6 and brier-minFDE6 (`+ (1 - p_k*)^2`). Probabilities that do not sum
//!   to 1 are normalised first ([`normalised_probs`]). Ground truth with gaps: ADE over
//!   the valid steps, FDE at the last valid step.
//! - [`diversity`](mod@diversity): APD6 and FPD6; [`diversity_within_feasible`]: DwF.
//! - [`Feasibility`]: per mode, DAC (every point in the drivable area) and FR (DAC plus
//!   the lane rules), judged against a lane graph.
//!
//! [`agent_metrics`] computes all of them for one agent; an [`Aggregator`] averages them
//! over agents for vehicles and for all types ([`Subset`]) and gives [`EvalRow`]s, the
//! rows of the table `lampd eval` prints ([`EvalReport::to_markdown`]) and writes as JSON.
//! [`paired::compare`] sets one predictor against another over the same agents (the
//! ratio of their minFDE6, the difference of their FR, the ratio of their DwF), each with
//! a bootstrap interval, so a gap measured on a few dozen real agents shows its spread.
//!
//! ```
//! use lamp_metrics::{Aggregator, GroundTruth, Modes, Subset, agent_metrics};
//! use lamp_shared::{AgentType, MODES};
//!
//! // Ground truth: 1 m per step along x. Six modes, each 0.5 m to the side of it.
//! let gt = GroundTruth::full(std::array::from_fn(|t| [t as f32 + 1.0, 0.0]));
//! let modes: Modes = [std::array::from_fn(|t| [t as f32 + 1.0, 0.5]); MODES];
//! let m = agent_metrics(&modes, &[1.0 / 6.0; MODES], &gt, None).unwrap();
//! assert!((m.accuracy.min_fde - 0.5).abs() < 1e-9);
//! assert!(!m.accuracy.miss);
//!
//! let mut agg = Aggregator::new();
//! agg.add(AgentType::Vehicle, Some(12.0), &m);
//! let row = agg.row("kinematic", Subset::Vehicles);
//! assert_eq!(row.count, 1);
//! assert!((row.min_ade.unwrap() - 0.5).abs() < 1e-9);
//! ```
#![warn(missing_docs)]

pub mod accuracy;
pub mod aggregate;
pub mod diversity;
pub mod feasibility;
pub mod forecast;
pub mod paired;

pub use accuracy::{Accuracy, MISS_THRESHOLD_M, accuracy};
pub use aggregate::{
    AgentMetrics, Aggregator, EvalReport, EvalRow, Feasibility, FrFailure, FrFailureShares, Subset,
    TABLE_COLUMNS, TravelBucket, agent_metrics, future_travel,
};
pub use diversity::{
    Diversity, diversity, diversity_within_feasible, mean_pairwise_endpoint_distance,
};
pub use feasibility::{REACHABLE_MARGIN_M, feasibility, pose_of};
pub use forecast::{
    GroundTruth, MetricsError, Modes, PROB_SUM_TOLERANCE, Trajectory, check_modes, normalised_probs,
};
