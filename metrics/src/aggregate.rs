//! Per-agent metrics, their averages over scored agents (vehicles and all types), and
//! the rows of the paper's table as markdown and JSON.

use crate::accuracy::{Accuracy, accuracy};
use crate::diversity::{Diversity, diversity, diversity_within_feasible};
use crate::forecast::{GroundTruth, MetricsError, Modes};
use lamp_shared::{AgentType, MODES};
use serde::{Deserialize, Serialize};

/// Why a mode fails FR: the first rule it breaks, in the order they are checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrFailure {
    /// A point lies outside the drivable area (the mode fails DAC too).
    OutsideDrivableArea,
    /// The first point's lane is not reachable from the agent's pose.
    StartLaneUnreachable,
    /// A point lies on no lane (not within any lane's width).
    OffLane,
    /// Two consecutive matched lanes are not connected in the lane graph.
    Disconnected,
    /// A step drives against its lane's direction.
    AgainstDirection,
}

impl FrFailure {
    /// Every failure, in the order the rules are checked.
    pub const ALL: [FrFailure; 5] = [
        FrFailure::OutsideDrivableArea,
        FrFailure::StartLaneUnreachable,
        FrFailure::OffLane,
        FrFailure::Disconnected,
        FrFailure::AgainstDirection,
    ];

    /// The column name of the failure table.
    pub fn name(self) -> &'static str {
        match self {
            FrFailure::OutsideDrivableArea => "outside drivable area",
            FrFailure::StartLaneUnreachable => "start lane unreachable",
            FrFailure::OffLane => "off lane",
            FrFailure::Disconnected => "disconnected",
            FrFailure::AgainstDirection => "against direction",
        }
    }
}

/// Which modes of a forecast are feasible, as judged against the map, and why the others
/// are not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Feasibility {
    /// Mode k has every point in the drivable area (the DAC test).
    pub in_drivable_area: [bool; MODES],
    /// Mode k passes DAC and the lane rules (the FR test); implies `in_drivable_area[k]`.
    pub feasible: [bool; MODES],
    /// Why mode k fails FR (`None` where it is feasible).
    pub failures: [Option<FrFailure>; MODES],
}

impl Feasibility {
    /// The judgement of modes that fail as `failures` says (`None`: feasible).
    pub fn from_failures(failures: [Option<FrFailure>; MODES]) -> Feasibility {
        Feasibility {
            in_drivable_area: failures.map(|f| f != Some(FrFailure::OutsideDrivableArea)),
            feasible: failures.map(|f| f.is_none()),
            failures,
        }
    }

    /// DAC of one agent: the share of its modes wholly in the drivable area.
    pub fn dac(&self) -> f64 {
        share(&self.in_drivable_area)
    }

    /// FR of one agent: the share of its modes feasible under the lane rules.
    pub fn fr(&self) -> f64 {
        share(&self.feasible)
    }
}

fn share(flags: &[bool; MODES]) -> f64 {
    flags.iter().filter(|&&f| f).count() as f64 / MODES as f64
}

/// Every metric of one scored agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentMetrics {
    /// minADE6, minFDE6, miss and brier.
    pub accuracy: Accuracy,
    /// APD6, FPD6.
    pub diversity: Diversity,
    /// DAC and FR per mode, where a map was there to judge them.
    pub feasibility: Option<Feasibility>,
    /// DwF, where `feasibility` is there.
    pub dwf: Option<f64>,
}

/// Computes every metric of one scored agent from its forecast, its ground truth and,
/// where a map is there, the feasibility of its modes (see
/// [`crate::feasibility`](mod@crate::feasibility) for how that is judged).
pub fn agent_metrics(
    modes: &Modes,
    probs: &[f32; MODES],
    gt: &GroundTruth,
    feasibility: Option<Feasibility>,
) -> Result<AgentMetrics, MetricsError> {
    let accuracy = accuracy(modes, probs, gt)?;
    let dwf = feasibility.map(|f| diversity_within_feasible(modes, &f.feasible));
    Ok(AgentMetrics {
        accuracy,
        diversity: diversity(modes),
        feasibility,
        dwf,
    })
}

/// The agents a table row averages over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Subset {
    /// Scored agents of type [`AgentType::Vehicle`] (the Argoverse 2 `vehicle` type:
    /// cars, vans, trucks; buses and motorcyclists are their own types).
    Vehicles,
    /// Every scored agent, of any type.
    All,
}

