//! `lampd plot scene`: a scenario as in the paper's qualitative figure: the map near the
//! agents (drivable area, lane boundaries, centerlines), every agent's history, the
//! ground-truth future and the six predicted modes of the scored agents with their
//! probabilities. Several scenarios and predictors go side by side in a grid.
//!
//! Colours: drivable area light grey, lane boundaries grey, centerlines light dashes;
//! histories of other agents grey, of scored agents orange (focal: dark orange), the
//! ground truth red, the modes blue (line width and label by probability).

use std::path::{Path, PathBuf};

use anyhow::Context;
use lamp_map::LaneGraph;
use lamp_metrics::{GroundTruth, accuracy};
use lamp_shared::{AgentPrediction, Scene};
use lamp_sim::{Dataset, LoadedScenario, NOW_STEP, Targets, track_id_to_u64};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::eval::predictor_for_map;

/// Arguments of `lampd plot scene`.
#[derive(Debug, Clone, clap::Args)]
pub struct PlotSceneArgs {
    /// Data set in the Argoverse 2 layout (or a LAMP synthetic set).
    #[arg(long)]
    pub data: PathBuf,
    /// Scenario id to draw; repeat for several (default: the first of the data set).
    #[arg(long = "scenario")]
    pub scenarios: Vec<String>,
    /// Predictor whose modes are drawn (`kinematic`, `lane`, ...); repeat for several.
    #[arg(long = "predictor", required = true)]
    pub predictors: Vec<String>,
    /// Checkpoint for a learned predictor.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model config (TOML) of that checkpoint, when it is not lamp-s or mtr-s.
    #[arg(long, requires = "model")]
    pub model_config: Option<PathBuf>,
    /// Weight of lane following's modes in the learned predictors' (0 to 1) instead of
    /// each model config's; 0 draws no lane-following mode.
    #[arg(long)]
    pub lane_following_weight: Option<f32>,
    /// Which agents are predicted and drawn with their real future: `scored` (the
    /// benchmark's) or `full-tracks` (every road user tracked through the whole future,
    /// parked cars included), as in `lampd eval --targets`.
    #[arg(long, value_enum, default_value_t = Targets::Scored)]
    pub targets: Targets,
    /// Output PNG file.
    #[arg(long)]
    pub out: PathBuf,
    /// Panels per row; panels are scenario x predictor, one row per scenario by default.
    #[arg(long)]
    pub grid: Option<usize>,
    /// Side of one panel, pixels.
    #[arg(long, default_value_t = 900)]
    pub size: u32,
    /// Half-width of the view around the focal agent, metres (default: fit the focal
    /// agent's history, future and modes, within 150 m).
    #[arg(long)]
    pub radius: Option<f64>,
}

/// The font embedded for labels (DejaVu Sans, Bitstream Vera licence, see
/// `assets/fonts/DejaVuSans.LICENSE`).
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the embedded font as plotters' `sans-serif` (once per process is enough;
/// again is harmless).
pub fn register_font() -> anyhow::Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("the embedded font is not a valid TrueType font"))
}

/// One panel: a scenario, its scene, and one predictor's predictions.
struct Panel<'a> {
    loaded: &'a LoadedScenario,
    scene: &'a Scene,
    predictor: &'a str,
    preds: &'a [AgentPrediction],
    radius: Option<f64>,
    targets: Targets,
}

/// The colour of mode `k` of six (blues to teals).
fn mode_colour(k: usize) -> RGBColor {
    const C: [RGBColor; 6] = [
        RGBColor(31, 80, 200),
        RGBColor(20, 140, 210),
        RGBColor(0, 170, 170),
        RGBColor(90, 60, 200),
        RGBColor(60, 120, 120),
        RGBColor(130, 100, 230),
    ];
    C[k % C.len()]
}

