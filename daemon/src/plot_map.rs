//! `lampd plot map`: draws a lane graph to PNG with plotters — drivable area (grey),
//! pedestrian crossings (yellow), lane boundaries (thin grey), centerlines coloured by
//! lane type (vehicle blue, bike green, bus purple; intersection lanes lighter) with
//! direction chevrons, and with `--from x,y,heading` the reachable set from that pose
//! (reachable stretches red, current lanes orange, the pose a black dot with a heading
//! tick). No text is drawn, so no font is needed.

use anyhow::Context;
use lamp_map::{Isometry2, LaneGraph, LaneType, Point2, Vector2};
use plotters::prelude::*;
use std::path::PathBuf;

/// Arguments of `lampd plot map`.
#[derive(Debug, clap::Args)]
pub struct PlotMapArgs {
    /// Argoverse 2 map JSON to draw; the embedded default map when left out.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// PNG to write.
    #[arg(long, default_value = "map.png")]
    pub out: PathBuf,
    /// Pose to draw the reachable set from: `x,y,heading` (world metres, radians).
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pub from: Option<(f64, f64, f64)>,
    /// Distance budget of the reachable set, metres.
    #[arg(long, default_value_t = 100.0)]
    pub budget: f64,
    /// Draw only this many metres around the `--from` pose (whole map when left out).
    #[arg(long)]
    pub radius: Option<f64>,
    /// Width and height of the larger side of the image, pixels.
    #[arg(long, default_value_t = 1600)]
    pub size: u32,
}

fn parse_pose(s: &str) -> Result<(f64, f64, f64), String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    match v[..] {
        [x, y, h] if v.iter().all(|c| c.is_finite()) => Ok((x, y, h)),
        _ => Err(format!(
            "expected x,y,heading with three finite numbers, got {s:?}"
        )),
    }
}

/// Loads the map named, or the embedded default.
fn load(map: &Option<PathBuf>) -> anyhow::Result<LaneGraph> {
    match map {
        Some(p) => LaneGraph::load_av2(p).with_context(|| format!("loading {}", p.display())),
        None => Ok(LaneGraph::default_map()),
    }
}