impl Subset {
    /// Both subsets, in table order.
    pub const BOTH: [Subset; 2] = [Subset::Vehicles, Subset::All];

    /// Whether an agent of this type is in the subset.
    pub fn contains(self, agent_type: AgentType) -> bool {
        match self {
            Subset::Vehicles => agent_type == AgentType::Vehicle,
            Subset::All => true,
        }
    }

    /// The name used in tables and JSON.
    pub fn name(self) -> &'static str {
        match self {
            Subset::Vehicles => "vehicles",
            Subset::All => "all",
        }
    }
}

/// Running sums of the metrics of one subset.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Sums {
    count: u64,
    brier_min_ade: f64,
    brier_min_fde: f64,
    min_ade: f64,
    min_fde: f64,
    misses: u64,
    apd: f64,
    fpd: f64,
    /// Agents with a feasibility judgement.
    judged: u64,
    dac: f64,
    fr: f64,
    dwf: f64,
    /// Per [`FrFailure::ALL`]: the sum over judged agents of the share of modes failing so.
    failures: [f64; 5],
}

impl Sums {
    fn add(&mut self, m: &AgentMetrics) {
        self.count += 1;
        self.brier_min_ade += m.accuracy.brier_min_ade;
        self.brier_min_fde += m.accuracy.brier_min_fde;
        self.min_ade += m.accuracy.min_ade;
        self.min_fde += m.accuracy.min_fde;
        self.misses += u64::from(m.accuracy.miss);
        self.apd += m.diversity.apd;
        self.fpd += m.diversity.fpd;
        if let (Some(f), Some(dwf)) = (m.feasibility, m.dwf) {
            self.judged += 1;
            self.dac += f.dac();
            self.fr += f.fr();
            self.dwf += dwf;
            for (sum, kind) in self.failures.iter_mut().zip(FrFailure::ALL) {
                let n = f.failures.iter().filter(|&&x| x == Some(kind)).count();
                *sum += n as f64 / MODES as f64;
            }
        }
    }

    fn merge(&mut self, o: &Sums) {
        self.count += o.count;
        self.brier_min_ade += o.brier_min_ade;
        self.brier_min_fde += o.brier_min_fde;
        self.min_ade += o.min_ade;
        self.min_fde += o.min_fde;
        self.misses += o.misses;
        self.apd += o.apd;
        self.fpd += o.fpd;
        self.judged += o.judged;
        self.dac += o.dac;
        self.fr += o.fr;
        self.dwf += o.dwf;
        for (a, b) in self.failures.iter_mut().zip(o.failures) {
            *a += b;
        }
    }

    fn row(&self, predictor: &str, subset: Subset, bucket: Option<String>) -> EvalRow {
        let mean = |sum: f64, n: u64| (n > 0).then(|| sum / n as f64);
        let n = self.count;
        let j = self.judged;
        EvalRow {
            predictor: predictor.to_string(),
            subset,
            bucket,
            count: n,
            brier_min_ade: mean(self.brier_min_ade, n),
            brier_min_fde: mean(self.brier_min_fde, n),
            min_ade: mean(self.min_ade, n),
            min_fde: mean(self.min_fde, n),
            miss_rate: mean(self.misses as f64, n),
            dac: mean(self.dac, j),
            fr: mean(self.fr, j),
            apd: mean(self.apd, n),
            fpd: mean(self.fpd, n),
            dwf: mean(self.dwf, j),
            fr_failures: (j > 0)
                .then(|| FrFailureShares::from_values(self.failures.map(|f| f / j as f64))),
        }
    }
}

/// The share of all modes (of the agents judged) that fail FR for each reason; with FR
/// they sum to 1.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrFailureShares {
    /// A point outside the drivable area.
    pub outside_drivable_area: f64,
    /// The first point's lane is not reachable.
    pub start_lane_unreachable: f64,
    /// A point on no lane.
    pub off_lane: f64,
    /// Consecutive lanes not connected.
    pub disconnected: f64,
    /// A step against the lane's direction.
    pub against_direction: f64,
}

impl FrFailureShares {
    /// The shares from values in the order of [`FrFailure::ALL`].
    pub fn from_values(v: [f64; 5]) -> FrFailureShares {
        FrFailureShares {
            outside_drivable_area: v[0],
            start_lane_unreachable: v[1],
            off_lane: v[2],
            disconnected: v[3],
            against_direction: v[4],
        }
    }