/// The square view, (x range, y range), of a panel.
fn view(panel: &Panel<'_>) -> ((f64, f64), (f64, f64)) {
    let scenario = &panel.loaded.scenario;
    let focal = track_id_to_u64(&scenario.focal_track_id);
    let focal_agent = panel
        .scene
        .agents
        .iter()
        .find(|a| a.track_id == focal)
        .or_else(|| panel.scene.agents.iter().find(|a| a.predict))
        .or(panel.scene.agents.first());
    let centre = focal_agent
        .and_then(|a| {
            a.last_valid()
                .map(|(_, s)| (f64::from(s.x), f64::from(s.y)))
        })
        .unwrap_or((0.0, 0.0));
    let half = match panel.radius {
        Some(r) => r.max(1.0),
        None => {
            let mut far = 25.0f64;
            let mut reach = |x: f32, y: f32| {
                let d = (f64::from(x) - centre.0)
                    .abs()
                    .max((f64::from(y) - centre.1).abs());
                if d.is_finite() {
                    far = far.max(d);
                }
            };
            if let Some(a) = focal_agent {
                for st in a.history.iter().filter(|st| st.valid) {
                    reach(st.x, st.y);
                }
            }
            for g in scenario.ground_truth_for(NOW_STEP, panel.targets) {
                if Some(g.track_id) == focal_agent.map(|f| f.track_id) {
                    for (p, _) in g.points.iter().zip(g.valid).filter(|(_, v)| *v) {
                        reach(p[0], p[1]);
                    }
                }
            }
            for p in panel.preds {
                if Some(p.track_id) == focal_agent.map(|f| f.track_id) && p.status.has_prediction()
                {
                    for m in &p.modes {
                        for q in m {
                            reach(q[0], q[1]);
                        }
                    }
                }
            }
            (far + 10.0).min(150.0)
        }
    };
    (
        (centre.0 - half, centre.0 + half),
        (centre.1 - half, centre.1 + half),
    )
}

fn in_view(p: &lamp_map::Point2<f64>, v: &((f64, f64), (f64, f64))) -> bool {
    p.x >= v.0.0 && p.x <= v.0.1 && p.y >= v.1.0 && p.y <= v.1.1
}

fn draw_map<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    graph: &LaneGraph,
    v: &((f64, f64), (f64, f64)),
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing the map: {e:?}");
    for area in graph.drivable_areas() {
        chart
            .draw_series(std::iter::once(Polygon::new(
                area.boundary.iter().map(|p| (p.x, p.y)).collect::<Vec<_>>(),
                RGBColor(228, 228, 228).filled(),
            )))
            .map_err(err)?;
    }
    for lane in graph.lanes() {
        let near = lane
            .centerline
            .iter()
            .chain(&lane.left_boundary)
            .any(|p| in_view(p, v));
        if !near {
            continue;
        }
        for boundary in [&lane.left_boundary, &lane.right_boundary] {
            chart
                .draw_series(LineSeries::new(
                    boundary.iter().map(|p| (p.x, p.y)),
                    RGBColor(150, 150, 150).stroke_width(1),
                ))
                .map_err(err)?;
        }
        chart
            .draw_series(DashedLineSeries::new(
                lane.centerline.iter().map(|p| (p.x, p.y)),
                6,
                6,
                RGBColor(200, 200, 200).stroke_width(1),
            ))
            .map_err(err)?;
        // The lane direction: a short tick at the end of the centerline.
        if let [.., a, b] = lane.centerline.as_slice() {
            let d = b - a;
            let n = d.norm();
            if n > 1e-6 {
                let u = d / n;
                let side = lamp_map::Vector2::new(-u.y, u.x);
                let tip = *b;
                let back1 = tip - u * 1.5 + side * 0.8;
                let back2 = tip - u * 1.5 - side * 0.8;
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(back1.x, back1.y), (tip.x, tip.y), (back2.x, back2.y)],
                        RGBColor(180, 180, 180).stroke_width(1),
                    )))
                    .map_err(err)?;
            }
        }
    }
    Ok(())
}