/// Runs the subcommand.
pub fn run(args: PlotMapArgs) -> anyhow::Result<()> {
    let graph = load(&args.map)?;
    let pose = args
        .from
        .map(|(x, y, h)| Isometry2::new(Vector2::new(x, y), h));
    let (lo, hi) = match (pose, args.radius) {
        (Some(p), Some(r)) => {
            let c = p.translation.vector;
            (Point2::new(c.x - r, c.y - r), Point2::new(c.x + r, c.y + r))
        }
        _ => graph.bounds().context("the map is empty")?,
    };
    let pad = 5.0;
    let (w, h) = ((hi.x - lo.x) + 2.0 * pad, (hi.y - lo.y) + 2.0 * pad);
    let scale = args.size.max(64) as f64 / w.max(h);
    let (px, py) = ((w * scale).ceil() as u32, (h * scale).ceil() as u32);
    let (x0, y0) = (lo.x - pad, lo.y - pad);
    // World to pixel: y up in the world, down in the image.
    let to_px = move |p: &Point2<f64>| -> (i32, i32) {
        (
            ((p.x - x0) * scale).round() as i32,
            (py as f64 - (p.y - y0) * scale).round() as i32,
        )
    };
    let line_px = |pts: &[Point2<f64>]| pts.iter().map(to_px).collect::<Vec<_>>();
    // Only what lies wholly inside the window is drawn (the backend clamps what sticks
    // out onto the image's edge).
    let (wx1, wy1) = (hi.x + pad, hi.y + pad);
    let inside = |pts: &[Point2<f64>]| {
        pts.iter()
            .all(|p| p.x >= x0 && p.x <= wx1 && p.y >= y0 && p.y <= wy1)
    };

    let root = BitMapBackend::new(&args.out, (px.max(1), py.max(1))).into_drawing_area();
    root.fill(&WHITE)?;
    for a in graph.drivable_areas() {
        if !inside(&a.boundary) && args.radius.is_some() {
            // Clip by hand: keep the polygon's points, clamped to the window.
            let clamped: Vec<Point2<f64>> = a
                .boundary
                .iter()
                .map(|p| Point2::new(p.x.clamp(x0, wx1), p.y.clamp(y0, wy1)))
                .collect();
            root.draw(&Polygon::new(
                line_px(&clamped),
                RGBColor(225, 225, 225).filled(),
            ))?;
            continue;
        }
        root.draw(&Polygon::new(
            line_px(&a.boundary),
            RGBColor(225, 225, 225).filled(),
        ))?;
    }
    for c in graph
        .pedestrian_crossings()
        .iter()
        .filter(|c| inside(&c.polygon()))
    {
        root.draw(&Polygon::new(
            line_px(&c.polygon()),
            RGBColor(250, 235, 150).filled(),
        ))?;
    }
    let lanes: Vec<_> = graph
        .lanes()
        .iter()
        .filter(|l| inside(&l.centerline))
        .collect();
    for l in &lanes {
        let grey = RGBColor(150, 150, 150);
        root.draw(&PathElement::new(line_px(&l.left_boundary), grey))?;
        root.draw(&PathElement::new(line_px(&l.right_boundary), grey))?;
    }
    let stroke = (scale * 0.25).clamp(1.0, 4.0) as u32;
    for l in &lanes {
        let colour = match (l.lane_type, l.is_intersection) {
            (LaneType::Vehicle, false) => RGBColor(40, 90, 200),
            (LaneType::Vehicle, true) => RGBColor(120, 160, 235),
            (LaneType::Bike, _) => RGBColor(30, 150, 60),
            (LaneType::Bus, _) => RGBColor(140, 60, 170),
        };
        root.draw(&PathElement::new(
            line_px(&l.centerline),
            colour.stroke_width(stroke),
        ))?;
        // Direction chevrons every 8 m (and at least one per lane).
        let n = ((l.length() / 8.0).floor() as usize).max(1);
        for k in 0..n {
            let s = l.length() * (k as f64 + 0.5) / n as f64;
            let tip = l.point_at(s);
            let hd = l.heading_at(s);
            let arm = 1.2;
            let back =
                |da: f64| Point2::new(tip.x - arm * (hd + da).cos(), tip.y - arm * (hd + da).sin());
            root.draw(&PathElement::new(
                line_px(&[back(0.5), tip, back(-0.5)]),
                colour.stroke_width(stroke),
            ))?;
        }
    }
    if let Some(pose) = pose {
        let reach = graph.reachable_lanes(&pose, args.budget);
        let starts: Vec<_> = reach.start_lanes().iter().map(|m| m.lane_id).collect();
        for r in reach.lanes() {
            let Some(l) = graph.lane(r.lane_id) else {
                continue;
            };
            // The reachable stretch, resampled every half metre.
            let steps = (((r.to_station - r.from_station) / 0.5).ceil() as usize).max(1);
            let pts: Vec<Point2<f64>> = (0..=steps)
                .map(|i| {
                    l.point_at(
                        r.from_station + (r.to_station - r.from_station) * i as f64 / steps as f64,
                    )
                })
                .collect();
            let colour = if starts.contains(&r.lane_id) {
                RGBColor(255, 140, 0)
            } else {
                RGBColor(220, 30, 30)
            };
            root.draw(&PathElement::new(
                line_px(&pts),
                colour.stroke_width(stroke * 2),
            ))?;
        }
        let c = Point2::from(pose.translation.vector);
        let hd = pose.rotation.angle();
        let tip = Point2::new(c.x + 4.0 * hd.cos(), c.y + 4.0 * hd.sin());
        root.draw(&Circle::new(to_px(&c), (stroke * 3) as i32, BLACK.filled()))?;
        root.draw(&PathElement::new(
            line_px(&[c, tip]),
            BLACK.stroke_width(stroke * 2),
        ))?;
        println!(
            "reachable from ({:.2}, {:.2}, {:.3}) within {} m: {} lanes, current lanes {:?}",
            c.x,
            c.y,
            hd,
            args.budget,
            reach.len(),
            starts
        );
    }
    root.present()
        .with_context(|| format!("writing {}", args.out.display()))?;
    let s = graph.stats();
    println!(
        "wrote {} ({}x{} px): {} lanes, {} drivable areas, {} crossings, {} of {} links leave the map",
        args.out.display(),
        px,
        py,
        s.lanes,
        s.drivable_areas,
        s.pedestrian_crossings,
        s.connection_exits,
        s.connection_refs
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_parsing_accepts_three_numbers_only() {
        assert_eq!(parse_pose("1,-2.5,0.3").unwrap(), (1.0, -2.5, 0.3));
        assert!(parse_pose("1,2").is_err());
        assert!(parse_pose("1,2,x").is_err());
        assert!(parse_pose("1,2,NaN").is_err());
    }

    #[test]
    fn draws_the_default_map_with_a_reachable_set() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("map.png");
        let g = LaneGraph::default_map();
        let l = &g.lanes()[0];
        let p = l.point_at(1.0);
        run(PlotMapArgs {
            map: None,
            out: out.clone(),
            from: Some((p.x, p.y, l.heading_at(1.0))),
            budget: 80.0,
            radius: None,
            size: 400,
        })
        .unwrap();
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