    /// The shares in the order of [`FrFailure::ALL`].
    pub fn values(&self) -> [f64; 5] {
        [
            self.outside_drivable_area,
            self.start_lane_unreachable,
            self.off_lane,
            self.disconnected,
            self.against_direction,
        ]
    }
}

/// How far a scored agent really travels in the future: the straight-line distance from
/// its position at the current step to its last valid ground-truth point. (A straight
/// line, not the path length: tracker noise adds to a path's length, so a standing car
/// would look like it moved.)
pub fn future_travel(current: [f32; 2], gt: &GroundTruth) -> Option<f64> {
    let last = (0..gt.points.len()).rev().find(|&t| gt.valid[t])?;
    let [x, y] = gt.points[last];
    let d = (f64::from(x) - f64::from(current[0])).hypot(f64::from(y) - f64::from(current[1]));
    d.is_finite().then_some(d)
}

/// A band of future travel ([`future_travel`]) that `lampd eval` splits its table by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum TravelBucket {
    /// Under 2 m: standing or creeping.
    Under2,
    /// 2 m to 10 m.
    From2To10,
    /// 10 m to 30 m.
    From10To30,
    /// 30 m or more: moving traffic.
    From30,
}

impl TravelBucket {
    /// Every band, in table order.
    pub const ALL: [TravelBucket; 4] = [
        TravelBucket::Under2,
        TravelBucket::From2To10,
        TravelBucket::From10To30,
        TravelBucket::From30,
    ];

    /// The band of a travel distance in metres.
    pub fn of(travel_m: f64) -> TravelBucket {
        if travel_m < 2.0 {
            TravelBucket::Under2
        } else if travel_m < 10.0 {
            TravelBucket::From2To10
        } else if travel_m < 30.0 {
            TravelBucket::From10To30
        } else {
            TravelBucket::From30
        }
    }

    /// The `bucket` key of its rows (table and JSON).
    pub fn name(self) -> &'static str {
        match self {
            TravelBucket::Under2 => "travel <2m",
            TravelBucket::From2To10 => "travel 2-10m",
            TravelBucket::From10To30 => "travel 10-30m",
            TravelBucket::From30 => "travel >=30m",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Averages agent metrics over scored agents, for vehicles and for all types, and the
/// same split by future travel ([`TravelBucket`]) and by agent type.
///
/// Every mean is an unweighted mean over agents (each scored agent counts once, as
/// in the Argoverse 2 evaluation); DAC, FR and DwF average over the agents that had a
/// feasibility judgement.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Aggregator {
    vehicles: Sums,
    all: Sums,
    /// Per [`Subset::BOTH`], per [`TravelBucket::ALL`].
    by_travel: [[Sums; 4]; 2],
    /// Per [`AgentType::ALL`].
    by_type: [Sums; 7],
}

impl Aggregator {
    /// An empty aggregator.
    pub fn new() -> Aggregator {
        Aggregator::default()
    }

    /// Adds one scored agent that travels `travel_m` metres in the future
    /// ([`future_travel`]; `None` leaves it out of the travel bands only).
    pub fn add(&mut self, agent_type: AgentType, travel_m: Option<f64>, metrics: &AgentMetrics) {
        for (i, subset) in Subset::BOTH.iter().enumerate() {
            if !subset.contains(agent_type) {
                continue;
            }
            match subset {
                Subset::Vehicles => self.vehicles.add(metrics),
                Subset::All => self.all.add(metrics),
            }
            if let Some(d) = travel_m {
                self.by_travel[i][TravelBucket::of(d).index()].add(metrics);
            }
        }
        self.by_type[agent_type.code() as usize].add(metrics);
    }

    /// Adds everything another aggregator has seen (for per-thread aggregators).
    pub fn merge(&mut self, other: &Aggregator) {
        self.vehicles.merge(&other.vehicles);
        self.all.merge(&other.all);
        for (a, b) in self.by_travel.iter_mut().zip(&other.by_travel) {
            for (x, y) in a.iter_mut().zip(b) {
                x.merge(y);
            }
        }
        for (a, b) in self.by_type.iter_mut().zip(&other.by_type) {
            a.merge(b);
        }
    }

    /// How many agents of a subset have been added.
    pub fn count(&self, subset: Subset) -> u64 {
        self.sums(subset).count
    }

    fn sums(&self, subset: Subset) -> &Sums {
        match subset {
            Subset::Vehicles => &self.vehicles,
            Subset::All => &self.all,
        }
    }