/// Draws one panel into `area`.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &Panel<'_>,
) -> anyhow::Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing a panel: {e:?}");
    area.fill(&WHITE).map_err(err)?;
    let v = view(panel);
    let scenario = &panel.loaded.scenario;
    let futures = scenario.ground_truth_for(NOW_STEP, panel.targets);
    let focal = track_id_to_u64(&scenario.focal_track_id);
    // Title: scenario, predictor, and the focal agent's minFDE6 / minADE6.
    let focal_score = panel
        .preds
        .iter()
        .find(|p| p.track_id == focal && p.status.has_prediction())
        .zip(futures.iter().find(|g| g.track_id == focal))
        .and_then(|(p, g)| {
            accuracy(
                &p.modes,
                &p.probs,
                &GroundTruth {
                    points: g.points,
                    valid: g.valid,
                },
            )
            .ok()
        });
    let title = match focal_score {
        Some(a) => format!(
            "{}  |  {}  |  focal minADE6 {:.2} m, minFDE6 {:.2} m",
            short_id(&scenario.scenario_id),
            panel.predictor,
            a.min_ade,
            a.min_fde
        ),
        None => format!(
            "{}  |  {}",
            short_id(&scenario.scenario_id),
            panel.predictor
        ),
    };
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 18))
        .margin(8)
        .build_cartesian_2d(v.0.0..v.0.1, v.1.0..v.1.1)
        .map_err(err)?;
    draw_map(&mut chart, &panel.loaded.map, &v)?;

    // Histories.
    for agent in &panel.scene.agents {
        let scored = futures.iter().any(|g| g.track_id == agent.track_id);
        let colour = if agent.track_id == focal {
            RGBColor(220, 110, 0)
        } else if scored {
            RGBColor(250, 160, 40)
        } else {
            RGBColor(120, 120, 120)
        };
        let pts: Vec<(f64, f64)> = agent
            .history
            .iter()
            .filter(|s| s.valid)
            .map(|s| (f64::from(s.x), f64::from(s.y)))
            .collect();
        let Some(&now) = pts.last() else { continue };
        if !in_view(&lamp_map::Point2::new(now.0, now.1), &v) {
            continue;
        }
        chart
            .draw_series(LineSeries::new(
                pts,
                colour.stroke_width(if scored { 3 } else { 2 }),
            ))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Circle::new(
                now,
                if scored { 5 } else { 3 },
                colour.filled(),
            )))
            .map_err(err)?;
    }
    // Predicted modes of the scored agents, lowest probability first so the likely ones
    // are on top; the probability written at each end point.
    for g in &futures {
        let Some(p) = panel
            .preds
            .iter()
            .find(|p| p.track_id == g.track_id && p.status.has_prediction())
        else {
            continue;
        };
        let probs = lamp_metrics::normalised_probs(&p.probs).unwrap_or([1.0 / 6.0; 6]);
        let mut order: Vec<usize> = (0..p.modes.len()).collect();
        order.sort_by(|&a, &b| probs[a].total_cmp(&probs[b]));
        for k in order {
            let colour = mode_colour(k);
            let width = 1 + (probs[k] * 5.0).round() as u32;
            let pts: Vec<(f64, f64)> = p.modes[k]
                .iter()
                .map(|q| (f64::from(q[0]), f64::from(q[1])))
                .collect();
            let Some(&end) = pts.last() else { continue };
            chart
                .draw_series(LineSeries::new(pts, colour.stroke_width(width)))
                .map_err(err)?;
            chart
                .draw_series(std::iter::once(Circle::new(end, 4, colour.filled())))
                .map_err(err)?;
            if in_view(&lamp_map::Point2::new(end.0, end.1), &v) {
                chart
                    .draw_series(std::iter::once(Text::new(
                        format!("{:.2}", probs[k]),
                        end,
                        ("sans-serif", 13).into_font().color(&colour),
                    )))
                    .map_err(err)?;
            }
        }
    }
    // Ground truth on top.
    for g in &futures {
        let pts: Vec<(f64, f64)> = g
            .points
            .iter()
            .zip(g.valid)
            .filter(|(_, v)| *v)
            .map(|(q, _)| (f64::from(q[0]), f64::from(q[1])))
            .collect();
        let Some(&end) = pts.last() else { continue };
        chart
            .draw_series(LineSeries::new(pts, RGBColor(210, 20, 30).stroke_width(3)))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Cross::new(
                end,
                5,
                RGBColor(210, 20, 30).stroke_width(2),
            )))
            .map_err(err)?;
    }
    // Legend and scale.
    let legend = [
        ("history", RGBColor(250, 160, 40)),
        ("ground truth", RGBColor(210, 20, 30)),
        ("predicted modes (probability)", mode_colour(0)),
    ];
    for (i, (label, colour)) in legend.iter().enumerate() {
        let y = 40 + 20 * i as i32;
        area.draw(&Rectangle::new([(18, y + 4), (38, y + 8)], colour.filled()))
            .map_err(err)?;
        area.draw(&Text::new(*label, (44, y), ("sans-serif", 14).into_font()))
            .map_err(err)?;
    }
    let half = (v.0.1 - v.0.0) / 2.0;
    area.draw(&Text::new(
        format!("view {:.0} m x {:.0} m", 2.0 * half, 2.0 * half),
        (18, 40 + 20 * legend.len() as i32),
        ("sans-serif", 14).into_font(),
    ))
    .map_err(err)?;
    Ok(())
}