    /// The table row of one subset, labelled with `predictor`.
    pub fn row(&self, predictor: &str, subset: Subset) -> EvalRow {
        self.sums(subset).row(predictor, subset, None)
    }

    /// The rows of both subsets (vehicles, then all).
    pub fn rows(&self, predictor: &str) -> Vec<EvalRow> {
        Subset::BOTH
            .iter()
            .map(|&s| self.row(predictor, s))
            .collect()
    }

    /// The rows split by future travel (per subset, vehicles then all, each band in
    /// order), then by agent type (subset `all`, every type with a scored agent). Each
    /// carries its `bucket` key.
    pub fn bucket_rows(&self, predictor: &str) -> Vec<EvalRow> {
        let mut rows = Vec::new();
        for (i, &subset) in Subset::BOTH.iter().enumerate() {
            for band in TravelBucket::ALL {
                rows.push(self.by_travel[i][band.index()].row(
                    predictor,
                    subset,
                    Some(band.name().to_string()),
                ));
            }
        }
        for t in AgentType::ALL {
            let sums = &self.by_type[t.code() as usize];
            if sums.count > 0 {
                rows.push(sums.row(
                    predictor,
                    Subset::All,
                    Some(format!("type {}", t.av2_name())),
                ));
            }
        }
        rows
    }
}

/// One row of the paper's table: the means of one predictor over one subset.
///
/// A mean is `None` (JSON `null`, `-` in markdown) where nothing was averaged: no agent
/// in the subset, or, for DAC, FR and DwF, no map to judge feasibility against.
/// DAC, FR and MR are shares in [0, 1]; the others are metres.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRow {
    /// The predictor's name, e.g. `kinematic`.
    pub predictor: String,
    /// Which agents were averaged.
    pub subset: Subset,
    /// Within the subset, the band of future travel or the agent type the row averages
    /// over (`"travel 10-30m"`, `"type pedestrian"`); absent for the whole subset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bucket: Option<String>,
    /// How many scored agents were averaged.
    pub count: u64,
    /// brier-minADE6.
    #[serde(rename = "b_minADE6")]
    pub brier_min_ade: Option<f64>,
    /// brier-minFDE6.
    #[serde(rename = "b_minFDE6")]
    pub brier_min_fde: Option<f64>,
    /// minADE6.
    #[serde(rename = "minADE6")]
    pub min_ade: Option<f64>,
    /// minFDE6.
    #[serde(rename = "minFDE6")]
    pub min_fde: Option<f64>,
    /// Miss rate (minFDE6 > 2 m).
    #[serde(rename = "MR")]
    pub miss_rate: Option<f64>,
    /// Drivable-area compliance.
    #[serde(rename = "DAC")]
    pub dac: Option<f64>,
    /// Feasibility rate under the lane rules.
    #[serde(rename = "FR")]
    pub fr: Option<f64>,
    /// Average pairwise displacement between modes.
    #[serde(rename = "APD6")]
    pub apd: Option<f64>,
    /// Final pairwise displacement between modes.
    #[serde(rename = "FPD6")]
    pub fpd: Option<f64>,
    /// Diversity (final pairwise displacement) within the feasible modes.
    #[serde(rename = "DwF")]
    pub dwf: Option<f64>,
    /// Why modes fail FR, where feasibility was judged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fr_failures: Option<FrFailureShares>,
}

/// The figures of one evaluation: the JSON of `lampd eval --json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// The data set evaluated (its folder name or path as given).
    pub dataset: String,
    /// Which of its agents were scored (`lampd eval --targets`: `scored`, the benchmark's
    /// agents, or `full-tracks`, every fully observed road user); absent in reports
    /// written before the choice existed, which scored the benchmark's agents.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub targets: Option<String>,
    /// One row per predictor and subset.
    pub rows: Vec<EvalRow>,
    /// Each predictor after the first against the first, over the agents both scored
    /// ([`crate::paired`]); empty with one predictor (and in reports written before it).
    #[serde(default)]
    pub paired: Vec<crate::paired::PairedRow>,
}

/// The columns of the markdown table, in order.
pub const TABLE_COLUMNS: [&str; 10] = [
    "b-minADE6",
    "b-minFDE6",
    "minADE6",
    "minFDE6",
    "DAC",
    "FR",
    "APD6",
    "FPD6",
    "DwF",
    "MR",
];

impl EvalRow {
    /// The values of [`TABLE_COLUMNS`], in order.
    pub fn values(&self) -> [Option<f64>; 10] {
        [
            self.brier_min_ade,
            self.brier_min_fde,
            self.min_ade,
            self.min_fde,
            self.dac,
            self.fr,
            self.apd,
            self.fpd,
            self.dwf,
            self.miss_rate,
        ]
    }
}

impl EvalReport {
    /// The paper's table as markdown: one line per row, columns predictor, subset,
    /// count, then [`TABLE_COLUMNS`] with three decimals.
    pub fn to_markdown(&self) -> String {
        let mut out = String::new();
        out.push_str("| predictor | subset | count |");
        for c in TABLE_COLUMNS {
            out.push_str(&format!(" {c} |"));
        }
        out.push_str("\n|---|---|---:|");
        for _ in TABLE_COLUMNS {
            out.push_str("---:|");
        }
        out.push('\n');
        for row in self.rows.iter().filter(|r| r.bucket.is_none()) {
            out.push_str(&format!(
                "| {} | {} | {} |",
                row.predictor,
                row.subset.name(),
                row.count
            ));
            for v in row.values() {
                match v {
                    Some(v) => out.push_str(&format!(" {v:.3} |")),
                    None => out.push_str(" - |"),
                }
            }
            out.push('\n');
        }
        out
    }

    /// Why modes fail FR, as markdown: per row with a feasibility judgement, the share of
    /// all its modes that break each rule first ([`FrFailure::ALL`]), three decimals.
    /// Empty when no row was judged.
    pub fn fr_failures_markdown(&self) -> String {
        let judged: Vec<(&EvalRow, FrFailureShares)> = self
            .rows
            .iter()
            .filter(|r| r.bucket.is_none())
            .filter_map(|r| r.fr_failures.map(|f| (r, f)))
            .collect();
        if judged.is_empty() {
            return String::new();
        }
        let mut out = String::from("| predictor | subset | FR |");
        for f in FrFailure::ALL {
            out.push_str(&format!(" {} |", f.name()));
        }
        out.push_str("\n|---|---|---:|");
        for _ in FrFailure::ALL {
            out.push_str("---:|");
        }
        out.push('\n');
        for (row, shares) in judged {
            out.push_str(&format!("| {} | {} |", row.predictor, row.subset.name()));
            match row.fr {
                Some(fr) => out.push_str(&format!(" {fr:.3} |")),
                None => out.push_str(" - |"),
            }
            for v in shares.values() {
                out.push_str(&format!(" {v:.3} |"));
            }
            out.push('\n');
        }
        out
    }