/// The first 8 characters of a scenario id (AV2 ids are UUIDs).
fn short_id(id: &str) -> &str {
    id.get(..8).unwrap_or(id)
}

/// Loads the scenarios asked for, in argument order.
fn load_scenarios(dataset: &Dataset, ids: &[String]) -> anyhow::Result<Vec<LoadedScenario>> {
    if ids.is_empty() {
        let first = dataset
            .iter()
            .next()
            .context("the data set has no scenario")?
            .context("reading the first scenario")?;
        return Ok(vec![first]);
    }
    let mut out: Vec<Option<LoadedScenario>> = vec![None; ids.len()];
    for item in dataset.iter() {
        let loaded = item.context("reading a scenario")?;
        for (i, id) in ids.iter().enumerate() {
            if out[i].is_none() && &loaded.entry.scenario_id == id {
                out[i] = Some(loaded.clone());
            }
        }
        if out.iter().all(Option::is_some) {
            break;
        }
    }
    ids.iter()
        .zip(out)
        .map(|(id, s)| s.with_context(|| format!("scenario {id} is not in the data set")))
        .collect()
}

/// Draws the panels of `args` into a PNG file.
pub fn plot(args: &PlotSceneArgs) -> anyhow::Result<()> {
    register_font()?;
    let dataset = Dataset::open(&args.data)
        .with_context(|| format!("opening the data set {}", args.data.display()))?;
    let scenarios = load_scenarios(&dataset, &args.scenarios)?;
    let scenes: Vec<Scene> = scenarios
        .iter()
        .map(|s| {
            s.scenario
                .to_scene_for(NOW_STEP, s.entry.map_id, args.targets)
                .with_context(|| format!("scenario {}", s.entry.scenario_id))
        })
        .collect::<anyhow::Result<_>>()?;
    // Predictions per (scenario, predictor), row-major.
    let mut predictions: Vec<(usize, &str, Vec<AgentPrediction>)> = Vec::new();
    for (i, s) in scenarios.iter().enumerate() {
        for name in &args.predictors {
            let mut predictor = predictor_for_map(
                name,
                &s.entry.map_path,
                args.model.as_deref(),
                args.model_config.as_deref(),
                args.lane_following_weight,
            )
            .with_context(|| format!("building predictor {name}"))?;
            let mut out = Vec::new();
            predictor
                .predict(&scenes[i], &mut out)
                .with_context(|| format!("predictor {name} on {}", s.entry.scenario_id))?;
            predictions.push((i, name, out));
        }
    }
    let cols = args
        .grid
        .unwrap_or(args.predictors.len())
        .clamp(1, predictions.len());
    let rows = predictions.len().div_ceil(cols);
    let size = args.size.clamp(200, 4000);
    let width = size * cols as u32;
    let height = size * rows as u32;
    draw_grid(
        &args.out,
        (width, height),
        cols,
        rows,
        |k| Panel {
            loaded: &scenarios[predictions[k].0],
            scene: &scenes[predictions[k].0],
            predictor: predictions[k].1,
            preds: &predictions[k].2,
            radius: args.radius,
            targets: args.targets,
        },
        predictions.len(),
    )
}

fn draw_grid<'a>(
    out: &Path,
    (width, height): (u32, u32),
    cols: usize,
    rows: usize,
    panel: impl Fn(usize) -> Panel<'a>,
    count: usize,
) -> anyhow::Result<()> {
    let root = BitMapBackend::new(out, (width, height)).into_drawing_area();
    root.fill(&WHITE)
        .map_err(|e| anyhow::anyhow!("drawing {}: {e:?}", out.display()))?;
    let areas = root.split_evenly((rows, cols));
    for (k, area) in areas.iter().enumerate().take(count) {
        draw_panel(area, &panel(k))?;
    }
    root.present()
        .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", out.display()))?;
    Ok(())
}

/// Runs `lampd plot scene`.
pub fn run(args: PlotSceneArgs) -> anyhow::Result<()> {
    plot(&args)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