    /// The paired comparisons as markdown: columns predictor, against, subset, agents,
    /// then the minFDE6 ratio, FR difference and DwF ratio, each as `estimate [low,
    /// high]`. Empty when the report has none.
    pub fn paired_markdown(&self) -> String {
        if self.paired.is_empty() {
            return String::new();
        }
        let mut out = String::from(
            "| predictor | against | subset | bucket | agents | minFDE6 ratio | FR difference | DwF ratio |\n|---|---|---|---|---:|---:|---:|---:|\n",
        );
        let cell = |i: Option<crate::paired::Interval>| match i {
            Some(i) => format!("{:.3} [{:.3}, {:.3}]", i.estimate, i.low, i.high),
            None => "-".to_string(),
        };
        for row in &self.paired {
            let c = &row.comparison;
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} |\n",
                row.predictor,
                row.baseline,
                row.subset.name(),
                row.bucket.as_deref().unwrap_or(""),
                c.agents,
                cell(Some(c.min_fde_ratio)),
                cell(c.fr_difference),
                cell(c.dwf_ratio),
            ));
        }
        out
    }

    /// The rows split by future travel and by agent type, as markdown: columns predictor,
    /// subset, bucket, count, then minADE6, minFDE6, MR, DAC, FR, DwF. Empty when the
    /// report has no such rows.
    pub fn buckets_markdown(&self) -> String {
        let rows: Vec<&EvalRow> = self.rows.iter().filter(|r| r.bucket.is_some()).collect();
        if rows.is_empty() {
            return String::new();
        }
        let mut out = String::from(
            "| predictor | subset | bucket | count | minADE6 | minFDE6 | MR | DAC | FR | DwF |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
        );
        for row in rows {
            out.push_str(&format!(
                "| {} | {} | {} | {} |",
                row.predictor,
                row.subset.name(),
                row.bucket.as_deref().unwrap_or(""),
                row.count
            ));
            for v in [
                row.min_ade,
                row.min_fde,
                row.miss_rate,
                row.dac,
                row.fr,
                row.dwf,
            ] {
                match v {
                    Some(v) => out.push_str(&format!(" {v:.3} |")),
                    None => out.push_str(" - |"),
                }
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lamp_shared::FUTURE_STEPS;

    /// An agent's metrics with the given displacement numbers (built by hand, not from
    /// trajectories, so that the averages are easy to check).
    fn metrics(
        ade: f64,
        fde: f64,
        p: f64,
        feas: Option<([bool; MODES], [bool; MODES])>,
    ) -> AgentMetrics {
        let brier = (1.0 - p).powi(2);
        AgentMetrics {
            accuracy: Accuracy {
                best_mode: 0,
                min_ade: ade,
                min_fde: fde,
                miss: fde > 2.0,
                brier_min_ade: ade + brier,
                brier_min_fde: fde + brier,
                best_prob: p,
            },
            diversity: Diversity {
                apd: ade * 10.0,
                fpd: fde * 10.0,
            },
            feasibility: feas.map(|(d, f)| {
                Feasibility::from_failures(std::array::from_fn(|k| {
                    if !d[k] {
                        Some(FrFailure::OutsideDrivableArea)
                    } else if !f[k] {
                        Some(FrFailure::Disconnected)
                    } else {
                        None
                    }
                }))
            }),
            dwf: feas.map(|_| 1.5),
        }
    }

    #[test]
    fn averages_over_vehicles_and_all() {
        // Vehicle A: ADE 1, FDE 3 (miss), p 0.5 (brier +0.25); DAC 6/6, FR 3/6; DwF 1.5.
        // Vehicle B: ADE 2, FDE 1, p 1 (brier 0); DAC 3/6, FR 0/6; DwF 1.5.
        // Pedestrian C: ADE 0.5, FDE 0.5, p 0 (brier +1); no feasibility judgement.
        // Vehicles: minADE (1+2)/2 = 1.5; minFDE 2; MR 1/2; b-minADE (1.25 + 2)/2 = 1.625;
        //   b-minFDE (3.25 + 1)/2 = 2.125; DAC (1 + 0.5)/2 = 0.75; FR (0.5 + 0)/2 = 0.25;
        //   APD (10 + 20)/2 = 15; FPD (30 + 10)/2 = 20; DwF 1.5.
        // All: minADE 3.5/3; minFDE 4.5/3 = 1.5; MR 1/3; b-minADE (1.25 + 2 + 1.5)/3 =
        //   4.75/3; DAC and FR over the two judged agents only: 0.75, 0.25.
        let t = [true; MODES];
        let half = [true, true, true, false, false, false];
        let none = [false; MODES];
        let mut agg = Aggregator::new();
        agg.add(
            AgentType::Vehicle,
            Some(40.0),
            &metrics(1.0, 3.0, 0.5, Some((t, half))),
        );
        agg.add(
            AgentType::Vehicle,
            Some(12.0),
            &metrics(2.0, 1.0, 1.0, Some((half, none))),
        );
        agg.add(
            AgentType::Pedestrian,
            Some(1.0),
            &metrics(0.5, 0.5, 0.0, None),
        );
        let v = agg.row("x", Subset::Vehicles);
        assert_eq!(v.count, 2);
        let eq = |a: Option<f64>, b: f64| (a.unwrap() - b).abs() < 1e-12;
        assert!(eq(v.min_ade, 1.5));
        assert!(eq(v.min_fde, 2.0));
        assert!(eq(v.miss_rate, 0.5));
        assert!(eq(v.brier_min_ade, 1.625));
        assert!(eq(v.brier_min_fde, 2.125));
        assert!(eq(v.dac, 0.75));
        assert!(eq(v.fr, 0.25));
        assert!(eq(v.apd, 15.0));
        assert!(eq(v.fpd, 20.0));
        assert!(eq(v.dwf, 1.5));
        // Failures: A has 3 disconnected modes, B 3 outside the area and 3 disconnected;
        // with FR they account for every mode.
        let f = v.fr_failures.unwrap();
        assert!(eq(Some(f.outside_drivable_area), 0.25));
        assert!(eq(Some(f.disconnected), 0.5));
        assert!(eq(
            Some(f.off_lane + f.start_lane_unreachable + f.against_direction),
            0.0
        ));
        assert!(eq(
            Some(f.values().iter().sum::<f64>() + v.fr.unwrap()),
            1.0
        ));
        let a = agg.row("x", Subset::All);
        assert_eq!(a.count, 3);
        assert!(eq(a.min_ade, 3.5 / 3.0));
        assert!(eq(a.min_fde, 1.5));
        assert!(eq(a.miss_rate, 1.0 / 3.0));
        assert!(eq(a.brier_min_ade, 4.75 / 3.0));
        assert!(eq(a.dac, 0.75));
        assert!(eq(a.fr, 0.25));
    }

    #[test]
    fn merge_equals_adding_in_one() {
        let t = [true; MODES];
        let ms = [
            (AgentType::Vehicle, metrics(1.0, 3.0, 0.5, Some((t, t)))),
            (
                AgentType::Cyclist,
                metrics(0.2, 0.4, 0.9, Some((t, [false; MODES]))),
            ),
            (AgentType::Bus, metrics(4.0, 8.0, 0.1, None)),
        ];
        let mut one = Aggregator::new();
        for (i, (ty, m)) in ms.iter().enumerate() {
            one.add(*ty, Some(15.0 * i as f64), m);
        }
        let mut first = Aggregator::new();
        first.add(ms[0].0, Some(0.0), &ms[0].1);
        let mut rest = Aggregator::new();
        for (i, (ty, m)) in ms.iter().enumerate().skip(1) {
            rest.add(*ty, Some(15.0 * i as f64), m);
        }
        first.merge(&rest);
        assert_eq!(first.rows("p"), one.rows("p"));
        assert_eq!(first.bucket_rows("p"), one.bucket_rows("p"));
        // A bus is not in "vehicles".
        assert_eq!(one.count(Subset::Vehicles), 1);
        assert_eq!(one.count(Subset::All), 3);
    }

    #[test]
    fn empty_subset_gives_null_means() {
        // No agent: count 0, every mean null in JSON and "-" in markdown.
        let report = EvalReport {
            paired: Vec::new(),
            targets: None,
            dataset: "d".into(),
            rows: Aggregator::new().rows("kinematic"),
        };
        let json: serde_json::Value = serde_json::to_value(&report).unwrap();
        assert_eq!(json["rows"][0]["count"], 0);
        assert!(json["rows"][0]["minADE6"].is_null());
        assert!(
            report
                .to_markdown()
                .contains("| kinematic | vehicles | 0 | - |")
        );
    }

    #[test]
    fn json_has_the_issue_field_names_and_round_trips() {
        let gt = GroundTruth::full(std::array::from_fn(|t| [t as f32, 0.0]));
        let modes: Modes = [gt.points; MODES];
        let feas = Feasibility::from_failures([None; MODES]);
        let m = agent_metrics(&modes, &[1.0 / 6.0; MODES], &gt, Some(feas)).unwrap();
        let mut agg = Aggregator::new();
        agg.add(AgentType::Vehicle, None, &m);
        let report = EvalReport {
            paired: Vec::new(),
            targets: None,
            dataset: "synthetic-val".into(),
            rows: agg.rows("lane"),
        };
        let json: serde_json::Value = serde_json::to_value(&report).unwrap();
        assert_eq!(json["dataset"], "synthetic-val");
        let row = &json["rows"][1];
        assert_eq!(row["predictor"], "lane");
        assert_eq!(row["subset"], "all");
        assert_eq!(row["count"], 1);
        let keys: Vec<&str> = row
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        for key in [
            "predictor",
            "subset",
            "count",
            "b_minADE6",
            "b_minFDE6",
            "minADE6",
            "minFDE6",
            "MR",
            "DAC",
            "FR",
            "APD6",
            "FPD6",
            "DwF",
        ] {
            assert!(keys.contains(&key), "missing {key} in {keys:?}");
        }
        // And why modes fail FR, where it was judged.
        assert!(keys.contains(&"fr_failures"), "{keys:?}");
        assert_eq!(keys.len(), 14);
        // Exact modes, uniform probabilities: minADE = 0, brier = (5/6)^2.
        assert_eq!(row["minADE6"], 0.0);
        let b = row["b_minFDE6"].as_f64().unwrap();
        assert!((b - 25.0 / 36.0).abs() < 1e-6);
        assert_eq!(row["DAC"], 1.0);
        let back: EvalReport = serde_json::from_value(json).unwrap();
        assert_eq!(back, report);
        assert_eq!(FUTURE_STEPS, 60);
    }

    #[test]
    fn markdown_has_the_paper_columns() {
        let mut agg = Aggregator::new();
        agg.add(AgentType::Vehicle, Some(5.0), &metrics(1.0, 3.0, 0.5, None));
        let md = EvalReport {
            paired: Vec::new(),
            targets: None,
            dataset: "d".into(),
            rows: agg.rows("kinematic"),
        }
        .to_markdown();
        let header = md.lines().next().unwrap();
        assert_eq!(
            header,
            "| predictor | subset | count | b-minADE6 | b-minFDE6 | minADE6 | minFDE6 | DAC | FR | APD6 | FPD6 | DwF | MR |"
        );
        // b-minADE 1.25, b-minFDE 3.25, minADE 1, minFDE 3, no DAC/FR, APD 10, FPD 30,
        // no DwF, MR 1.
        assert_eq!(
            md.lines().nth(2).unwrap(),
            "| kinematic | vehicles | 1 | 1.250 | 3.250 | 1.000 | 3.000 | - | - | 10.000 | 30.000 | - | 1.000 |"
        );
    }

    #[test]
    fn buckets_split_by_travel_and_type() {
        let t = [true; MODES];
        let mut agg = Aggregator::new();
        agg.add(
            AgentType::Vehicle,
            Some(40.0),
            &metrics(1.0, 3.0, 0.5, Some((t, t))),
        );
        agg.add(
            AgentType::Vehicle,
            Some(30.0),
            &metrics(2.0, 5.0, 0.5, Some((t, t))),
        );
        agg.add(AgentType::Vehicle, Some(1.9), &metrics(0.2, 0.4, 0.5, None));
        agg.add(
            AgentType::Pedestrian,
            Some(1.0),
            &metrics(0.5, 0.5, 0.0, None),
        );
        // Not in a travel band, but in its type and its subsets.
        agg.add(AgentType::Cyclist, None, &metrics(0.5, 1.5, 0.0, None));
        let rows = agg.bucket_rows("x");
        let find = |subset: Subset, bucket: &str| {
            rows.iter()
                .find(|r| r.subset == subset && r.bucket.as_deref() == Some(bucket))
                .unwrap_or_else(|| panic!("no row {subset:?} {bucket}"))
        };
        let fast = find(Subset::Vehicles, "travel >=30m");
        assert_eq!(fast.count, 2);
        assert!((fast.min_fde.unwrap() - 4.0).abs() < 1e-12);
        assert_eq!(find(Subset::Vehicles, "travel <2m").count, 1);
        assert_eq!(find(Subset::Vehicles, "travel 2-10m").count, 0);
        assert_eq!(find(Subset::Vehicles, "travel 2-10m").min_fde, None);
        assert_eq!(find(Subset::All, "travel <2m").count, 2);
        assert_eq!(find(Subset::All, "type vehicle").count, 3);
        assert_eq!(find(Subset::All, "type cyclist").count, 1);
        assert!(!rows.iter().any(|r| r.bucket.as_deref() == Some("type bus")));
        // The whole-subset rows are unchanged by the split, and keep no bucket key.
        assert_eq!(agg.row("x", Subset::All).count, 5);
        let report = EvalReport {
            paired: Vec::new(),
            targets: None,
            dataset: "d".into(),
            rows: [agg.rows("x"), rows.clone()].concat(),
        };
        let json = serde_json::to_value(&report).unwrap();
        assert!(json["rows"][0].get("bucket").is_none());
        assert_eq!(json["rows"][2]["bucket"], "travel <2m");
        // The main table lists the whole subsets only; the bucket table the rest.
        assert_eq!(report.to_markdown().lines().count(), 4);
        assert!(
            report
                .buckets_markdown()
                .contains("| x | vehicles | travel >=30m | 2 | 1.500 | 4.000 |")
        );
    }

    #[test]
    fn travel_is_the_straight_line_to_the_last_valid_point() {
        let mut gt = GroundTruth {
            points: [[0.0; 2]; FUTURE_STEPS],
            valid: [false; FUTURE_STEPS],
        };
        assert_eq!(future_travel([0.0, 0.0], &gt), None);
        gt.points[10] = [3.0, 4.0];
        gt.valid[10] = true;
        gt.points[20] = [100.0, 0.0];
        assert_eq!(future_travel([0.0, 0.0], &gt), Some(5.0));
        assert_eq!(TravelBucket::of(5.0), TravelBucket::From2To10);
        assert_eq!(TravelBucket::of(30.0), TravelBucket::From30);
    }
}
